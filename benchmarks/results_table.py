"""The README's results tables from the runs on disk: closed- and open-loop scores (envs.evaluate's metrics.json)
beside what each planner cost to train (env steps and wall time of rl_veteranad.pretrain / rl_veteranad.ppo).

    .venv/bin/python benchmarks/results_table.py [benchmarks/results.yaml] [--out runs/results.md]

benchmarks/results.yaml lists the tables and their rows; each row names an evaluated policy by the eval run
directory and the policy's key in it (``--policy`` name or ``--checkpoint`` path), and the training run
directories behind it.  A row whose runs are missing is printed as missing (with the path), not skipped.
Training cost:
  - imitation: the expert's env steps in the demonstrations (train frames, 0.5 s plans) and the wall time of
    collecting them plus training (the pretrain run's metrics.json timings);
  - PPO: the env steps of the evaluated checkpoint (its ``frames``) and the wall time of the run's iterations up
    to it (collect + update from history.json; the periodic val evaluations are not counted), and in brackets
    the whole run's, where PPO's best checkpoint by val came before its end.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rl_veteranad.common.tables import pipe_table  # noqa: E402

CLOSED = (("pdms", "PDMS"), ("nc", "NC"), ("dac", "DAC"), ("ep", "EP"), ("ttc", "TTC"), ("comfort", "C"),
          ("ds", "DS"), ("sr", "SR"), ("at_fault_collision_rate", "at-fault"))
OPEN = (("PDMS", "OL PDMS"), ("L2_avg", "OL L2 avg [m]"))
SCENARIOS = ("highway", "merge", "roundabout", "intersection")


class MissingRun(Exception):
    pass


def read_json(path: Path) -> dict:
    if not path.is_file():
        raise MissingRun(str(path))
    return json.loads(path.read_text())


def aggregates(run: str, policy: str) -> dict:
    metrics = read_json(Path(run) / "metrics.json")["aggregates"]
    if policy not in metrics:
        raise MissingRun(f"{run}: no policy {policy!r} (it has {sorted(metrics)})")
    return metrics[policy]


def imitation_cost(run_dir: Path) -> tuple[int, float]:
    metrics = read_json(run_dir / "metrics.json")
    timings = metrics["timings"]
    return metrics["train_frames"], timings["collection_s"] + timings["training_s"]


def ppo_cost(checkpoint: Path) -> tuple[int, float, int, float]:
    """Env steps of the checkpoint and the run's collect + update seconds up to it; the same for the whole run."""
    if not checkpoint.is_file():
        raise MissingRun(str(checkpoint))
    frames = torch.load(checkpoint, map_location="cpu", weights_only=True)["frames"]
    history = read_json(checkpoint.parent / "history.json")["train"]
    seconds = run_seconds = 0.0
    previous = 0
    for entry in history:
        run_seconds += (entry["frames"] - previous) / entry["fps"]
        if entry["frames"] <= frames:
            seconds = run_seconds
        previous = entry["frames"]
    return frames, seconds, previous, run_seconds


def training_cost(row: dict) -> tuple[str, str]:
    """Env steps and wall minutes to the evaluated checkpoint; for PPO also the whole run's (PPO keeps the best
    checkpoint by val, which can come before the end of the run)."""
    steps, minutes = [], []
    imitation_s = 0.0
    if "pretrain" in row:
        frames, imitation_s = imitation_cost(Path(row["pretrain"]))
        steps.append(f"{frames:,} expert")
    if "ppo" in row:
        frames, seconds, run_frames, run_seconds = ppo_cost(Path(row["ppo"]))
        steps.append(f"{frames:,} PPO" + (f" (of {run_frames:,})" if run_frames != frames else ""))
        minutes = [imitation_s + seconds, imitation_s + run_seconds]
    elif "pretrain" in row:
        minutes = [imitation_s]
    if not steps:
        return "-", "-"
    wall = f"{minutes[0] / 60:.0f}" + (f" (of {minutes[1] / 60:.0f})" if len(minutes) == 2 and
                                       round(minutes[1] / 60) != round(minutes[0] / 60) else "")
    return " + ".join(steps), wall


def fmt(value, key: str) -> str:
    if value is None:
        return "-"
    return f"{100 * value:.1f} %" if key == "at_fault_collision_rate" else f"{value:.3f}" if key != "L2_avg" \
        else f"{value:.2f}"


def overall_cells(row: dict) -> list[str]:
    closed = aggregates(*row["closed"])["overall"]
    cells = [str(closed["episodes"] // len(SCENARIOS)), *(fmt(closed[k], k) for k, _ in CLOSED)]
    if "open" in row:
        opened = aggregates(*row["open"])["overall"]
        cells += [fmt(opened[k], k) for k, _ in OPEN]
    else:
        cells += ["-"] * len(OPEN)
    return cells + list(training_cost(row))


def scenario_cells(row: dict) -> list[str]:
    closed = aggregates(*row["closed"])
    return [f"{closed[s]['pdms']:.3f} / {100 * closed[s]['at_fault_collision_rate']:.0f} %" for s in SCENARIOS]


def table(head: list[str], rows: list[dict], cells: Callable[[dict], list[str]]) -> list[str]:
    """One line per row: its name and ``cells(row)``, or the run it misses, the other cells left blank."""
    lines = []
    for row in rows:
        try:
            line = cells(row)
        except MissingRun as missing:
            line = [f"missing: {missing}"] + [""] * (len(head) - 2)
        lines.append([row["name"], *line])
    return pipe_table(head, lines)


def overall_table(rows: list[dict]) -> list[str]:
    head = ["policy", "seeds / scenario", *(label for _, label in CLOSED), *(label for _, label in OPEN),
            "env steps trained", "train wall [min]"]
    return table(head, rows, overall_cells)


def scenario_table(rows: list[dict]) -> list[str]:
    return table(["policy", *(f"{s} PDMS / at-fault" for s in SCENARIOS)], rows, scenario_cells)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("spec", nargs="?", default=str(Path(__file__).with_name("results.yaml")))
    parser.add_argument("--out", help="also write the tables to this markdown file")
    args = parser.parse_args(argv)
    spec = yaml.safe_load(Path(args.spec).read_text())
    lines: list[str] = []
    for table in spec["tables"]:
        lines += [f"### {table['title']}", "", *overall_table(table["rows"]), ""]
        if table.get("per_scenario"):
            lines += ["Closed-loop PDMS / at-fault collision rate per scenario:", "",
                      *scenario_table(table["rows"]), ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
