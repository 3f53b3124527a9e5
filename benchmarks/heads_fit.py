"""How far can the heads on the frozen planner fit the expert's correction?  An offline fit on a DAgger aggregate.

    .venv/bin/python benchmarks/heads_fit.py runs/dagger/dagger --init results/issue14_default_pretrain/imitation.pt \
        --steps 4000 --hold-out interleaved

Reads the labelled frames a ``guidance.aggregate_frames`` run keeps (``<run_dir>/dagger/iteration_*.pt``:
the frozen planner's stored outputs with PDM-Closed's plan from each state) and the run's own config beside them
(``<run_dir>/config.yaml``: the actor the frames were stored for, the guidance's ``refined_mode``, the collectors'
layout), fits a fresh copy of the actor's heads (the mode residual and the refinement head of ``--init``, at the
given overrides) by the expert-guidance loss alone (``ppo_objective.expert_guidance``) and prints the loss terms on
the fitted and the held-out frames every 1,000 steps, beside two bounds of the refined mode's plan L1 to the
expert: ``unrefined_l1`` (that mode as the planner made it: the heads at zero) and ``floor_l1`` (that mode moved
toward the expert plan as far as ``actor.delta_max`` allows: the oracle-refine / oracle-driven-refine policy, the
best any refinement can do).  ``--hold-out last`` holds out the last 20 % of the iterations (the latest
policies' states); ``interleaved`` every fifth iteration (other episodes of the same policies: whether the fit
generalises across episodes at all).  ``--fit-share`` fits on that share of the other iterations (evenly spaced):
how the held-out error falls with the aggregate's size.

Then a table per scenario, fitted and held out: the mean |refined plan - its target| on x, y [m] and heading
[rad] over the waypoints, each beside the same with the heads at zero (the target: the expert plan moved into
the guidance's reach of the refined mode, what the L1 pulls toward), and the share of the gap the fit closes.
The frames of an iteration lie env by env, each env's steps in order (MultiSyncCollector concatenates its
workers' [envs, steps] batches), the envs in ``ppo_collectors.worker_scenarios`` order.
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
from rl_veteranad.train.ppo_collectors import EXPERT_PLAN_KEY, EXPERT_PLAN_VALID_KEY, worker_scenarios  # noqa: E402
from rl_veteranad.train.ppo_dagger import LabelledStates  # noqa: E402
from rl_veteranad.train.ppo_objective import GUIDANCE_REACH, expert_guidance, refined_modes  # noqa: E402
from rl_veteranad.train.ppo_policy import freeze, make_policy_from_init  # noqa: E402

SCENARIO_KEY = "scenario"  # the index into cfg.scenarios of each frame's env (added here, not stored)
COORDINATES = ("x", "y", "heading")


def frame_scenarios(cfg: PPOConfig, frames: int) -> torch.Tensor:
    """The scenario index (into cfg.scenarios) of each of one iteration's ``frames``, by the collectors' layout."""
    ccfg = cfg.collector
    envs = [cfg.scenarios.index(name)
            for group in worker_scenarios(list(cfg.scenarios), ccfg.workers, ccfg.envs_per_scenario) for name in group]
    if frames % len(envs):
        raise ValueError(f"an iteration of {frames} frames does not split over the run's {len(envs)} envs: was "
                         "the aggregate written by this run's config?")
    return torch.tensor(envs).repeat_interleave(frames // len(envs))


@torch.no_grad()
def errors(heads, cfg: PPOConfig, frames: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
    """Per frame and coordinate, the mean over the waypoints of |refined plan - target| and of |P_f - target| for
    the guidance's refined mode (the target: the expert plan moved into its reach)."""
    refined, unrefined = [], []
    for chunk in frames.split(1024):
        dist = heads.get_dist(chunk)
        mode = refined_modes(dist, nearest_modes(dist.mode_plans, chunk[EXPERT_PLAN_KEY]), cfg.guidance)
        target = dist.reachable(mode, chunk[EXPERT_PLAN_KEY], GUIDANCE_REACH)
        refined.append((dist.mean_plan(mode) - target).abs().mean(-2))
        unrefined.append((dist.mode_plan(mode) - target).abs().mean(-2))
    return torch.cat(refined), torch.cat(unrefined)


@torch.no_grad()
def scores(heads, cfg: PPOConfig, frames: TensorDict) -> dict[str, float]:
    """The guidance loss terms of ``heads`` on ``frames``, and the unrefined and reachable L1 bounds of the refined
    mode."""
    sums: dict[str, float] = {}
    for chunk in frames.split(1024):
        dist = heads.get_dist(chunk)
        expert = chunk[EXPERT_PLAN_KEY]
        mode = refined_modes(dist, nearest_modes(dist.mode_plans, expert), cfg.guidance)
        terms = expert_guidance(dist, expert, chunk[EXPERT_PLAN_VALID_KEY], cfg.guidance) | {
            "unrefined_l1": (dist.mode_plan(mode) - expert).abs().mean(),
            "floor_l1": (dist.reachable(mode, expert) - expert).abs().mean()}
        for name, value in terms.items():
            sums[name] = sums.get(name, 0.0) + float(value) * len(chunk) / len(frames)
    return sums


def scenario_table(heads, cfg: PPOConfig, splits: dict[str, TensorDict]) -> str:
    """The per-scenario table of the docstring, as markdown."""
    lines = ["| scenario | frames | " + " | ".join(f"{c} fit / zero" for c in COORDINATES) + " | gap closed |",
             "|---|---|" + "---:|" * (len(COORDINATES) + 1)]
    for index, scenario in enumerate(cfg.scenarios):
        for name, frames in splits.items():
            refined, unrefined = errors(heads, cfg, frames[frames[SCENARIO_KEY] == index])
            if len(refined) == 0:
                continue
            fit, zero = refined.mean(0), unrefined.mean(0)
            closed = 1.0 - float(refined.sum(-1).mean() / unrefined.sum(-1).mean().clamp(min=1e-9))
            lines.append(f"| {scenario} | {name} {len(refined)} | "
                         + " | ".join(f"{a:.3f} / {b:.3f}" for a, b in zip(fit.tolist(), zero.tolist()))
                         + f" | {closed:.0%} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("aggregate", type=Path, help="a run's dagger/ folder (guidance.aggregate_frames > 0)")
    parser.add_argument("--init", required=True, help="the checkpoint whose planner stored the frames")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--minibatch", type=int, default=256)
    parser.add_argument("--hold-out", choices=("last", "interleaved"), default="last")
    parser.add_argument("--fit-share", type=float, default=1.0, help="of the iterations not held out, fit this share")
    parser.add_argument("overrides", nargs="*", help="configs/ppo.yaml overrides for the actor (refinement_bev, ...)")
    args = parser.parse_intermixed_args(argv)
    run_config = args.aggregate.parent / "config.yaml"
    if not run_config.is_file():
        parser.error(f"{run_config} is missing: pass the dagger/ folder inside a run directory, beside its config")
    if not 0 < args.fit_share <= 1:
        parser.error(f"--fit-share must be in (0, 1], got {args.fit_share}")
    # every iteration file, as a resumed run reopens them (no capacity, no unfinished iteration to leave out)
    aggregate = LabelledStates.open(args.aggregate, capacity=sys.maxsize, start_iteration=sys.maxsize)
    iterations = sorted(aggregate.parts)
    if len(iterations) < 5:
        parser.error(f"{args.aggregate} holds {len(iterations)} iteration files; the fit needs 5 or more, some to "
                     "hold out: pass the dagger/ folder of a run with guidance.aggregate_frames > 0")
    torch.manual_seed(0)
    cfg = load_config(PPOConfig, run_config, overrides=args.overrides)
    model, actor, _ = make_policy_from_init(cfg, args.init)
    freeze(cfg, model)
    heads = stored_input_actor(actor, PLAN_KEY)
    for part in aggregate.parts.values():
        part[SCENARIO_KEY] = frame_scenarios(cfg, len(part))
    held = (set(iterations[int(0.8 * len(iterations)):]) if args.hold_out == "last"
            else {iteration for position, iteration in enumerate(iterations) if position % 5 == 4})
    others = [iteration for iteration in iterations if iteration not in held]
    fitted = others[::max(1, round(1 / args.fit_share))]
    # the frames whose label is a plan the env would take, as the loop's fit counts them (the bounds too)
    fit, held_out = (frames[frames[EXPERT_PLAN_VALID_KEY]] for frames in (
        torch.cat([aggregate.parts[i] for i in fitted]), torch.cat([aggregate.parts[i] for i in sorted(held)])))
    print(f"{len(iterations)} iterations: fit on {len(fitted)} ({len(fit)} frames), held out {len(held)} "
          f"({args.hold_out}, {len(held_out)} frames); refined mode: {cfg.guidance.refined_mode}")
    parameters = [p for p in heads.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(parameters, lr=args.lr, eps=1e-5)
    generator = torch.Generator().manual_seed(0)
    start = time.perf_counter()
    for step in range(args.steps + 1):
        if step % 1000 == 0 or step == args.steps:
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
    print(scenario_table(heads, cfg, {"fit": fit, "held out": held_out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
