"""Learning curves over training seeds: each recipe's val closed-loop scores from its PPO runs' history.json
(rl_veteranad.train.ppo), the mean over the runs and a 95 % bootstrap band (envs.intervals), against env steps.

    .venv/bin/python benchmarks/seed_curves.py --group heads runs/heads_s0 runs/heads_s1 runs/heads_s2 \\
        --group planning runs/planning_s0 runs/planning_s1 runs/planning_s2 --out docs/seed_curves.png

A group is one recipe: a label and its run directories, one per training seed.  One panel per val metric
(``--metric``, repeatable; by default PDMS, DS and the at-fault collision rate).  A group's curve is drawn at the
env steps that every one of its runs evaluated (runs of one recipe evaluate val at the same iterations; a run cut
short ends the curve there).  The band covers which training seeds were run, not the val episodes behind each
point, whose means alone history.json keeps; a group of one run is drawn without a band.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs.intervals import DEFAULT_REPS, mean_over_runs  # noqa: E402
from rl_veteranad.common.files import replacing  # noqa: E402

TITLES = {"pdms": "val closed-loop PDMS", "ds": "val DS", "rc": "val route completion",
          "at_fault_collision_rate": "val at-fault collision rate", "nc": "val NC", "dac": "val DAC",
          "ep": "val EP", "ttc": "val TTC", "comfort": "val comfort C"}
DEFAULT_METRICS = ("pdms", "ds", "at_fault_collision_rate")


def val_curves(histories: Sequence[dict], metric: str) -> tuple[list[int], np.ndarray]:
    """The env steps that every run's val evaluated ``metric`` at and the scores there, (runs, steps); ValueError
    for a run without such val entries or runs that share no env step."""
    by_run = []
    for index, history in enumerate(histories):
        entries = {entry["frames"]: entry[metric] for entry in history.get("val", [])
                   if entry.get(metric) is not None}
        if not entries:
            raise ValueError(f"run {index} has no val entries with {metric!r} in its history.json (val ran at no "
                             "iteration, or the run predates that metric)")
        by_run.append(entries)
    frames = sorted(set.intersection(*(set(entries) for entries in by_run)))
    if not frames:
        raise ValueError(f"the runs share no env step at which val evaluated {metric!r}")
    return frames, np.array([[entries[step] for step in frames] for entries in by_run])


def plot_seed_curves(groups: Mapping[str, Sequence[dict]], out: str | Path, metrics: Sequence[str] = DEFAULT_METRICS,
                     reps: int = DEFAULT_REPS, seed: int = 0) -> Path:
    """Draw one panel per metric, one mean curve per group (label -> its runs' histories) with its bootstrap band
    where the group has several runs, into the PNG ``out``."""
    figure = Figure(figsize=(4.6 * len(metrics), 3.6), dpi=100, layout="constrained")
    axes = np.atleast_1d(figure.subplots(1, len(metrics)))
    for ax, metric in zip(axes, metrics):
        for label, histories in groups.items():
            try:
                frames, scores = val_curves(histories, metric)
            except ValueError as error:
                raise ValueError(f"group {label!r}: {error}") from error
            seeds = f"{len(histories)} training seed" + ("s" if len(histories) > 1 else "")
            line, = ax.plot(frames, scores.mean(axis=0), "o-", markersize=3, label=f"{label} ({seeds})")
            if len(histories) > 1:
                _, low, high = mean_over_runs(scores, reps, seed)
                ax.fill_between(frames, low, high, color=line.get_color(), alpha=0.25, linewidth=0)
        ax.set_title(TITLES.get(metric, f"val {metric}"), fontsize=10)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    figure.suptitle("mean over training seeds, 95 % bootstrap band", fontsize=10)
    with replacing(out) as temporary:
        figure.savefig(temporary)
    return Path(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--group", action="append", nargs="+", required=True, metavar=("LABEL", "RUN"),
                        help="a recipe's label and its PPO run directories (each with history.json), one per "
                             "training seed; repeat for several recipes")
    parser.add_argument("--metric", action="append", choices=sorted(TITLES),
                        help=f"a val metric to draw; repeatable (default: {' '.join(DEFAULT_METRICS)})")
    parser.add_argument("--reps", type=int, default=DEFAULT_REPS, help="bootstrap repetitions (default: %(default)s)")
    parser.add_argument("--out", required=True, help="the PNG to write")
    args = parser.parse_args(argv)
    groups = {}
    for label, *runs in args.group:
        if not runs:
            parser.error(f"--group {label}: name its run directories after the label")
        missing = [run for run in runs if not (Path(run) / "history.json").is_file()]
        if missing:
            parser.error(f"no history.json in {missing}: pass run directories written by rl_veteranad.train.ppo")
        groups[label] = [json.loads((Path(run) / "history.json").read_text()) for run in runs]
    try:
        out = plot_seed_curves(groups, args.out, args.metric or DEFAULT_METRICS, args.reps)
    except ValueError as error:
        parser.error(str(error))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
