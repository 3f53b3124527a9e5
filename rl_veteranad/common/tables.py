"""Markdown pipe tables: the one writer behind every table the project prints (closed- and open-loop benchmark
reports, the README's results tables)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

MISSING = "n/a"  # a cell whose value is undefined (None or NaN)


def pipe_table(header: Sequence[str], rows: Iterable[Sequence[str]], left: int = 1) -> list[str]:
    """The lines of a table: ``header``, the alignment row (the first ``left`` columns left-aligned, the others
    right-aligned, as numbers read best) and one line per row of ready-made cells."""
    align = "|" + "---|" * left + "---:|" * (len(header) - left)
    return [_line(header), align, *(_line(row) for row in rows)]


def _line(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def format_cell(value, fmt: str) -> str:
    """``fmt.format(value)``, or MISSING where the value is undefined."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return MISSING
    return fmt.format(value)


def policy_scenario_table(summaries: Mapping[str, Mapping[str, Mapping]],
                          columns: Sequence[tuple[str, str, str]], header: str = "scenario") -> str:
    """Rows policy x scenario (``{policy: {scenario: values}}``, the ``overall`` row in bold), one column per
    (header, key of the values, format); ``header`` names the second column (what the rows split by: scenario,
    distance band).  A key a row lacks is MISSING."""
    rows = [[policy, f"**{scenario}**" if scenario == "overall" else scenario,
             *(format_cell(values.get(key), fmt) for _, key, fmt in columns)]
            for policy, by_scenario in summaries.items() for scenario, values in by_scenario.items()]
    return "\n".join(pipe_table(["policy", header, *(title for title, _, _ in columns)], rows, left=2))
