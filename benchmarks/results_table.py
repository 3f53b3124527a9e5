"""The README's results tables from the runs on disk: closed- and open-loop scores (envs.evaluate's metrics.json)
beside what each planner cost to train (env steps and wall time of rl_veteranad.pretrain / rl_veteranad.ppo).

    .venv/bin/python benchmarks/results_table.py [benchmarks/results.yaml] [--out runs/results.md]
    .venv/bin/python benchmarks/results_table.py --check README.md    # exit 1 if a README table differs
    .venv/bin/python benchmarks/results_table.py --write README.md    # rebuild the README's tables in place

A spec (benchmarks/results.yaml, results/*/results.yaml) lists the tables and their rows; each row names an
evaluated policy by the eval run directory and the policy's key in it (``--policy`` name or ``--checkpoint``
path), and the training run directories behind it.  A row whose runs are missing is printed as missing (with the
path), not skipped.  The open-loop columns appear when a row of the table has open-loop scores.  In the README,
a table built from a spec sits between ``<!-- results_table SPEC -->`` and ``<!-- /results_table -->``;
``--check`` rebuilds every such block from the files and names each that differs (tests/test_results_table.py
runs it on the README).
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
import re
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


def imitation_cost(metrics_path: Path) -> tuple[int, float]:
    """The expert's env steps in a pretrain run's demonstrations and its collection + training seconds, from the
    run's metrics.json."""
    metrics = read_json(metrics_path)
    timings = metrics["timings"]
    return metrics["train_frames"], timings["collection_s"] + timings["training_s"]


def ppo_cost(checkpoint: Path, history_path: Path | None = None) -> tuple[int, float, int, float]:
    """Env steps of the checkpoint and the run's collect + update seconds up to it; the same for the whole run
    (from the run's history.json, by default beside the checkpoint)."""
    if not checkpoint.is_file():
        raise MissingRun(str(checkpoint))
    frames = torch.load(checkpoint, map_location="cpu", weights_only=True)["frames"]
    history = read_json(history_path or checkpoint.parent / "history.json")["train"]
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
    if "pretrain" in row:  # the run directory, or its metrics.json as shipped under another name
        path = Path(row["pretrain"])
        frames, imitation_s = imitation_cost(path if path.suffix == ".json" else path / "metrics.json")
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


def overall_cells(row: dict, open_loop: bool) -> list[str]:
    closed = aggregates(*row["closed"])["overall"]
    cells = [str(closed["episodes"] // len(SCENARIOS)), *(fmt(closed[k], k) for k, _ in CLOSED)]
    if open_loop:
        opened = aggregates(*row["open"])["overall"] if "open" in row else {}
        cells += [fmt(opened.get(k), k) for k, _ in OPEN]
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
    open_loop = any("open" in row for row in rows)
    head = ["policy", "seeds / scenario", *(label for _, label in CLOSED),
            *(label for _, label in OPEN if open_loop), "env steps trained", "train wall [min]"]
    return table(head, rows, lambda row: overall_cells(row, open_loop))


def scenario_table(rows: list[dict]) -> list[str]:
    return table(["policy", *(f"{s} PDMS / at-fault" for s in SCENARIOS)], rows, scenario_cells)


def render(spec_path: str | Path) -> str:
    """The markdown of a spec's tables: each one's title, its overall table and, with ``per_scenario``, the
    per-scenario one."""
    spec = yaml.safe_load(Path(spec_path).read_text())
    lines: list[str] = []
    for table in spec["tables"]:
        lines += [f"**{table['title']}**", "", *overall_table(table["rows"]), ""]
        if table.get("per_scenario"):
            lines += ["Closed-loop PDMS / at-fault collision rate per scenario:", "",
                      *scenario_table(table["rows"]), ""]
    return "\n".join(lines).rstrip("\n")


BLOCK = re.compile(r"(<!-- results_table (\S+) -->\n)(.*?)(<!-- /results_table -->)", re.S)


def rebuild_readme(text: str) -> tuple[str, list[str]]:
    """``text`` with every results_table block rebuilt from its spec, and one line per block that differed: the
    spec, and the block's first differing line as the README has it and as the rebuild has it."""
    differences = []

    def rebuild(match: re.Match) -> str:
        built = render(match[2])
        ours, theirs = match[3].strip().splitlines(), built.splitlines()
        if ours != theirs:
            i = next((i for i, (a, b) in enumerate(zip(ours, theirs)) if a != b), min(len(ours), len(theirs)))
            line = lambda lines: repr(lines[i]) if i < len(lines) else "(nothing)"  # noqa: E731
            differences.append(f"{match[2]}, line {i + 1}: the README has {line(ours)}, the rebuild {line(theirs)}")
        return f"{match[1]}{built}\n{match[4]}"

    return BLOCK.sub(rebuild, text), differences


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("spec", nargs="?", default=str(Path(__file__).with_name("results.yaml")))
    parser.add_argument("--out", help="also write the tables to this markdown file")
    parser.add_argument("--check", metavar="README", help="rebuild the README's results_table blocks; exit 1 if "
                        "any differs from the README")
    parser.add_argument("--write", metavar="README", help="rebuild the README's results_table blocks in place")
    args = parser.parse_args(argv)
    readme = args.check or args.write
    if readme:
        text = Path(readme).read_text()
        rebuilt, differences = rebuild_readme(text)
        if not BLOCK.search(text):
            print(f"{readme} holds no <!-- results_table SPEC --> block", file=sys.stderr)
            return 1
        for difference in differences:
            print(f"{readme}: table of {difference}", file=sys.stderr)
        if args.write:
            Path(readme).write_text(rebuilt)
            return 0
        return 1 if differences else 0
    text = render(args.spec)
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
