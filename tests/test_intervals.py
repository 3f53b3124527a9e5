"""envs.intervals: mean / IQM with stratified bootstrap intervals over training seeds and test episodes, the
probability of improvement; the multi-seed rows of benchmarks/results_table.py and benchmarks/seed_curves.py."""

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import load_benchmark, record
from rliable import metrics as rliable_metrics

from envs import intervals
from envs.intervals import EPISODE_METRICS, OVERALL, Estimate, TaskMismatchError
from envs.metrics import summarize

ROOT = Path(__file__).resolve().parents[1]
SCENES = ("highway", "merge", "roundabout", "intersection")
REPS = 1000  # enough for these few episodes, and fast


def run(successes, seeds_per_scene: int = 5, **fields) -> list:
    """One run over SCENES x seeds; ``successes(scene index, seed)`` says which episodes complete their route."""
    return [record(scenario=scene, seed=seed, completed=bool(successes(i, seed)), **fields)
            for i, scene in enumerate(SCENES) for seed in range(seeds_per_scene)]


def is_point(estimate: Estimate, value: float) -> bool:
    """The estimate and both bounds are ``value`` (up to the rounding of summing many equal scores)."""
    return dataclasses.astuple(estimate) == pytest.approx((value,) * 3)


def varied_runs() -> list[list]:
    """Three runs whose successes, PDMS and collisions differ from run to run and from episode to episode."""
    rng = np.random.default_rng(0)
    runs = []
    for _ in range(3):
        runs.append([record(scenario=scene, seed=seed, completed=bool(rng.random() < 0.6), pdms=float(rng.random()),
                            comfort=float(rng.random()), route_completion=float(rng.random()),
                            off_road=bool(rng.random() < 0.2), at_fault_vehicle_collisions=int(rng.random() < 0.2))
                     for scene in SCENES for seed in range(10)])
    return runs


def test_intervals_contain_their_point_estimate_and_repeat_with_the_seed():
    runs = varied_runs()
    np.random.seed(7)
    expected_next = np.random.random()
    np.random.seed(7)
    estimates = intervals.interval_estimates(runs, reps=REPS, seed=3)
    assert np.random.random() == expected_next  # the caller's global generator is left as it was
    assert list(estimates) == [*SCENES, OVERALL]
    for scope in estimates.values():
        assert list(scope) == list(EPISODE_METRICS)
        for metric in scope.values():
            for estimate in (metric.mean, metric.iqm):
                assert estimate.low <= estimate.point <= estimate.high
            assert metric.mean.low < metric.mean.high  # scores that vary give an interval, not a point
    overall_sr = estimates[OVERALL]["sr"].mean
    successes = [EPISODE_METRICS["sr"].score(r) for rs in runs for r in rs]
    assert overall_sr.point == pytest.approx(np.mean(successes))
    assert intervals.interval_estimates(runs, reps=REPS, seed=3) == estimates
    assert intervals.interval_estimates(runs, reps=REPS, seed=4)[OVERALL]["ds"] != estimates[OVERALL]["ds"]


def test_identical_runs_give_a_point_interval_where_every_episode_scores_the_same():
    # route completion 1 and a success on every third episode: PDMS 0.8 everywhere, DS 1, SR varies by episode
    one = run(lambda scene, seed: (scene + seed) % 3 == 0, pdms=0.8, route_completion=1.0)
    for runs in ([one] * 3, [one]):
        overall = intervals.interval_estimates(runs, reps=REPS)[OVERALL]
        assert is_point(overall["pdms"].mean, 0.8) and is_point(overall["pdms"].iqm, 0.8)
        assert is_point(overall["ds"].mean, 1.0) and is_point(overall["off_road_rate"].mean, 0.0)
        # the runs agree, but other test episodes could score otherwise: the episodes are resampled
        sr = overall["sr"].mean
        assert sr.point == pytest.approx(7 / 20) and sr.low < sr.point < sr.high


def test_the_vectorized_aggregates_equal_rliables():
    rng = np.random.default_rng(1)
    for shape in ((3, 200, 6), (1, 7, 2), (5, 13, 1)):
        scores = rng.integers(0, 3, shape).astype(float) * rng.random(shape[-1])
        for k in range(shape[-1]):
            assert intervals.aggregate_mean(scores)[k] == pytest.approx(rliable_metrics.aggregate_mean(scores[..., k]))
            assert intervals.aggregate_iqm(scores)[k] == pytest.approx(rliable_metrics.aggregate_iqm(scores[..., k]))
    for runs_x, runs_y in ((3, 3), (2, 5), (1, 1), (4, 1)):
        x, y = rng.integers(0, 3, (runs_x, 30)).astype(float), rng.integers(0, 3, (runs_y, 30)).astype(float)
        expected = rliable_metrics.probability_of_improvement(x, y)
        assert intervals.improvement_probability(x, y) == pytest.approx(expected)


def test_probability_of_improvement_on_known_cases():
    always = [run(lambda scene, seed: True, route_completion=1.0)] * 2
    never = [run(lambda scene, seed: False)]
    assert intervals.probability_of_improvement(always, never, reps=REPS) == Estimate(1.0, 1.0, 1.0)
    assert intervals.probability_of_improvement(never, always, reps=REPS) == Estimate(0.0, 0.0, 0.0)
    assert intervals.probability_of_improvement(always, always, reps=REPS) == Estimate(0.5, 0.5, 0.5)
    # half the episodes of one run succeed, the other run's never: per episode 3/4 (run pairs) or 1/2 (a tie)
    half = [run(lambda scene, seed: seed % 2 == 0, seeds_per_scene=4, route_completion=1.0),
            run(lambda scene, seed: False, seeds_per_scene=4)]
    estimate = intervals.probability_of_improvement(half, [run(lambda scene, seed: False, seeds_per_scene=4)],
                                                    reps=REPS)
    assert estimate.point == pytest.approx(0.5 * 0.75 + 0.5 * 0.5)
    assert 0.5 <= estimate.low < estimate.point < estimate.high <= 1.0


def test_lower_is_better_metrics_flip_the_probability_of_improvement():
    off_road = [run(lambda scene, seed: False, off_road=True)]
    on_road = [run(lambda scene, seed: False)]
    assert intervals.probability_of_improvement(on_road, off_road, "off_road_rate", reps=REPS).point == 1.0
    assert intervals.probability_of_improvement(off_road, on_road, "off_road_rate", reps=REPS).point == 0.0
    crashing = [run(lambda scene, seed: False, at_fault_vehicle_collisions=1)]
    assert intervals.probability_of_improvement(on_road, crashing, "at_fault_collision_rate", reps=REPS).point == 1.0
    assert intervals.probability_of_improvement(crashing, on_road, "at_fault_collision_rate", reps=REPS).point == 0.0
    with pytest.raises(ValueError, match="unknown metric 'speed'"):
        intervals.probability_of_improvement(on_road, crashing, "speed")


def test_runs_that_drove_different_episodes_are_refused():
    five, four = run(lambda scene, seed: True), run(lambda scene, seed: True, seeds_per_scene=4)
    with pytest.raises(TaskMismatchError, match=r"run 1 did not drive .* lacks 4 \[\('highway', 4\)"):
        intervals.interval_estimates([five, four])
    with pytest.raises(TaskMismatchError, match="policy Y's runs did not drive"):
        intervals.probability_of_improvement([five], [four])
    with pytest.raises(ValueError, match=r"run 0 drove test episode \('merge', 0\) .* more than once"):
        intervals.interval_estimates([five + [record(scenario="merge", seed=0)]])
    with pytest.raises(ValueError, match="no runs"):
        intervals.interval_estimates([])
    with pytest.raises(ValueError, match="run 1 has no episodes"):
        intervals.interval_estimates([five, []])


def write_eval(directory: Path, runs: dict[str, list]) -> None:
    """A veteranad evaluate run directory: metrics.json with the aggregates and episodes of ``{policy: records}``."""
    records = [dataclasses.replace(r, policy=policy) for policy, records in runs.items() for r in records]
    directory.mkdir()
    (directory / "metrics.json").write_text(json.dumps(
        {"aggregates": summarize(records), "episodes": [dataclasses.asdict(r) for r in records]}))


def test_results_table_renders_a_row_of_several_training_seeds(tmp_path, capsys):
    results_table = load_benchmark("results_table")
    # seed 0 succeeds on all 8 episodes, seed 1 on the even seeds; the reference on none; PDMS 0.8 throughout
    write_eval(tmp_path / "eval0", {"ppo/seed0.pt": run(lambda scene, seed: True, 2, pdms=0.8, route_completion=1.0),
                                    "reference": run(lambda scene, seed: False, 2, pdms=0.8)})
    write_eval(tmp_path / "eval1", {"ppo/seed1.pt": run(lambda scene, seed: seed % 2 == 0, 2, pdms=0.8,
                                                        route_completion=1.0)})
    rows = [{"name": "reference", "closed": [str(tmp_path / "eval0"), "reference"]},
            {"name": "ppo", "closed_seeds": [[str(tmp_path / "eval0"), "ppo/seed0.pt"],
                                             [str(tmp_path / "eval1"), "ppo/seed1.pt"]],
             "improvement_over": "reference"}]
    spec = tmp_path / "results.yaml"
    spec.write_text(yaml.safe_dump({"tables": [{"title": "T", "per_scenario": True, "rows": rows}]}))
    text = results_table.render(spec)
    lines = text.splitlines()
    assert lines[2] == ("| policy | seeds / scenario | training seeds | PDMS | NC | DAC | EP | TTC | C | DS | SR | "
                        "at-fault | P(SR improvement) | env steps trained | train wall [min] |")
    # a row of one run keeps its cells, with 1 training seed and no probability of improvement
    assert lines[4] == ("| reference | 2 | 1 | 0.800 | 1.000 | 1.000 | 1.000 | 1.000 | 1.000 | 0.500 | 0.000 | "
                        "0.0 % | - | - | - |")
    cells = [cell.strip() for cell in lines[5].strip("|").split("|")]
    assert cells[:4] == ["ppo", "2", "2", "0.800 [0.800, 0.800]"]  # the same PDMS on every episode: a point
    assert cells[8:10] == ["1.000 [1.000, 1.000]", "1.000 [1.000, 1.000]"]  # C and DS
    # SR (8 + 4) / 16 and its interval, the same on every rebuild: the bootstrap is seeded
    assert cells[10] == "0.750 [0.500, 0.938]"
    assert cells[11] == "0.0 % [0.0, 0.0]"
    # P(SR improvement): 1 on the 4 episodes both seeds complete, 3/4 on the others (run pairs 1 > 0, 0 = 0)
    assert cells[12] == "0.88 [0.75, 0.97] over reference"
    assert "Rows over several training seeds: mean [95 % bootstrap interval" in text
    assert "| ppo | 0.800 / 0 % | 0.800 / 0 % | 0.800 / 0 % | 0.800 / 0 % |" in lines  # per scenario: the means
    assert results_table.render(spec) == text  # the bootstrap is seeded: the README check can rebuild it

    rows[1]["improvement_over"] = "nobody"
    spec.write_text(yaml.safe_dump({"tables": [{"title": "T", "rows": rows}]}))
    assert results_table.main([str(spec)]) == 2
    assert "row 'ppo': improvement_over names 'nobody', which is no row of its table" in capsys.readouterr().err
    write_eval(tmp_path / "eval2", {"ppo/seed2.pt": run(lambda scene, seed: True, 3)})
    rows[1] = {"name": "ppo", "closed_seeds": [[str(tmp_path / "eval0"), "ppo/seed0.pt"],
                                               [str(tmp_path / "eval2"), "ppo/seed2.pt"]]}
    spec.write_text(yaml.safe_dump({"tables": [{"title": "T", "rows": rows}]}))
    assert results_table.main([str(spec)]) == 2
    assert "row 'ppo': run 1 did not drive the test episodes" in capsys.readouterr().err


def test_seed_curves_draw_a_band_over_runs_and_refuse_runs_without_val(tmp_path, capsys):
    seed_curves = load_benchmark("seed_curves")
    histories = [{"train": [], "val": [{"iteration": i, "frames": 1024 * i, "pdms": 0.6 + 0.01 * i + 0.02 * run,
                                        "ds": 0.5, "at_fault_collision_rate": 0.05 * run} for i in range(4)]}
                 for run in range(3)]
    histories[2]["val"].append({"iteration": 4, "frames": 4096, "pdms": 0.7})  # a step the others lack: not drawn
    frames, scores = seed_curves.val_curves(histories, "pdms")
    assert frames == [0, 1024, 2048, 3072] and scores.shape == (3, 4)
    assert scores[:, 1] == pytest.approx([0.61, 0.63, 0.65])
    mean, low, high = intervals.mean_over_runs(scores, reps=REPS)
    assert mean == pytest.approx(scores.mean(axis=0)) and np.all(low < mean) and np.all(mean < high)
    assert np.all(low >= scores.min(axis=0)) and np.all(high <= scores.max(axis=0))
    for groups in ({"recipe": histories}, {"one run": histories[:1]}):
        out = seed_curves.plot_seed_curves(groups, tmp_path / "curves.png", reps=REPS)
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000
        out.unlink()
    with pytest.raises(ValueError, match="group 'recipe': run 1 has no val entries with 'pdms'"):
        seed_curves.plot_seed_curves({"recipe": [histories[0], {"train": [], "val": []}]}, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()
    for name, history in (("a", histories[0]), ("empty", {"train": [], "val": []})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "history.json").write_text(json.dumps(history))
    assert seed_curves.main(["--group", "a", str(tmp_path / "a"), "--out", str(tmp_path / "a.png"),
                             "--metric", "ds"]) == 0
    with pytest.raises(SystemExit) as exit_info:
        seed_curves.main(["--group", "g", str(tmp_path / "a"), str(tmp_path / "empty"),
                          "--out", str(tmp_path / "b.png")])
    assert exit_info.value.code == 2 and "run 1 has no val entries" in capsys.readouterr().err
