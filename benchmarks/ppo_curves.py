"""Learning curves of several PPO runs side by side, from their history.json (rl_veteranad.train.ppo).

    .venv/bin/python benchmarks/ppo_curves.py runs/ppo runs/ppo_scratch runs/ppo_mlp --out docs/ppo_runs.png

Three panels over env steps: the training episode return (mean over the episodes that ended in each
iteration), the per-step DAC of the training batches, and the val closed-loop PDMS of the deterministic actor.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

PANELS = (("train", "episode_return", "train episode return"), ("train", "dac", "train DAC / step"),
          ("val", "pdms", "val closed-loop PDMS"))


def curve(history: dict, part: str, key: str) -> list[tuple[int, float]]:
    """(env steps, value) of one panel; an iteration in which no episode ended has no return and is left out."""
    return [(h["frames"], h[key]) for h in history[part] if h.get(key) is not None]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", help="PPO run directories (each with history.json)")
    parser.add_argument("--out", required=True, help="the PNG to write")
    args = parser.parse_args(argv)
    missing = [run for run in args.runs if not (Path(run) / "history.json").is_file()]
    if missing:
        parser.error(f"no history.json in {missing}: pass run directories written by rl_veteranad.train.ppo")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PANELS), figsize=(15, 3.8))
    for run in args.runs:
        history = json.loads((Path(run) / "history.json").read_text())
        for ax, (part, key, title) in zip(axes, PANELS):
            ax.plot(*zip(*curve(history, part, key)), "o-" if part == "val" else "-", label=run, markersize=3)
            ax.set_title(title)
    for ax in axes:
        ax.set_xlabel("env steps")
        ax.legend(fontsize=8)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
