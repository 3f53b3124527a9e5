"""Environment throughput: veteranad/* scenarios vs raw highway-env on the same traffic.

One table, all rows measured in this run (timings are ratios, never asserts):

- each ``veteranad/*`` scenario driven by the constant-velocity policy: bare,
  with labels (BEV semantics + agent boxes in ``info``), with labels and
  the tiny camera rig (the default), and with the cameras and the expert's
  label (``expert_plan_label``: PDM-Closed's plan from every state, as the
  DAgger recipe trains); highway rows also as a ratio to raw;
- raw highway-env ``highway-fast-v0`` configured with the same lanes, vehicles,
  density, ego spacing, duration and 10 Hz simulation, ``policy_frequency=2`` so
  one step covers the same 0.5 s, ``ContinuousAction`` and its default
  Kinematics observation, driven by zero actions;

Each row: a warm-up, then a fixed number of policy steps, resets (when an
episode ends) included in the timed loop.  Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/env_throughput.py [--steps N] [--warmup N] [--seed S]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import envs  # noqa: E402,F401  (registers veteranad/*)
import highway_env  # noqa: E402,F401  (registers highway-fast-v0)
from rl_veteranad.common.config import load_yaml, merge  # noqa: E402
from envs.scenarios import SCENARIOS, env_id  # noqa: E402
from policies import make_policy  # noqa: E402


def time_env(env: gym.Env, act: Callable, reset_hook: Callable, steps: int, warmup: int, seed: int) -> dict:
    """Steps/s over ``steps`` policy steps after ``warmup`` ones; resets are inside the timed loop."""
    episode = [seed]

    def reset():
        obs, _ = env.reset(seed=episode[0])
        episode[0] += 1
        reset_hook(env)
        return obs

    def drive(count: int) -> int:
        """``count`` policy steps, resetting where an episode ends; returns how many resets that took."""
        nonlocal obs
        resets = 0
        for _ in range(count):
            obs, _, terminated, truncated, _ = env.step(act(obs, env))
            if terminated or truncated:
                obs = reset()
                resets += 1
        return resets

    obs = reset()
    drive(warmup)
    start = time.perf_counter()
    resets = drive(steps)
    wall = time.perf_counter() - start
    return {"steps_per_s": steps / wall, "resets": resets, "wall": wall}


# what each row of ours turns on: no extras, labels, labels + the tiny camera rig (the default), and the DAgger
# recipe's training env (the cameras and PDM-Closed's plan from every state, no BEV labels)
VARIANTS = {
    "bare": {"compute_labels": False, "cameras": None},
    "labels": {"compute_labels": True, "cameras": None},
    "labels+cameras": {"compute_labels": True, "cameras": "tiny"},
    "cameras+expert": {"compute_labels": False, "expert_plan_label": True, "cameras": "tiny"},
}


def ours(scenario: str, overrides: dict):
    env = gym.make(env_id(scenario), config=overrides)
    policy = make_policy("constant-velocity")
    return env, (lambda obs, e: policy.act(obs, e.unwrapped)), (lambda e: policy.reset(e.unwrapped))


def raw_highway():
    """highway-fast-v0 with our highway scenario's traffic and timing."""
    ours_cfg = merge(load_yaml("env/common.yaml"), load_yaml("env/highway.yaml"), strict=False)
    config = {
        "lanes_count": ours_cfg["lanes_count"],
        "vehicles_count": ours_cfg["vehicles_count"],
        "vehicles_density": ours_cfg["vehicles_density"],
        "ego_spacing": 2.0,  # ours places the ego with IDMVehicle.create_random(spacing=2.0)
        "duration": ours_cfg["duration"],
        "simulation_frequency": ours_cfg["simulation_frequency"],
        "policy_frequency": ours_cfg["policy_frequency"],
        "action": {"type": "ContinuousAction"},
        "offscreen_rendering": True,
    }
    env = gym.make("highway-fast-v0", config=config)
    zeros = np.zeros(env.action_space.shape, dtype=env.action_space.dtype)
    return env, (lambda obs, e: zeros), (lambda e: None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=400, help="timed policy steps per row")
    parser.add_argument("--warmup", type=int, default=20, help="untimed policy steps per row first")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS),
                        help="which rows of ours to measure")
    args = parser.parse_args()
    # gymnasium's passive checker on raw highway-env warns that consecutive infos share an object
    warnings.filterwarnings("ignore", message=".*share an object.*")

    common = load_yaml("env/common.yaml")
    step_seconds = 1.0 / common["policy_frequency"]

    rows = []
    raw = time_env(*raw_highway(), args.steps, args.warmup, args.seed)
    rows.append(("highway-env highway-fast-v0 (same traffic, zero action)", raw, None))
    for scenario in SCENARIOS:
        for variant in args.variants:
            overrides = VARIANTS[variant]
            r = time_env(*ours(scenario, overrides), args.steps, args.warmup, args.seed)
            ratio = r["steps_per_s"] / raw["steps_per_s"] if scenario == "highway" else None
            rows.append((f"veteranad/{scenario}-v0 constant-velocity {variant}", r, ratio))

    width = max(len(name) for name, _, _ in rows)
    print(f"env throughput: {args.steps} timed steps per row after {args.warmup} warm-up steps, "
          f"resets included; 1 step = {step_seconds} s simulated at {common['simulation_frequency']} Hz")
    header = f"{'env':<{width}}  {'steps/s':>8}  {'sim s/wall s':>12}  {'resets':>6}  {'ours/raw':>8}"
    print(header)
    print("-" * len(header))
    for name, r, ratio in rows:
        ratio_text = f"{ratio:8.2f}" if ratio is not None else f"{'-':>8}"
        print(f"{name:<{width}}  {r['steps_per_s']:8.1f}  {r['steps_per_s'] * step_seconds:12.1f}  "
              f"{r['resets']:6d}  {ratio_text}")


if __name__ == "__main__":
    main()
