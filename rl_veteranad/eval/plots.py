"""Bar charts of a closed-loop evaluation (``python -m rl_veteranad.eval.evaluate --plots``), from its summary
``{policy: {scenario: metrics, ..., "overall": metrics}}`` (``envs.metrics.summarize``).

- ``plots/comparison.png``: PDMS, DS, SR and the at-fault collision rate, per scenario and overall, a bar per
  policy;
- ``plots/subscores.png``: the per-step PDM sub-scores NC, DAC, EP, TTC and C, a panel per scenario and overall.

A metric that is undefined (every episode failed before its first step) is marked "n/a" instead of a bar.
The plots of a finished run can be redrawn from its metrics.json:

    python -m rl_veteranad.eval.plots runs/eval/<name>/metrics.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from envs.metrics import REPORT_COLUMNS
from rl_veteranad.common.files import replacing

COMPARISON_METRICS = ("pdms", "ds", "sr", "at_fault_collision_rate")
SUB_SCORES = ("nc", "dac", "ep", "ttc", "comfort")
# the table's column headers and number formats, so plots and report.md name and scale a metric alike
HEADERS = {key: header for header, key, _ in REPORT_COLUMNS}
PERCENT = {key for _, key, fmt in REPORT_COLUMNS if fmt.endswith("%}")}
PANEL_IN = (4.2, 3.0)  # [in] width, height of one panel
DPI = 120


def _scenarios(summary: dict) -> list[str]:
    """Every scenario in the order first seen, the overall row last."""
    seen = dict.fromkeys(scenario for rows in summary.values() for scenario in rows if scenario != "overall")
    return [*seen, "overall"]


def _bars(ax, groups: list[str], values: dict[str, list[float | None]], scale: float, fmt: str) -> None:
    """Grouped bars: one group per entry of ``groups``, one bar per key of ``values`` (a policy)."""
    width = 0.8 / len(values)
    x = np.arange(len(groups))
    for k, (policy, column) in enumerate(values.items()):
        offset = x - 0.4 + (k + 0.5) * width
        heights = [0.0 if v is None else scale * v for v in column]
        bars = ax.bar(offset, heights, width, label=policy)
        ax.bar_label(bars, ["n/a" if v is None else fmt.format(scale * v) for v in column], fontsize=6, padding=1)
    ax.set_xticks(x, groups, fontsize=8)
    ax.set_ylim(0.0, 1.12 * scale)  # room for the value labels above a full bar
    ax.tick_params(axis="y", labelsize=7)
    ax.grid(axis="y", alpha=0.3)
    ax.set_axisbelow(True)


def _figure(panels: int) -> tuple[Figure, np.ndarray]:
    columns = math.ceil(math.sqrt(panels))  # near-square grids: 4 panels as 2 x 2, 5 as 3 + 2
    rows = -(-panels // columns)
    figure = Figure(figsize=(PANEL_IN[0] * columns, PANEL_IN[1] * rows + 0.6), dpi=DPI, layout="constrained")
    axes = np.atleast_1d(figure.subplots(rows, columns, squeeze=False).ravel())
    for ax in axes[panels:]:
        ax.set_visible(False)
    return figure, axes[:panels]


def _finish(figure: Figure, axes, title: str, path: Path) -> None:
    handles, labels = axes[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside lower center", ncols=min(len(labels), 4), fontsize=8)
    figure.suptitle(title, fontsize=10)
    with replacing(path) as temporary:
        figure.savefig(temporary)


def comparison_plot(summary: dict, path: Path) -> None:
    scenarios = _scenarios(summary)
    figure, axes = _figure(len(COMPARISON_METRICS))
    for ax, metric in zip(axes, COMPARISON_METRICS):
        scale, fmt = (100.0, "{:.0f}") if metric in PERCENT else (1.0, "{:.2f}")
        values = {policy: [rows.get(s, {}).get(metric) for s in scenarios] for policy, rows in summary.items()}
        _bars(ax, scenarios, values, scale, fmt)
        ax.set_title(HEADERS[metric], fontsize=9)
    _finish(figure, axes, "closed-loop comparison per scenario", path)


def subscores_plot(summary: dict, path: Path) -> None:
    scenarios = _scenarios(summary)
    figure, axes = _figure(len(scenarios))
    for ax, scenario in zip(axes, scenarios):
        values = {policy: [rows.get(scenario, {}).get(score) for score in SUB_SCORES]
                  for policy, rows in summary.items()}
        _bars(ax, [HEADERS[score] for score in SUB_SCORES], values, 1.0, "{:.2f}")
        ax.set_title(scenario, fontsize=9)
    _finish(figure, axes, "per-step PDM sub-scores (mean over episodes)", path)


def write_plots(summary: dict, run_dir: Path) -> list[Path]:
    """Both charts into ``<run_dir>/plots/``; returns their paths."""
    if not summary:
        raise ValueError("the summary holds no policy; there is nothing to plot")
    paths = [run_dir / "plots" / "comparison.png", run_dir / "plots" / "subscores.png"]
    comparison_plot(summary, paths[0])
    subscores_plot(summary, paths[1])
    return paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m rl_veteranad.eval.plots",
                                     description="Redraw the --plots charts of a finished veteranad evaluate run.")
    parser.add_argument("metrics", type=Path, help="the run's metrics.json")
    parser.add_argument("--out", type=Path, help="directory that gets plots/ (default: the run directory)")
    args = parser.parse_args(argv)
    try:
        summary = json.loads(args.metrics.read_text())["aggregates"]
    except (OSError, ValueError, KeyError, TypeError) as error:
        parser.error(f"{args.metrics} is not the metrics.json of a veteranad evaluate run ({type(error).__name__}: "
                     f"{error})")
    if not isinstance(summary, dict) or not summary:
        parser.error(f"{args.metrics} has no aggregates to plot; it is not a finished rl_veteranad.eval.evaluate run")
    for path in write_plots(summary, args.out or args.metrics.parent):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
