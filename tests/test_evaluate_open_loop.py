"""veteranad evaluate --mode open-loop: the stored test set, its reuse and refusal, the report, determinism.

The stored set is tiny: PDM-Closed's 10 s drives of the first test seed of the roundabout and the
intersection, without cameras (constant velocity and the expert's logged plan need none).
"""

from __future__ import annotations

import csv
import json

import pytest

from envs.open_loop import score_dataset
from rl_veteranad.eval.evaluate import main
from rl_veteranad.eval.open_loop_metrics import open_loop_test_set

SCENARIOS = ["roundabout", "intersection"]
OVERRIDES = ["duration=10", "cameras=null"]


def evaluate(data_dir, out, name, *extra, policies=("pdm-closed", "constant-velocity")) -> dict:
    argv = ["--mode", "open-loop", "--open-loop-data", str(data_dir), "--open-loop-episodes", "1", "--workers", "1",
            "--out", str(out), "--name", name, *OVERRIDES, *extra]
    for policy in policies:
        argv += ["--policy", policy]
    main(argv + ["--scenarios", *SCENARIOS])
    return json.loads((out / name / "metrics.json").read_text())


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    root = tmp_path_factory.mktemp("open_loop_eval")
    return root, evaluate(root / "set", root / "runs", "first")


def test_the_report_has_every_column_per_scenario_and_overall(run):
    root, results = run
    assert results["mode"] == "open-loop" and results["config"]["open_loop_set"]["expert"] == "pdm-closed"
    assert results["machine"]["cpus"] >= 1 and results["machine"]["cpu_capability"]  # what the scores depend on
    aggregates = results["aggregates"]
    assert list(aggregates) == ["pdm-closed", "constant-velocity"]
    frames = results["config"]["open_loop_set"]["frames"]
    for rows in aggregates.values():
        assert list(rows) == [*SCENARIOS, "overall"]
        assert rows["overall"]["frames"] == frames == sum(rows[s]["frames"] for s in SCENARIOS)
        assert set(rows["overall"]) >= {"NC", "DAC", "TTC", "C", "EP", "PDMS", "L2_1s", "L2_2s", "L2_3s", "L2_4s"}
    # EP is normalized by PDM-Closed's plan at the frame: the expert's own plan scores EP 1 wherever it is safe
    with open(root / "runs" / "first" / "frames.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * frames
    expert = [r for r in rows if r["policy"] == "pdm-closed"]
    assert all(float(r["ep"]) == 1.0 for r in expert if float(r["nc"]) * float(r["dac"]) > 0)
    # straight ahead on a ring leaves the road; its plan drifts ever further from where the expert went
    cv = aggregates["constant-velocity"]
    assert cv["roundabout"]["DAC"] < 0.5 and cv["overall"]["PDMS"] < aggregates["pdm-closed"]["overall"]["PDMS"]
    assert 0 < cv["overall"]["L2_1s"] < cv["overall"]["L2_2s"] < cv["overall"]["L2_3s"] < cv["overall"]["L2_4s"]
    report = (root / "runs" / "first" / "report.md").read_text()
    assert "| constant-velocity | **overall** |" in report and "PDMS" in report


def test_the_stored_set_is_reused_and_two_fresh_sets_give_identical_numbers(run):
    root, first = run
    shards = sorted((root / "set" / "shards").iterdir())
    stamps = [p.stat().st_mtime_ns for p in shards]
    again = evaluate(root / "set", root / "runs", "again")  # same set: nothing is collected again
    assert [p.stat().st_mtime_ns for p in sorted((root / "set" / "shards").iterdir())] == stamps
    fresh = evaluate(root / "fresh_set", root / "runs", "fresh")  # made from scratch with the same seeds
    assert again["aggregates"] == first["aggregates"] == fresh["aggregates"]
    assert (root / "runs" / "fresh" / "frames.csv").read_text() == (root / "runs" / "first" / "frames.csv").read_text()


def test_a_set_made_with_another_config_is_refused_with_the_difference_and_the_fix(run, capsys):
    root, _ = run
    with pytest.raises(SystemExit) as exit_info:
        evaluate(root / "set", root / "runs", "mismatch", "duration=7")
    assert exit_info.value.code == 2
    message = capsys.readouterr().err
    assert "duration: 10 -> 7" in message and "--open-loop-data" in message and str(root / "set") in message
    with pytest.raises(SystemExit):
        main(["--mode", "open-loop", "--open-loop-data", str(root / "set"), "--open-loop-episodes", "1",
              "--workers", "1", "--out", str(root / "runs"), *OVERRIDES, "--policy", "pdm-closed",
              "--scenarios", "roundabout", "merge"])
    assert "also asks for ['merge']" in capsys.readouterr().err


def test_a_missing_set_is_made_and_a_live_env_policy_is_refused_before_it(tmp_path, capsys):
    with pytest.raises(SystemExit):
        evaluate(tmp_path / "set", tmp_path / "runs", "idm", policies=("idm",))
    assert "policy 'idm' needs the live simulator" in capsys.readouterr().err
    assert not (tmp_path / "set").exists()  # refused before any frame was made


def test_the_experts_logged_future_scores_above_0_9_on_its_frames(run):
    root, _ = run
    frames, env_configs, _ = open_loop_test_set(root / "set", {"duration": 10, "cameras": None}, SCENARIOS, 1,
                                                progress=False)
    # the expert's own drive, re-tracked from its logged 0.5 s poses and scored against the logged agents (NAVSIM's
    # human-log analogue).  It passes because PDM-Closed drives within nuPlan's IDM limits (1.5 / 3.0 m/s^2), keeps
    # each new plan continuous with the car (it never projects the ego outside its path), and offers a comfortable stop
    # and stops at the junction entry for traffic with right of way (envs/pdm_closed.py); measured 0.937 here
    # (DAC 1, TTC 1, C 0.81)
    means = score_dataset(frames, frames["future_plan"].numpy(), env_configs=env_configs).means()
    assert means["NC"] == 1.0 and means["L2_avg"] == 0.0
    assert means["DAC"] == 1.0 and means["TTC"] == 1.0, means  # it stays on the road and yields in time
    assert means["PDMS"] > 0.9, means


def test_a_camera_checkpoint_reports_its_perception_per_band(tiny_checkpoint, tmp_path):
    argv = ["--mode", "open-loop", "--open-loop-data", str(tmp_path / "set"), "--open-loop-episodes", "1",
            "--workers", "1", "--out", str(tmp_path), "--name", "cams", "duration=6", "--checkpoint",
            str(tiny_checkpoint), "--policy", "constant-velocity", "--scenarios", "merge"]
    main(argv)
    results = json.loads((tmp_path / "cams" / "metrics.json").read_text())
    perception = results["perception"]
    assert list(perception) == [str(tiny_checkpoint)]  # constant velocity perceives nothing
    bands = perception[str(tiny_checkpoint)]
    assert list(bands) == ["all", "0-20m", "20-40m", "40-80m", "0-40m"]
    for values in bands.values():
        assert 0.0 <= values["iou_drivable"] <= 1.0 and 0.0 <= values["detection_recall"] <= 1.0
    assert bands["all"]["depth_abs_rel"] > 0  # the set stores the depth label; a random model's depth is off
    report = (tmp_path / "cams" / "report.md").read_text()
    assert "Perception on the same frames" in report and "| policy | band | IoU vehicle |" in report
