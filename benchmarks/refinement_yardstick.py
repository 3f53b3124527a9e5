"""Does a heads-only run's window-reading refinement predict the expert's lateral correction?  Scored on the
imitation's own states, beside an offline fit of the same head.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/refinement_yardstick.py runs/dagger/last.pt \
        --init results/issue14_default_pretrain/imitation.pt --episodes 16 --steps data/yardstick.npz

Drives ``--episodes`` val episodes per scenario with the ``--init`` checkpoint (the planner that an
``optim.train=heads`` run freezes; argmax mode, no refinement) and records at every step each mode's Q_traj and
P_f, the argmax mode, F_BEV's cells around the ego (``actor.refinement_window``'s default) and PDM-Closed's plan
from the state (``benchmarks/pose_probe.py``'s recording).  The target is the correction the driven mode needs:
the expert's y minus the argmax mode's P_f y, at 1, 2 and 4 s.  Then:

1. the yardstick: a fresh refinement head as the actor builds it (``actor.refinement_bev=64`` beside the mode's
   Q_traj, last layer zero, ``delta_max`` tanh bound [2, 2, 0.2]) fitted by Adam (lr 1e-3, 128 steps a
   minibatch) to the expert plan by the guidance's L1 on x, y and heading of the argmax mode
   (``guidance.refined_mode=driven``) on the first 75 % of the seeds; held-out R^2 of its lateral correction
   after 160 and 2,000 steps;
2. each CHECKPOINT (a heads-only run from ``--init``: its planner is the recorded one): the same R^2 of its own
   refinement on every recorded step, and its mean |delta y| and |delta x| over the waypoints.

The recorded window is flat (pose_probe's), so the embedding's own layers (``EgoBEV.embed``) read it.
R^2 near 0 with a |delta y| of tens of cm: the refinement moves the plan across, but not where the expert does.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from sklearn.metrics import r2_score

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pose_probe  # noqa: E402
from policies.checkpoint_policy import CheckpointPolicy  # noqa: E402
from policies.veteranad_actor.actor import EgoBEV, ResidualHead  # noqa: E402
from rl_veteranad.common.checkpoint import load_checkpoint  # noqa: E402

RECORDED = ("Q_traj", "P_f", "chosen", "F_BEV around the ego", "expert plan")
YARDSTICK_DELTA_MAX = (2.0, 2.0, 0.2)
YARDSTICK_STEPS = (160, 2000)


def record(init: str, scenarios: list[str], episodes: int, steps: Path | None) -> dict[str, np.ndarray]:
    if steps is not None and steps.exists():
        stored = dict(np.load(steps))
        if missing := sorted({*RECORDED, "index", "episode"} - set(stored)):
            raise SystemExit(f"error: --steps {steps} lacks {missing}: delete it, and the drive records it again")
        return stored
    recorded, index, episode = pose_probe.drive(init, scenarios, episodes)
    out = {k: recorded[k] for k in RECORDED} | {"index": index, "episode": episode}
    if steps is not None:
        np.savez(steps, **out)
    return out


def refined_plans(ego: EgoBEV, head: ResidualHead, bound: torch.Tensor, queries: torch.Tensor, window: torch.Tensor,
                  driven: torch.Tensor) -> torch.Tensor:
    """The driven modes refined as the actor refines them: P_f + delta_max tanh(mu), mu from the mode's Q_traj and
    the embedded window (flat, as pose_probe records it)."""
    return driven + bound * torch.tanh(head(torch.cat([queries, ego.embed(window)], -1)))


def table_row(label: str, scenario: str, refined: torch.Tensor, driven: torch.Tensor, expert: torch.Tensor,
              rows: np.ndarray) -> str:
    """R^2 of the refinement's lateral correction against the expert's at each horizon, and how far it moves."""
    r2 = [r2_score((expert - driven)[rows, w, 1].numpy(), (refined - driven)[rows, w, 1].numpy())
          for w in pose_probe.HORIZON_WAYPOINTS.values()]
    moved = (refined - driven)[rows].abs().mean((0, 1))
    return f"| {label} | {scenario} | {' / '.join(f'{v:.2f}' for v in r2)} | {moved[1]:.2f} / {moved[0]:.2f} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", nargs="*", help="heads-only runs' checkpoints from --init")
    parser.add_argument("--init", required=True, help="the planner the recording drives and the runs froze")
    parser.add_argument("--episodes", type=int, default=16, help="val episodes per scenario (default: %(default)s)")
    parser.add_argument("--scenarios", nargs="+", default=["highway", "merge"])
    parser.add_argument("--steps", type=Path, help="an .npz of the recorded steps: read if it exists, else written")
    args = parser.parse_args()
    torch.set_num_threads(1)
    data = record(args.init, args.scenarios, args.episodes, args.steps)
    cfg = CheckpointPolicy(args.init).model.cfg
    steps = np.arange(len(data["chosen"]))
    window = torch.as_tensor(data["F_BEV around the ego"]).float()
    queries = torch.as_tensor(data["Q_traj"]).float()[steps, data["chosen"]]
    driven = torch.as_tensor(data["P_f"]).float()[steps, data["chosen"]]
    expert = torch.as_tensor(data["expert plan"]).float()
    scenario_of = data["episode"] // args.episodes
    held_out = data["index"] >= round(0.75 * args.episodes)
    horizons = " / ".join(pose_probe.HORIZON_WAYPOINTS)

    torch.manual_seed(0)
    ego, head = EgoBEV(cfg, 64, pose_probe.WINDOW), ResidualHead(cfg.channels + 64, 64, tuple(driven.shape[-2:]))
    bound = torch.tensor(YARDSTICK_DELTA_MAX)
    optimizer = torch.optim.Adam([*ego.parameters(), *head.parameters()], lr=1e-3)
    fitted, rng = np.flatnonzero(~held_out), np.random.default_rng(0)
    snapshots = {}
    for step in range(1, max(YARDSTICK_STEPS) + 1):
        rows = torch.as_tensor(rng.choice(fitted, 128))
        loss = (refined_plans(ego, head, bound, queries[rows], window[rows], driven[rows]) - expert[rows]).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step in YARDSTICK_STEPS:
            with torch.no_grad():
                snapshots[step] = refined_plans(ego, head, bound, queries, window, driven)
    print(f"{args.init}: {len(steps)} steps of {args.episodes} val episodes per scenario\n\n"
          f"| refinement | scenario | R^2 of the lateral correction at {horizons} | mean abs delta y / x [m] |\n"
          "|---|---|---:|---:|")
    rows_of = {name: (scenario_of == number) for number, name in enumerate(args.scenarios)}
    for step, refined in snapshots.items():
        for name, rows in rows_of.items():
            print(table_row(f"yardstick, {step} steps (held out)", name, refined, driven, expert, rows & held_out))
    for path in args.checkpoints:
        checkpoint = load_checkpoint(path, kind="ppo")
        state, actor = checkpoint["actor_state"], checkpoint["config"]["actor"]
        if not actor.get("refinement_bev"):
            raise SystemExit(f"error: {path}'s refinement reads no F_BEV window (actor.refinement_bev=0): pass "
                             "checkpoints of runs with actor.refinement_bev > 0")
        window = actor.get("refinement_window", pose_probe.WINDOW)
        if window != pose_probe.WINDOW:
            raise SystemExit(f"error: {path}'s refinement reads F_BEV's window {window} m, the recorded steps hold "
                             f"{pose_probe.WINDOW} m (pose_probe.py): score checkpoints of that window")
        trained_ego = EgoBEV(cfg, actor["refinement_bev"], window)
        trained_head = ResidualHead(cfg.channels + actor["refinement_bev"], actor["refinement_hidden"],
                                    tuple(driven.shape[-2:]))
        for module, prefix in ((trained_ego, "ego_bev."), (trained_head, "refinement.")):
            module.load_state_dict({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})
        with torch.no_grad():
            refined = refined_plans(trained_ego, trained_head, torch.tensor(actor["delta_max"]), queries, window,
                                    driven)
        for name, rows in rows_of.items():
            print(table_row(path, name, refined, driven, expert, rows))


if __name__ == "__main__":
    main()
