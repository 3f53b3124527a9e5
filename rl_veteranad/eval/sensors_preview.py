"""python -m rl_veteranad.eval.sensors_preview: the camera rig rendered on a scenario state, with its BEV label, as
one PNG.

    python -m rl_veteranad.eval.sensors_preview --scenario highway --seed 0 --rig paper --out X.png

What the README's "What the planner sees" pictures (docs/sensors_*.png) are made with; ``--marks`` crosses the
projected centres of the vehicles' boxes, a calibration check by eye.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from envs.pdm_closed import PDMClosedPlanner  # noqa: E402
from envs.scenarios import env_id  # noqa: E402
from envs.sensors import MARKING, ROAD, load_rig  # noqa: E402

BEV_COLOURS = np.array([[40, 40, 40], ROAD, MARKING, [220, 40, 40]], dtype=np.uint8)


def scenario_state(scenario: str, seed: int, steps: int):
    """A scenario's env after ``steps`` plans of the PDM-Closed planner from a reset with ``seed``."""
    env = gym.make(env_id(scenario))
    obs, info = env.reset(seed=seed)
    base = env.unwrapped
    planner = PDMClosedPlanner()
    for _ in range(steps):
        obs, _, terminated, truncated, info = env.step(planner.plan(base).plan)
        if terminated or truncated:
            break
    return env, obs, info


def compose_look(images: np.ndarray, bev: np.ndarray | None, names: list[str], out: str, title: str = "",
                 marks: np.ndarray | None = None, ego_cell: tuple[float, float] | None = None) -> None:
    """Three images side by side (in the order given) and the BEV label (forward up, left left) under them.

    ``marks`` (N_cam, M, 2): pixel coordinates to cross (NaN: none); ``ego_cell``: (i, j) of the ego
    in the BEV label's cells, drawn as a triangle.
    """
    n, _, h, w = images.shape
    rows = 2 if bev is not None else 1
    fig_w = 4.0 * n
    img_h = fig_w * h / (w * n)
    bev_h = 0 if bev is None else min(6.0, fig_w * 0.5)
    fig = plt.figure(figsize=(fig_w, img_h + bev_h + 0.6), dpi=max(100, int(w * n / fig_w)))
    grid = fig.add_gridspec(rows, n, height_ratios=[img_h, bev_h] if rows == 2 else [img_h], hspace=0.08, wspace=0.02,
                            left=0.01, right=0.99, bottom=0.01, top=0.93)
    for k in range(n):
        ax = fig.add_subplot(grid[0, k])
        ax.imshow(images[k].transpose(1, 2, 0), interpolation="nearest")
        if marks is not None:
            m = marks[k]
            m = m[np.isfinite(m).all(axis=1)]
            ax.scatter(m[:, 0], m[:, 1], s=12, marker="+", c="black", linewidths=0.8)
            ax.set_xlim(-0.5, w - 0.5)
            ax.set_ylim(h - 0.5, -0.5)
        ax.set_title(names[k], fontsize=9)
        ax.axis("off")
    if bev is not None:
        ax = fig.add_subplot(grid[1, :])
        ax.imshow(BEV_COLOURS[bev[::-1, ::-1]], interpolation="nearest")
        if ego_cell is not None:
            ax.scatter([bev.shape[1] - 0.5 - ego_cell[1]], [bev.shape[0] - 0.5 - ego_cell[0]], marker="^", s=40,
                       c="deepskyblue", edgecolors="black", linewidths=0.5)
        ax.set_title("BEV label (forward up; ego: triangle): background / drivable / lane marking / vehicle",
                     fontsize=9)
        ax.axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(out, bbox_inches="tight")
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Render the camera rig on a scenario state and save a PNG.")
    parser.add_argument("--scenario", default="highway")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=0, help="plans driven by the IDM expert before rendering")
    parser.add_argument("--rig", default="paper", help="configs/env/cameras/<rig>.yaml or a path")
    parser.add_argument("--scale", type=float, default=1.0, help="resolution factor on the rig")
    parser.add_argument("--marks", action="store_true", help="mark the projected box centres (calibration check)")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)

    rig = load_rig(args.rig)
    if args.scale != 1.0:
        rig = rig.scaled(args.scale)
    env, obs, info = scenario_state(args.scenario, args.seed, args.steps)
    base = env.unwrapped
    ego = base.vehicle
    rows = obs["agents"]
    images = rig.render(base.road_map, ego.position, ego.heading, rows)
    marks = None
    if args.marks:
        valid = rows[rows[:, 7] > 0]
        centres = np.concatenate([valid[:, :2], np.full((len(valid), 1), rig.vehicle_height / 2)], axis=1)
        uv, visible = rig.project(centres)
        marks = np.where(visible[..., None], uv, np.nan)
    bev = info.get("bev_semantics", base.bev_semantics())
    bev_cfg = base.config["bev"]
    ego_cell = (-bev_cfg["x_min"] / bev_cfg["resolution"], -bev_cfg["y_min"] / bev_cfg["resolution"])
    # left to right on the page: front-left, front, front-right (highest yaw first)
    order = np.argsort([-c.yaw_deg for c in rig.cameras])
    compose_look(images[order], bev, [rig.names[k] for k in order], args.out,
                 title=f"{args.scenario} seed {args.seed} step {args.steps}, rig {args.rig} "
                       f"({rig.cameras[0].width}x{rig.cameras[0].height})",
                 marks=None if marks is None else marks[order], ego_cell=ego_cell)
    env.close()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
