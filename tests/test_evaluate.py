"""Closed-loop benchmark: metric arithmetic on hand-made records, then short real runs on merge/highway.

Real episodes use ``duration=3`` (6 plans) so that the whole file runs in well
under a minute on two cores; constant velocity on merge drives 20 m/s for 3 s,
60 m of the 390 m route.
"""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
import torch
from helpers import SHORT, NanPlan, RaisesAtStepTwo, SigtermInSecondEpisode, merge_tasks, record

from envs.driving_env import ROUTE_END_TOLERANCE
from envs import metrics
from rl_veteranad.eval.evaluate import main
from envs.rollout import run_episodes
from policies import make_policy
from envs.metrics import episode_record, summarize
from policies import registry


# ------------------------------------------------------------ metric arithmetic
def test_aggregate_of_clean_at_fault_and_static_episodes():
    records = [
        record(route_completion=1.0, completed=True, timed_out=False, distance=400.0, pdms=0.9, mean_speed=20.0),
        record(route_completion=0.5, at_fault_vehicle_collisions=1, distance=200.0, pdms=0.6, mean_speed=10.0),
        record(route_completion=0.4, static_collisions=1, distance=150.0, pdms=0.3, mean_speed=15.0,
               comfort_violations=3),
    ]
    assert [metrics.episode_driving_score(r) for r in records] == pytest.approx([1.0, 0.3, 0.26])
    result = metrics.aggregate(records)
    assert result["rc"] == pytest.approx((1.0 + 0.5 + 0.4) / 3)
    assert result["ds"] == pytest.approx((1.0 + 0.3 + 0.26) / 3)
    assert result["sr"] == pytest.approx(1 / 3)
    assert result["at_fault_collision_rate"] == pytest.approx(2 / 3)
    assert result["collisions_per_km"] == pytest.approx(2 / 0.75)
    assert result["pdms"] == pytest.approx(0.6)
    assert result["mean_speed"] == pytest.approx(15.0)
    assert result["comfort_violations_per_episode"] == pytest.approx(1.0)
    assert result["off_road_rate"] == 0.0
    assert (result["episodes"], result["failed_episodes"]) == (3, 0)


def test_off_road_not_at_fault_and_failed_episodes():
    records = [
        record(route_completion=0.3, off_road=True, timed_out=False),  # off-road ends the route: DS = RC done
        record(route_completion=1.0, completed=True, collisions_not_at_fault=1, timed_out=False),  # rear-ended at the end
        record(route_completion=0.7, failure="step 3: boom", steps=3, pdms=None, planning_latency_ms=None),
    ]
    assert [metrics.episode_driving_score(r) for r in records] == pytest.approx([0.3, 1.0, 0.0])
    result = metrics.aggregate(records)
    assert result["rc"] == pytest.approx((0.3 + 1.0 + 0.7) / 3)  # a failed episode keeps the RC it reached
    assert result["sr"] == pytest.approx(1 / 3)  # a collision the ego is not at fault for is no infraction
    assert result["at_fault_collision_rate"] == 0.0
    assert result["collisions_per_km"] == pytest.approx(1 / 0.3)  # not-at-fault collisions still count per km
    assert result["off_road_rate"] == pytest.approx(1 / 3)
    assert result["pdms"] == 1.0 and result["planning_latency_ms"] == 1.0  # undefined means are left out
    assert result["failed_episodes"] == 1
    assert metrics.collision_rate_per_km([record(distance=0.0)]) is None


def test_an_episode_a_lane_departure_ended_is_no_success_and_is_counted():
    departed = record(route_completion=0.4, timed_out=False, lane_departure=True)
    result = metrics.aggregate([departed, record(route_completion=1.0, completed=True, timed_out=False)])
    assert result["lane_departure_rate"] == 0.5 and result["off_road_rate"] == 0.0
    assert result["sr"] == 0.5 and metrics.episode_driving_score(departed) == pytest.approx(0.4)
    steps = [{name: 0.0 for name in (*metrics.STEP_SCORES, "route_progress", "distance")} | {
        "route_completed": False, "static_collision": False, "at_fault_collision": False, "collision": False,
        "off_road": False, "lane_departure": last} for last in (False, True)]
    assert metrics.episode_record("p", "merge", 0, steps, 1.0, False, [], None).lane_departure
    assert not metrics.episode_record("p", "merge", 0, steps[:1], 0.5, False, [], None).lane_departure


def test_summary_has_rows_per_policy_and_scenario_and_an_overall_row():
    records = [record(policy="a", scenario="merge", route_completion=1.0),
               record(policy="a", scenario="highway", route_completion=0.0),
               record(policy="b", scenario="merge", route_completion=0.4)]
    summary = summarize(records)
    assert list(summary) == ["a", "b"]
    assert list(summary["a"]) == ["merge", "highway", "overall"]
    assert summary["a"]["overall"]["rc"] == pytest.approx(0.5)
    assert summary["b"]["merge"]["rc"] == summary["b"]["overall"]["rc"] == pytest.approx(0.4)


def step_info(**fields) -> dict:
    """The env's per-step info for a clean 10 m step at 20 m/s, unless ``fields`` say otherwise."""
    info = dict(pdms=1.0, nc=1.0, dac=1.0, ep=1.0, ttc=1.0, comfort=1.0, progress=10.0, route_progress=0.1,
                speed=20.0, distance=10.0, collision=False, at_fault_collision=False, static_collision=False,
                off_road=False, lane_departure=False, route_completed=False)
    return {key: np.asarray(value) for key, value in (info | fields).items()}


def test_episode_record_from_step_infos():
    infos = [step_info(route_progress=0.1), step_info(route_progress=0.2, comfort=0.0, pdms=0.5),
             step_info(route_progress=0.25, distance=4.0, collision=True, at_fault_collision=True,
                       static_collision=True, nc=0.5, pdms=0.0)]
    result = episode_record("p", "merge", 7, infos, duration=1.5, timed_out=False, latencies_s=[0.001, 0.003],
                            failure=None)
    assert (result.steps, result.route_completion, result.distance) == (3, pytest.approx(0.25), pytest.approx(24.0))
    assert (result.static_collisions, result.at_fault_vehicle_collisions, result.collisions_not_at_fault) == (1, 0, 0)
    assert result.mean_speed == pytest.approx(16.0)
    assert result.comfort_violations == 1
    assert result.pdms == pytest.approx(0.5) and result.nc == pytest.approx(5 / 6)
    assert result.planning_latency_ms == pytest.approx(2.0)
    assert not result.completed and not result.off_road

    finished = episode_record("p", "merge", 7, [step_info(route_progress=1.0, route_completed=True)], duration=0.5,
                              timed_out=False, latencies_s=[0.001], failure=None)
    assert finished.completed and finished.route_completion == 1.0


# ------------------------------------------------------------------ real episodes
def test_same_seeds_give_identical_records():
    tasks = merge_tasks("constant-velocity", 2)
    assert [t.seed for t in tasks] == [2000000, 2000001]  # the first seeds of the test split
    runs = [run_episodes(tasks, SHORT, make_policy, workers=1) for _ in range(2)]
    timing_free = [[dataclasses.replace(r, planning_latency_ms=None) for r in run] for run in runs]
    assert timing_free[0] == timing_free[1]
    first = runs[0][0]
    assert (first.steps, first.duration, first.distance) == (6, pytest.approx(3.0), pytest.approx(60.0))
    assert first.route_completion == pytest.approx(60.0 / (390.0 - ROUTE_END_TOLERANCE), rel=1e-3)
    assert first.timed_out and not first.completed and first.failure is None


@pytest.fixture
def broken_policies(monkeypatch):
    monkeypatch.setitem(registry.BUILTIN_POLICIES, "raises", RaisesAtStepTwo)
    monkeypatch.setitem(registry.BUILTIN_POLICIES, "nan", NanPlan)


def test_failing_policies_fail_their_episodes_and_the_run_goes_on(broken_policies, tmp_path, capsys):
    raised, nan, fine = run_episodes(merge_tasks("raises", 1) + merge_tasks("nan", 1)
                                     + merge_tasks("constant-velocity", 1), SHORT, make_policy, workers=1)
    assert raised.failure == "step 2: RaisesAtStepTwo.act raised RuntimeError: planner blew up"
    assert raised.steps == 2 and raised.route_completion == pytest.approx(20.0 / (390.0 - ROUTE_END_TOLERANCE), rel=1e-3)
    assert "non-finite" in nan.failure and nan.failure.startswith("step 0:")
    assert nan.steps == 0 and nan.pdms is None and nan.route_completion == 0.0
    assert fine.failure is None and fine.steps == 6
    assert metrics.driving_score([raised, nan]) == 0.0

    main(["--policy", "nan", "--scenarios", "merge", "--episodes", "1", "--workers", "1", "--out", str(tmp_path),
          "duration=3"])
    report = (tmp_path / "nan" / "report.md").read_text()
    assert "Failed episodes (1; DS 0, SR 0)" in report and "nan / merge / seed 2000000: step 0:" in report
    saved = json.loads((tmp_path / "nan" / "metrics.json").read_text())
    assert saved["failures"][0]["failure"].startswith("step 0: the plan has non-finite values")


# ------------------------------------------------------------------ bad input
def test_unknown_override_key_is_one_clear_error_before_any_episode(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--policy", "constant-velocity", "--scenarios", "merge", "--out", str(tmp_path), "no_such_key=1"])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert "env override for scenario 'merge': unknown config key 'no_such_key'" in error
    assert "known keys here" in error
    assert list(tmp_path.iterdir()) == []  # nothing ran, nothing was written


def test_unknown_policy_is_one_clear_error_listing_the_valid_ones(tmp_path, capsys):
    with pytest.raises(ValueError, match=r"unknown policy 'no-such-policy'; built-in policies are .*'idm'"):
        make_policy("no-such-policy")
    with pytest.raises(SystemExit):
        main(["--policy", "no-such-policy", "--out", str(tmp_path)])
    assert "unknown policy 'no-such-policy'" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_cli_writes_metrics_report_and_episode_rows(tmp_path, capsys):
    main(["--episodes", "1", "--scenarios", "merge", "highway", "--policy", "constant-velocity", "duration=3",
          "--workers", "2", "--out", str(tmp_path)])
    run_dir = tmp_path / "constant-velocity"
    printed = capsys.readouterr().out
    assert "| policy | scenario | RC | DS | SR |" in printed
    for scenario in ("merge", "highway", "**overall**"):
        assert f"| constant-velocity | {scenario} |" in printed

    saved = json.loads((run_dir / "metrics.json").read_text())
    assert [(e["scenario"], e["seed"]) for e in saved["episodes"]] == [("merge", 2000000), ("highway", 2000000)]
    assert saved["config"]["env"]["merge"]["duration"] == 3 and saved["config"]["env_overrides"]["duration"] == 3
    assert saved["config"]["eval"]["workers"] == 2
    assert saved["command"][-5:] == ["duration=3", "--workers", "2", "--out", str(tmp_path)]
    assert saved["git_revision"] and saved["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    merge = saved["aggregates"]["constant-velocity"]["merge"]
    assert merge["rc"] == pytest.approx(60.0 / (390.0 - ROUTE_END_TOLERANCE), rel=1e-3) and merge["episodes"] == 1

    with open(run_dir / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(row["scenario"], row["steps"]) for row in rows] == [("merge", "6"), ("highway", "6")]
    report = (run_dir / "report.md").read_text()
    assert "| constant-velocity | **overall** |" in report
    assert not list(run_dir.glob("*.tmp"))


@pytest.mark.slow
def test_a_sigterm_writes_the_finished_episodes_marked_partial_and_exits_143(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(registry.BUILTIN_POLICIES, "stops", SigtermInSecondEpisode)
    monkeypatch.setattr(SigtermInSecondEpisode, "episodes", 0)
    code = main(["--policy", "stops", "--episodes", "2", "--scenarios", "merge", "highway", "--workers", "1",
                 "--plots", "--out", str(tmp_path), "duration=3"])
    assert code == 143
    run_dir = tmp_path / "stops"
    saved = json.loads((run_dir / "metrics.json").read_text())
    assert saved["partial"] == {"episodes": 2, "of": 4, "stopped_by": "SIGTERM"}  # the one it was in finished
    assert [(e["scenario"], e["seed"]) for e in saved["episodes"]] == [("merge", 2000000), ("merge", 2000001)]
    assert saved["aggregates"]["stops"]["overall"]["episodes"] == 2
    with open(run_dir / "episodes.csv") as f:
        assert len(list(csv.DictReader(f))) == 2
    assert ("# Closed-loop evaluation: stops (PARTIAL: 2 of 4 episodes, the first ones; stopped by SIGTERM)"
            in (run_dir / "report.md").read_text())
    assert "SIGTERM: saving the finished episodes at the next safe point" in capsys.readouterr().out
    assert not (run_dir / "plots").exists()  # a partial run's plots would mislead


# ------------------------------------------------------------ checkpoint policies
def test_checkpoint_policy_plan_is_the_argmax_mode_of_the_model(tiny_checkpoint, merge_env):
    import torch

    policy = make_policy(f"checkpoint:{tiny_checkpoint}")
    env, observation = merge_env
    policy.reset(env.unwrapped)
    plan = policy.act(observation, env.unwrapped)
    assert plan.shape == (8, 3) and plan.dtype == np.float32 and np.isfinite(plan).all()
    with torch.no_grad():
        out = policy.model({k: torch.as_tensor(observation[k])[None]
                            for k in ("images", "camera_intrinsics", "camera_to_ego", "ego_status")})
    expected = out["trajectories"][0, out["scores"][0].argmax()].numpy()
    np.testing.assert_allclose(plan, expected, atol=1e-6)


def test_checkpoint_on_merge_drives_a_clean_episode_and_is_shown_by_its_path(tiny_checkpoint, tmp_path, capsys):
    (result,) = run_episodes(merge_tasks(f"checkpoint:{tiny_checkpoint}", 1), SHORT, make_policy, workers=1)
    assert result.failure is None
    # a random model may leave the road early: an episode ends at the time limit (6 plans), or earlier off the road
    # or in a collision
    collisions = result.at_fault_vehicle_collisions + result.static_collisions + result.collisions_not_at_fault
    assert result.timed_out == (result.steps == 6)
    assert result.timed_out or result.off_road or collisions > 0
    assert np.isfinite(result.pdms) and 0.0 <= result.pdms <= 1.0

    main(["--checkpoint", str(tiny_checkpoint), "--policy", "constant-velocity", "--scenarios", "merge",
          "--episodes", "1", "--workers", "1", "--out", str(tmp_path), "--name", "run", "duration=3"])
    assert f"| {tiny_checkpoint} | merge |" in capsys.readouterr().out
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert list(saved["aggregates"]) == [str(tiny_checkpoint), "constant-velocity"]
    assert saved["failures"] == []


def test_camera_rig_mismatch_is_one_clear_error_before_any_episode(tiny_checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--checkpoint", str(tiny_checkpoint), "--scenarios", "merge", "--out", str(tmp_path), "cameras=null"])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert "camera rig mismatch" in error and "env config cameras: None" in error
    assert "model config cameras: num=3, width=128, height=72" in error
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("problem", ["missing", "corrupt", "foreign"])
def test_bad_checkpoint_is_one_clear_error_and_nothing_is_written(problem, tmp_path, capsys):
    import torch

    path = tmp_path / "in" / f"{problem}.pt"
    if problem != "missing":
        path.parent.mkdir()
        if problem == "corrupt":
            path.write_bytes(b"not a checkpoint at all")
        else:
            torch.save({"weights": torch.zeros(3)}, path)
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as exit_info:
        main(["--checkpoint", str(path), "--scenarios", "merge", "--out", str(out)])
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    expected = {"missing": "does not exist", "corrupt": "cannot be read", "foreign": "is not a rl-veteranad checkpoint"}
    assert f"checkpoint {path}" in error or f"{path} is not" in error
    assert expected[problem] in error
    assert not out.exists()


def test_no_policy_at_all_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "--policy NAME or --checkpoint PATH" in capsys.readouterr().err


def test_ppo_checkpoint_restores_the_refinement_head(tiny_checkpoint, merge_env, tmp_path):
    import torch

    from policies.veteranad_actor.actor import actor_params, make_actor
    from policies.veteranad_actor.config import ActorConfig
    from rl_veteranad.common.checkpoint import load_checkpoint, save_checkpoint
    from rl_veteranad.model import VeteranAD

    pretrain = load_checkpoint(tiny_checkpoint)
    model = VeteranAD.from_config(pretrain["model_config"], pretrain["anchors"])
    model.load_state_dict(pretrain["model_state"])
    config = ActorConfig(delta_max=[0.8, 0.4, 0.04])
    params = actor_params(make_actor(model, config))
    with torch.no_grad():
        params.refinement.out.bias.fill_(0.5)
    actor_state = {k: v for k, v in params.state_dict().items() if not k.startswith("model.")}
    path = tmp_path / "ppo.pt"
    save_checkpoint(path, {**pretrain, "kind": "ppo", "actor_state": actor_state,
                           "critic_state": {}, "config": {"actor": {"delta_max": [0.8, 0.4, 0.04]}}})
    policy = make_policy(f"checkpoint:{path}")
    env, observation = merge_env
    plan = policy.act(observation, env.unwrapped)
    with torch.no_grad():
        out = policy.model({k: torch.as_tensor(observation[k])[None]
                            for k in ("images", "camera_intrinsics", "camera_to_ego", "ego_status")})
    expected = out["trajectories"][0, out["scores"][0].argmax()] + torch.tensor([0.8, 0.4, 0.04]) * np.tanh(0.5)
    np.testing.assert_allclose(plan, expected.numpy(), atol=1e-5)
