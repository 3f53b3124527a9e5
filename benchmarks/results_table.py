"""The results tables of the README and docs/ from the runs on disk: closed- and open-loop scores (veteranad evaluate's
metrics.json) beside what each planner cost to train (env steps and wall time of rl_veteranad.train.pretrain / ppo).

    .venv/bin/python benchmarks/results_table.py [benchmarks/results.yaml] [--out runs/results.md]
    .venv/bin/python benchmarks/results_table.py --check README.md    # exit 1 if a README table differs
    .venv/bin/python benchmarks/results_table.py --check docs/experiments.md    # any Markdown file with such blocks
    .venv/bin/python benchmarks/results_table.py --write README.md    # rebuild the README's tables in place

A spec (benchmarks/results.yaml, results/*/results.yaml) lists the tables and their rows; each row names an
evaluated policy by the eval run directory and the policy's key in it (``--policy`` name or ``--checkpoint``
path), and the training run directories behind it.  A row whose runs are missing is printed as missing (with the
path), not skipped.  The open-loop columns appear when a row of the table has open-loop scores.  In the README
and in docs/*.md, a table built from a spec sits between ``<!-- results_table SPEC -->`` and
``<!-- /results_table -->``; ``--check`` rebuilds every such block of one Markdown file from the files and names
each that differs (tests/test_results_table.py runs it on every Markdown file that holds such blocks).

A row of several training seeds names one [eval run dir, policy key] per seed under ``closed_seeds`` instead of
``closed``; every run must have driven the same test episodes.  Its PDMS, C, DS, SR and at-fault cells are the
mean with its 95 % bootstrap interval, ``mean [low, high]`` (``envs.intervals``: the interval covers which
training seeds were run and which test episodes were drawn), its other cells the mean over the runs.  A row
(of one run or several) with ``improvement_over: <name of another row of the table>`` also shows the probability
that it does better on SR than that row on a test episode, with its interval.  The training cost of a row of
several seeds is that of the ``pretrain`` / ``ppo`` runs it names, as for any row.  A table with such rows gains a
"training seeds" column and, with ``improvement_over``, a "P(SR improvement)" column; a table without keeps its
columns.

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
from typing import TYPE_CHECKING

import torch
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rl_veteranad.common.tables import pipe_table  # noqa: E402

if TYPE_CHECKING:
    from envs.intervals import Estimate
    from envs.metrics import EpisodeRecord

CLOSED = (("pdms", "PDMS"), ("nc", "NC"), ("dac", "DAC"), ("ep", "EP"), ("ttc", "TTC"), ("comfort", "C"),
          ("ds", "DS"), ("sr", "SR"), ("at_fault_collision_rate", "at-fault"))
OPEN = (("PDMS", "OL PDMS"), ("L2_avg", "OL L2 avg [m]"))
SCENARIOS = ("highway", "merge", "roundabout", "intersection")
# the CLOSED columns that a row of several training seeds shows with intervals (envs.intervals.EPISODE_METRICS)
WITH_INTERVALS = ("pdms", "comfort", "ds", "sr", "at_fault_collision_rate")
IMPROVEMENT = ("sr", "P(SR improvement)")  # the metric of improvement_over and its column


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


def closed_runs(row: dict) -> list[tuple[str, str]]:
    """The (eval run dir, policy key) of each training seed of a row: its ``closed_seeds``, or its one ``closed``
    run."""
    if ("closed" in row) == ("closed_seeds" in row):
        raise ValueError("give either closed: [EVAL_DIR, POLICY] or closed_seeds: [[EVAL_DIR, POLICY], ...] (one "
                         "per training seed)")
    runs = row["closed_seeds"] if "closed_seeds" in row else [row["closed"]]
    if not runs or any(len(run) != 2 for run in runs):
        raise ValueError("closed_seeds lists one [EVAL_DIR, POLICY] per training seed")
    return [tuple(run) for run in runs]


def episodes(run: str, policy: str) -> list[EpisodeRecord]:
    """The policy's ``envs.metrics.EpisodeRecord``s of an eval run."""
    from envs.intervals import records_from_json

    records = [episode for episode in read_json(Path(run) / "metrics.json").get("episodes", [])
               if episode["policy"] == policy]
    if not records:
        raise MissingRun(f"{run}: no episodes of policy {policy!r} in metrics.json")
    return records_from_json(records)


def interval_cells(row: dict) -> dict[str, str]:
    """The WITH_INTERVALS cells of a row of several training seeds: mean [95 % interval over the seeds and the test
    episodes]."""
    # envs.intervals brings rliable, arch and statsmodels, seconds to import: only such rows pay for them
    from envs.intervals import OVERALL, interval_estimates

    overall = interval_estimates([episodes(*run) for run in closed_runs(row)])[OVERALL]
    return {key: fmt_interval(overall[key].mean, key) for key in WITH_INTERVALS}


def improvement_cell(row: dict, rows: list[dict]) -> str:
    """P(the row does better on SR than its ``improvement_over`` row) [95 % interval], and that row's name."""
    from envs.intervals import probability_of_improvement

    reference = next((other for other in rows if other["name"] == row["improvement_over"]), None)
    if reference is None:
        raise ValueError(f"improvement_over names {row['improvement_over']!r}, which is no row of its table (it "
                         f"has {[other['name'] for other in rows]})")
    estimate = probability_of_improvement([episodes(*run) for run in closed_runs(row)],
                                          [episodes(*run) for run in closed_runs(reference)], IMPROVEMENT[0])
    return f"{estimate.point:.2f} [{estimate.low:.2f}, {estimate.high:.2f}] over {reference['name']}"


def run_mean(closed: list[dict], key: str) -> float | None:
    """The mean of the runs' values of ``key`` where defined (the value itself for one run)."""
    values = [scores[key] for scores in closed if scores[key] is not None]
    return sum(values) / len(values) if values else None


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


def fmt_interval(estimate: Estimate, key: str) -> str:
    """An envs.intervals.Estimate as ``mean [low, high]``, in fmt's units."""
    if key == "at_fault_collision_rate":
        return f"{100 * estimate.point:.1f} % [{100 * estimate.low:.1f}, {100 * estimate.high:.1f}]"
    return f"{estimate.point:.3f} [{estimate.low:.3f}, {estimate.high:.3f}]"


def overall_cells(row: dict, rows: list[dict], open_loop: bool, seeds_column: bool, improvement_column: bool
                  ) -> list[str]:
    runs = closed_runs(row)
    closed = [aggregates(*run)["overall"] for run in runs]
    with_intervals = interval_cells(row) if "closed_seeds" in row else {}
    cells = [str(closed[0]["episodes"] // len(SCENARIOS)), *([str(len(runs))] if seeds_column else []),
             *(with_intervals.get(k) or fmt(run_mean(closed, k), k) for k, _ in CLOSED)]
    if improvement_column:
        cells.append(improvement_cell(row, rows) if "improvement_over" in row else "-")
    if open_loop:
        opened = aggregates(*row["open"])["overall"] if "open" in row else {}
        cells += [fmt(opened.get(k), k) for k, _ in OPEN]
    return cells + list(training_cost(row))


def scenario_cells(row: dict) -> list[str]:
    """Per scenario, PDMS / at-fault rate (the means over the runs of a row of several training seeds)."""
    closed = [aggregates(*run) for run in closed_runs(row)]
    return [f"{run_mean([c[s] for c in closed], 'pdms'):.3f} / "
            f"{100 * run_mean([c[s] for c in closed], 'at_fault_collision_rate'):.0f} %" for s in SCENARIOS]


def table(head: list[str], rows: list[dict], cells: Callable[[dict], list[str]]) -> list[str]:
    """One line per row: its name and ``cells(row)``, or the run it misses, the other cells left blank; a
    ValueError (a row the spec gets wrong, runs that drove different test episodes) names its row."""
    lines = []
    for row in rows:
        try:
            line = cells(row)
        except MissingRun as missing:
            line = [f"missing: {missing}"] + [""] * (len(head) - 2)
        except ValueError as error:
            raise ValueError(f"row {row['name']!r}: {error}") from error
        lines.append([row["name"], *line])
    return pipe_table(head, lines)


def overall_table(rows: list[dict]) -> list[str]:
    open_loop = any("open" in row for row in rows)
    seeds_column = any("closed_seeds" in row for row in rows)
    improvement_column = any("improvement_over" in row for row in rows)
    head = ["policy", "seeds / scenario", *(["training seeds"] if seeds_column else []),
            *(label for _, label in CLOSED), *([IMPROVEMENT[1]] if improvement_column else []),
            *(label for _, label in OPEN if open_loop), "env steps trained", "train wall [min]"]
    return table(head, rows, lambda row: overall_cells(row, rows, open_loop, seeds_column, improvement_column))


def scenario_table(rows: list[dict]) -> list[str]:
    return table(["policy", *(f"{s} PDMS / at-fault" for s in SCENARIOS)], rows, scenario_cells)


def render(spec_path: str | Path) -> str:
    """The markdown of a spec's tables: each one's title, its overall table and, with ``per_scenario``, the
    per-scenario one."""
    spec = yaml.safe_load(Path(spec_path).read_text())
    lines: list[str] = []
    for table in spec["tables"]:
        lines += [f"**{table['title']}**", "", *overall_table(table["rows"]), ""]
        if any("closed_seeds" in row for row in table["rows"]):
            lines += ["Rows over several training seeds: mean [95 % bootstrap interval over the training seeds and "
                      "the test episodes] (envs.intervals), the other cells the mean over the seeds.", ""]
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
    try:
        return build(args)
    except ValueError as error:  # a row the spec gets wrong, or runs of a row that drove different episodes
        print(f"results_table: {error}", file=sys.stderr)
        return 2


def build(args: argparse.Namespace) -> int:
    """main's work: print (and --out) the spec's tables, or --check / --write the README's."""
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
