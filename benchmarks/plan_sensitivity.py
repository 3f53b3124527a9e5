"""How much do a planner's modes answer their input?  P_f under a swapped scene and a perturbed ego status.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/plan_sensitivity.py results/issue14_default_pretrain/imitation.pt \
        --seeds 3

A planner that corrects its course must move its plans with what it sees.  This takes the first frame of
``--seeds`` val episodes per scenario and runs each checkpoint's planner on every frame twice: as observed, and
with one thing changed: the scene (every observation but the ego status) replaced by a frame of another
scenario, the speed raised by 2 m/s, the yaw rate moved by 0.05 rad/s either way, the command switched to turning
left.  It prints the mean |change| of P_f's x and y at 1 s and 4 s over all modes and frames.  For scale: at the
same speed, two such scenes call for plans metres apart across (a roundabout entry against a straight lane), and
2 m/s more speed moves a plan's 4 s point about 8 m ahead.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402,F401  (registers the veteranad/* scenarios)
from envs.driving_env import EGO_STATUS_FIELDS  # noqa: E402
from envs.scenarios import SCENARIOS, resolve_env_configs, scenario_seeds  # noqa: E402
from policies.checkpoint_policy import CheckpointPolicy  # noqa: E402
from policies.veteranad_actor.actor import observation_keys, run_planner  # noqa: E402

SPEED, YAW_RATE = EGO_STATUS_FIELDS.index("speed"), EGO_STATUS_FIELDS.index("yaw_rate")
COMMAND_LEFT = EGO_STATUS_FIELDS.index("command_left")
COMMANDS = [i for i, name in enumerate(EGO_STATUS_FIELDS) if name.startswith("command")]
WAYPOINTS = {"1 s": 1, "4 s": 7}  # waypoint i is at 0.5 (i + 1) s


def first_frames(scenarios: list[str], seeds: int) -> list[tuple[str, dict]]:
    """(scenario, observation) of the first frame of ``seeds`` val episodes per scenario."""
    configs = resolve_env_configs(scenarios, {})
    frames = []
    for scenario in scenarios:
        env = gym.make(f"veteranad/{scenario}-v0", config=configs[scenario])
        frames += [(scenario, env.reset(seed=int(seed))[0]) for seed in scenario_seeds(configs[scenario], "val", seeds)]
        env.close()
    return frames


def with_ego_status(observation: dict, *, add: tuple[int, float] | None = None, command: int | None = None) -> dict:
    """``observation`` with its ego status changed: ``add`` (field, amount) added to one field, or the one-hot
    ``command`` set."""
    status = np.array(observation["ego_status"], dtype=np.float32)
    if add is not None:
        status[add[0]] += add[1]
    if command is not None:
        status[COMMANDS] = 0.0
        status[command] = 1.0
    return {**observation, "ego_status": status}


@torch.no_grad()
def modes(policy: CheckpointPolicy, observation: dict) -> np.ndarray:
    inputs = (torch.as_tensor(np.asarray(observation[k]))[None] for k in observation_keys(policy.model))
    return run_planner(policy.model, *inputs)["trajectories"][0].numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--seeds", type=int, default=3, help="val episodes' first frames per scenario")
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=list(SCENARIOS))
    args = parser.parse_args()
    if len(args.scenarios) < 2:
        parser.error("the scene swap takes a frame of another scenario: name at least two --scenarios")
    torch.set_num_threads(1)
    frames = first_frames(args.scenarios, args.seeds)
    # each frame's scene is swapped for the frame args.seeds further on: the same index in the next scenario
    others = [frames[(i + args.seeds) % len(frames)][1] for i in range(len(frames))]
    changes = {
        "scene of another scenario": lambda i, o: {**others[i], "ego_status": o["ego_status"]},
        "speed + 2 m/s": lambda i, o: with_ego_status(o, add=(SPEED, 2.0)),
        "yaw rate + 0.05 rad/s": lambda i, o: with_ego_status(o, add=(YAW_RATE, 0.05)),
        "yaw rate - 0.05 rad/s": lambda i, o: with_ego_status(o, add=(YAW_RATE, -0.05)),
        "command: left": lambda i, o: with_ego_status(o, command=COMMAND_LEFT),
    }
    print(f"{len(frames)} frames ({args.seeds} val seeds' first frames of {', '.join(args.scenarios)}); mean |change "
          "of P_f| over all modes and frames [m]\n")
    print("| checkpoint | change | " + " | ".join(f"x at {h} | y at {h}" for h in WAYPOINTS) + " |")
    print("|---|---|" + "---:|" * (2 * len(WAYPOINTS)))
    for path in args.checkpoints:
        policy = CheckpointPolicy(path)
        as_observed = [modes(policy, observation) for _, observation in frames]
        for name, change in changes.items():
            shift = np.stack([np.abs(modes(policy, change(i, observation)) - as_observed[i])
                              for i, (_, observation) in enumerate(frames)])
            cells = [f"{shift[:, :, w, axis].mean():.3f}" for w in WAYPOINTS.values() for axis in (0, 1)]
            print(f"| {path} | {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
