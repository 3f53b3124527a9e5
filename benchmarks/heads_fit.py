"""How far can the heads on the frozen planner fit the expert's correction?  An offline fit on a DAgger aggregate.

    .venv/bin/python benchmarks/heads_fit.py runs/dagger/dagger --init results/issue14_default_pretrain/imitation.pt \
        --steps 3000 --lr 1e-3 actor.delta_max=[2.0,2.0,0.2] actor.temperature=0.5

Reads the labelled frames a ``guidance.aggregate_frames`` run keeps (``<run_dir>/dagger/iteration_*.pt``:
the frozen planner's stored outputs with PDM-Closed's plan from each state), fits a fresh copy of the actor's
heads (the mode residual and the refinement head of ``--init``, at the given actor overrides) on the first 80 %
of the iterations by the expert-guidance loss alone (``ppo_objective.expert_guidance``), and prints the loss terms
on those and on the held-out last 20 % every 500 steps, beside two bounds of the refined plan's L1 to the expert:
``unrefined_l1`` (the mode nearest the expert plan as the planner made it: the heads at zero) and ``floor_l1``
(that mode moved toward the expert plan as far as ``actor.delta_max`` allows: the oracle-refine policy, the best
any refinement can do).  What share of the gap between the two the fit closes says whether the heads' inputs
(Q_traj) carry the correction, apart from how fast PPO or DAgger's online fit would find it.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from policies.veteranad_actor.distribution import nearest_modes  # noqa: E402
from policies.veteranad_actor.keys import PLAN_KEY  # noqa: E402
from policies.veteranad_actor.stored_inputs import stored_input_actor  # noqa: E402
from rl_veteranad.common.config import load_config  # noqa: E402
from rl_veteranad.train.config import PPOConfig  # noqa: E402
from rl_veteranad.train.ppo_collectors import EXPERT_PLAN_KEY, EXPERT_PLAN_VALID_KEY  # noqa: E402
from rl_veteranad.train.ppo_dagger import LabelledStates  # noqa: E402
from rl_veteranad.train.ppo_objective import expert_guidance  # noqa: E402
from rl_veteranad.train.ppo_policy import freeze, make_policy_from_init  # noqa: E402


@torch.no_grad()
def scores(heads, cfg: PPOConfig, frames: TensorDict) -> dict[str, float]:
    """The guidance loss terms of ``heads`` on ``frames``, and the unrefined and reachable L1 bounds."""
    sums: dict[str, float] = {}
    for chunk in frames.split(1024):
        dist = heads.get_dist(chunk)
        expert = chunk[EXPERT_PLAN_KEY]
        closest = nearest_modes(dist.mode_plans, expert)
        nearest, reachable = dist.mode_plan(closest), dist.reachable(closest, expert)
        terms = expert_guidance(dist, expert, chunk[EXPERT_PLAN_VALID_KEY], cfg.guidance) | {
            "unrefined_l1": (nearest - expert).abs().mean(), "floor_l1": (reachable - expert).abs().mean()}
        for name, value in terms.items():
            sums[name] = sums.get(name, 0.0) + float(value) * len(chunk) / len(frames)
    return sums


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("aggregate", type=Path, help="a run's dagger/ folder (guidance.aggregate_frames > 0)")
    parser.add_argument("--init", required=True, help="the checkpoint whose planner stored the frames")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--minibatch", type=int, default=256)
    parser.add_argument("overrides", nargs="*", help="configs/ppo.yaml overrides for the actor (delta_max, ...)")
    args = parser.parse_intermixed_args(argv)
    # every iteration file, as a resumed run reopens them (no capacity, no unfinished iteration to leave out)
    aggregate = LabelledStates.open(args.aggregate, capacity=sys.maxsize, start_iteration=sys.maxsize)
    parts = [aggregate.parts[iteration] for iteration in sorted(aggregate.parts)]
    if len(parts) < 2:
        parser.error(f"{args.aggregate} holds {len(parts)} iteration files; the fit needs 2 or more, some to hold "
                     "out: pass the dagger/ folder of a run with guidance.aggregate_frames > 0")
    torch.manual_seed(0)
    cfg = load_config(PPOConfig, "ppo.yaml", overrides=["optim.train=heads", "guidance.coef=1", *args.overrides])
    model, actor, _ = make_policy_from_init(cfg, args.init)
    freeze(cfg, model)
    heads = stored_input_actor(actor, PLAN_KEY)
    split = max(1, int(0.8 * len(parts)))
    # the frames whose label is a plan the env would take, as the loop's fit counts them (the bounds too)
    fit, held_out = (frames[frames[EXPERT_PLAN_VALID_KEY]] for frames in (torch.cat(parts[:split]),
                                                                        torch.cat(parts[split:])))
    print(f"{len(parts)} iterations: fit on {len(fit)} frames, held out {len(held_out)}")
    parameters = [p for p in heads.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(parameters, lr=args.lr, eps=1e-5)
    generator = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for step in range(args.steps + 1):
        if step % 500 == 0:
            for name, frames in (("fit", fit), ("held out", held_out)):
                terms = scores(heads, cfg, frames)
                print(f"step {step} ({time.perf_counter() - start:.0f} s) {name}: "
                      + ", ".join(f"{k} {v:.3f}" for k, v in terms.items()), flush=True)
        if step == args.steps:
            break
        minibatch = fit[torch.randint(len(fit), (args.minibatch,), generator=generator)]
        loss = expert_guidance(heads.get_dist(minibatch), minibatch[EXPERT_PLAN_KEY],
                               minibatch[EXPERT_PLAN_VALID_KEY], cfg.guidance)["total"]
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(parameters, 1.0)
        optimizer.step()
    return 0


if __name__ == "__main__":
    sys.exit(main())
