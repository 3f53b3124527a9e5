"""Per-render wall time of the camera rigs (configs/env/cameras/*.yaml) on real scenario states.

    .venv/bin/python benchmarks/render_cost.py [--scenarios highway merge ...] [--rigs tiny paper] [--steps 4]

Each scenario is reset (seed 0) and driven ``--steps`` plans by the IDM expert, so that
traffic is around the ego; then each rig renders that state ``--repeats`` times (after one
warm-up render, which also builds the marking dilations the rig needs) and the median and
90th percentile are printed.  Single process, numpy only: what one env worker pays per step.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.sensors import load_rig  # noqa: E402
from rl_veteranad.eval.sensors_preview import scenario_state  # noqa: E402


def time_render(rig, base, agents, repeats: int) -> np.ndarray:
    ego = base.vehicle
    rig.render(base.road_map, ego.position, ego.heading, agents)  # warm-up
    times = np.empty(repeats)
    for k in range(repeats):
        start = time.perf_counter()
        rig.render(base.road_map, ego.position, ego.heading, agents)
        times[k] = time.perf_counter() - start
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", nargs="+", default=["highway"])
    parser.add_argument("--rigs", nargs="+", default=["tiny", "paper"])
    parser.add_argument("--steps", type=int, default=4, help="IDM plans driven before timing")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=0, help="renders per rig (0: 200 under 50k pixels, else 20)")
    args = parser.parse_args()

    rigs = {name: load_rig(name) for name in args.rigs}
    print(f"# render cost, numpy {np.__version__}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs visible, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}")
    header = f"{'scenario':<13} {'rig':<6} {'cameras':<12} {'pixels':>8} {'boxes':>5} " \
             f"{'median ms':>9} {'p90 ms':>7} {'renders/s':>9}"
    print(header)
    print("-" * len(header))
    for scenario in args.scenarios:
        env, obs, _ = scenario_state(scenario, args.seed, args.steps)
        base = env.unwrapped
        agents = obs["agents"]
        boxes = int((agents[:, 7] > 0).sum())
        for name, rig in rigs.items():
            n, _, h, w = rig.image_shape
            repeats = args.repeats or (200 if n * h * w < 50_000 else 20)
            times = time_render(rig, base, agents, repeats) * 1000
            median = float(np.median(times))
            print(f"{scenario:<13} {name:<6} {f'{n}x{w}x{h}':<12} {n * h * w:>8} {boxes:>5} "
                  f"{median:>9.2f} {np.percentile(times, 90):>7.2f} {1000 / median:>9.0f}")
        env.close()


if __name__ == "__main__":
    main()
