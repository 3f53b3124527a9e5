"""rl_veteranad/common/tables.py: the one Markdown table writer (closed- and open-loop reports, results tables)."""

from rl_veteranad.common.tables import format_cell, pipe_table, policy_scenario_table


def test_pipe_table_aligns_the_first_columns_left_and_keeps_empty_cells():
    assert pipe_table(["name", "a", "b"], [["x", "1", "2"], ["missing: y", "", ""]]) == [
        "| name | a | b |",
        "|---|---:|---:|",
        "| x | 1 | 2 |",
        "| missing: y |  |  |",
    ]
    assert pipe_table(["p", "s", "v"], [], left=2) == ["| p | s | v |", "|---|---|---:|"]


def test_undefined_values_read_n_a():
    assert format_cell(None, "{:.3f}") == "n/a"
    assert format_cell(float("nan"), "{:.2f}") == "n/a"
    assert format_cell(0.12345, "{:.1%}") == "12.3%"
    assert format_cell(7, "{}") == "7"


def test_policy_scenario_table_has_a_row_per_policy_and_scenario_with_overall_in_bold():
    summaries = {"idm": {"merge": {"pdms": 0.5, "n": 3}, "overall": {"pdms": None, "n": 4}},
                 "cv": {"overall": {"pdms": 0.25, "n": 1}}}
    columns = (("PDMS", "pdms", "{:.3f}"), ("episodes", "n", "{}"))
    assert policy_scenario_table(summaries, columns) == "\n".join([
        "| policy | scenario | PDMS | episodes |",
        "|---|---|---:|---:|",
        "| idm | merge | 0.500 | 3 |",
        "| idm | **overall** | n/a | 4 |",
        "| cv | **overall** | 0.250 | 1 |",
    ])
