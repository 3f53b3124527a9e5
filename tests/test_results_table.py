"""benchmarks/results_table.py: the results tables of the README and docs/ from eval runs and training runs on disk."""

import json
from pathlib import Path

import torch
import yaml
from helpers import load_benchmark

results_table = load_benchmark("results_table")

SCENES = ("highway", "merge", "roundabout", "intersection")


def closed_scores(pdms: float, at_fault: float, episodes: int) -> dict:
    keys = ("pdms", "nc", "dac", "ep", "ttc", "comfort", "ds", "sr")
    return {**{k: pdms for k in keys}, "at_fault_collision_rate": at_fault, "episodes": episodes}


def write_runs(root: Path) -> None:
    closed = {"overall": closed_scores(0.75, 0.05, 40), **{s: closed_scores(0.7 + 0.05 * i, 0.1 * i, 10)
                                                          for i, s in enumerate(SCENES)}}
    (root / "eval").mkdir()
    (root / "eval" / "metrics.json").write_text(json.dumps({"aggregates": {"ckpt": closed}}))
    (root / "open").mkdir()
    (root / "open" / "metrics.json").write_text(json.dumps(
        {"aggregates": {"ckpt": {"overall": {"PDMS": 0.8, "L2_avg": 2.345}}}}))
    (root / "pre").mkdir()
    (root / "pre" / "metrics.json").write_text(json.dumps(
        {"train_frames": 3502, "timings": {"collection_s": 60.0, "training_s": 540.0}}))
    (root / "ppo").mkdir()
    torch.save({"frames": 2048}, root / "ppo" / "best.pt")
    # 1024 frames at 10 fps, 1024 at 20 fps: 153.6 s up to the checkpoint; the third iteration comes after it
    history = [{"frames": 1024, "fps": 10.0}, {"frames": 2048, "fps": 20.0}, {"frames": 3072, "fps": 1.0}]
    (root / "ppo" / "history.json").write_text(json.dumps({"train": history, "val": []}))


def test_rows_carry_scores_and_training_cost_up_to_the_checkpoint(tmp_path, capsys):
    write_runs(tmp_path)
    rows = [{"name": "fine-tuned", "closed": [str(tmp_path / "eval"), "ckpt"],
             "open": [str(tmp_path / "open"), "ckpt"], "pretrain": str(tmp_path / "pre"),
             "ppo": str(tmp_path / "ppo" / "best.pt")},
            {"name": "absent", "closed": [str(tmp_path / "nowhere"), "ckpt"]}]
    spec_path = tmp_path / "results.yaml"
    spec_path.write_text(yaml.safe_dump({"tables": [{"title": "T", "per_scenario": True, "rows": rows}]}))
    assert results_table.main([str(spec_path), "--out", str(tmp_path / "out.md")]) == 0
    text = (tmp_path / "out.md").read_text()
    assert text.strip() == capsys.readouterr().out.strip()
    fine_tuned = [line for line in text.splitlines() if line.startswith("| fine-tuned")]
    # overall row: 10 seeds per scenario, 9 scores, open loop, 3502 + 2048 steps, (600 + 153.6) s = 13 min to the
    # checkpoint, of (600 + 153.6 + 1024) s = 30 min for the whole run of 3072 steps
    assert fine_tuned[0] == ("| fine-tuned | 10 | 0.750 | 0.750 | 0.750 | 0.750 | 0.750 | 0.750 | 0.750 | 0.750 | "
                             "5.0 % | 0.800 | 2.35 | 3,502 expert + 2,048 PPO (of 3,072) | 13 (of 30) |")
    assert fine_tuned[1] == "| fine-tuned | 0.700 / 0 % | 0.750 / 10 % | 0.800 / 20 % | 0.850 / 30 % |"
    assert f"| absent | missing: {tmp_path / 'nowhere' / 'metrics.json'} |" in text
    # a shipped pretrain run's metrics.json under another name, named as the file: the same cost
    shipped = {**rows[0], "pretrain": str(tmp_path / "pre" / "metrics.json")}
    assert results_table.training_cost(shipped) == results_table.training_cost(rows[0])


ROOT = Path(__file__).resolve().parents[1]


def markdown_with_tables() -> list[Path]:
    """Every Markdown file of the repository's documentation (README.md, docs/, results/, examples/) that holds a
    results_table block."""
    files = [ROOT / "README.md", *(path for folder in ("docs", "results", "examples")
                                   for path in sorted((ROOT / folder).rglob("*.md")))]
    return [path for path in files if results_table.BLOCK.search(path.read_text())]


def test_the_docs_tables_equal_their_rebuild_from_the_shipped_results(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)  # the specs and the files they name are relative to the repository
    files = markdown_with_tables()
    assert ROOT / "README.md" in files and ROOT / "docs" / "experiments.md" in files
    for path in files:
        name = str(path.relative_to(ROOT))
        assert results_table.main(["--check", name]) == 0, f"{name}: {capsys.readouterr().err}"


def test_a_readme_table_that_differs_is_named_and_write_rebuilds_it(tmp_path, capsys):
    write_runs(tmp_path)
    spec = tmp_path / "results.yaml"
    spec.write_text(yaml.safe_dump({"tables": [{"title": "T", "rows": [
        {"name": "fine-tuned", "closed": [str(tmp_path / "eval"), "ckpt"]}]}]}))
    built = results_table.render(spec)
    assert "OL PDMS" not in built  # no row of the table has open-loop scores: no open-loop columns
    stale = built.replace("| 0.750 |", "| 0.751 |", 1)
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n<!-- results_table {spec} -->\n{stale}\n<!-- /results_table -->\noutro\n")
    assert results_table.main(["--check", str(readme)]) == 1
    err = capsys.readouterr().err
    assert f"table of {spec}, line 5: the README has '| fine-tuned | 10 | 0.751 |" in err
    assert "the rebuild '| fine-tuned | 10 | 0.750 |" in err
    assert results_table.main(["--write", str(readme)]) == 0
    assert readme.read_text() == f"intro\n<!-- results_table {spec} -->\n{built}\n<!-- /results_table -->\noutro\n"
    assert results_table.main(["--check", str(readme)]) == 0
    (tmp_path / "eval" / "metrics.json").unlink()  # a table whose files are gone no longer matches
    assert results_table.main(["--check", str(readme)]) == 1
    assert "missing: " in capsys.readouterr().err


def test_a_policy_the_eval_run_lacks_is_named_as_missing(tmp_path):
    write_runs(tmp_path)
    lines = results_table.overall_table([{"name": "other", "closed": [str(tmp_path / "eval"), "nope"]}])
    assert "missing: " in lines[-1] and "no policy 'nope' (it has ['ckpt'])" in lines[-1]


def test_ppo_curves_plots_runs_and_refuses_a_directory_without_history(tmp_path):
    import pytest

    ppo_curves = load_benchmark("ppo_curves")
    for name, scale in (("a", 1.0), ("b", 2.0)):
        (tmp_path / name).mkdir()
        train = [{"frames": 1024 * i, "episode_return": scale * i, "dac": 0.9} for i in (1, 2, 3)]
        # an iteration in which no episode ended has no episode_return: it is left out, not plotted as 0
        train.append({"frames": 4096, "dac": 0.95})
        (tmp_path / name / "history.json").write_text(json.dumps(
            {"train": train, "val": [{"frames": 0, "pdms": 0.5}, {"frames": 4096, "pdms": 0.6}]}))
    history = json.loads((tmp_path / "b" / "history.json").read_text())
    assert ppo_curves.curve(history, "train", "episode_return") == [(1024, 2.0), (2048, 4.0), (3072, 6.0)]
    assert ppo_curves.curve(history, "val", "pdms") == [(0, 0.5), (4096, 0.6)]
    out = tmp_path / "curves.png"
    assert ppo_curves.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
    with pytest.raises(SystemExit) as exit_info:
        ppo_curves.main([str(tmp_path / "nowhere"), "--out", str(out)])
    assert exit_info.value.code == 2
