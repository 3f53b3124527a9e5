"""Oracle policies (policies.oracles): their specs and labels, their plans on a real merge state against an
independent computation from PDM-Closed's plan, and a short closed-loop benchmark beside the plain checkpoint.

The checkpoint is the tiny random VeteranAD of conftest.py; real episodes are merge with ``duration=3`` (6 plans),
as in tests/test_evaluate.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from policies import make_policy, policy_label
from policies.checkpoint_policy import CheckpointPolicy
from policies.experts import PDMClosedPolicy
from policies.oracles import LEARNED_REFINEMENT, OraclePolicy
from policies.registry import ORACLE_FORMS, OracleSpec, parse_oracle_spec
from policies.veteranad_actor.actor import actor_params
from policies.veteranad_actor.checkpoint_state import heads_state
from rl_veteranad.common.checkpoint import load_checkpoint, save_checkpoint
from rl_veteranad.eval.evaluate import main
from rl_veteranad.eval.open_loop_metrics import check_open_loop_policy

PRETRAIN_DELTA_MAX = [1.0, 0.5, 0.05]  # policies.veteranad_actor.config.ActorConfig's default, a pretrain checkpoint's


# ------------------------------------------------------------ specs and labels
@pytest.mark.parametrize(("spec", "parts"), [
    ("oracle-mode:runs/a.pt", OracleSpec("oracle-mode", None, "runs/a.pt")),
    ("oracle-choice:runs/a.pt", OracleSpec("oracle-choice", None, "runs/a.pt")),
    ("oracle-refine:runs/a.pt", OracleSpec("oracle-refine", None, "runs/a.pt")),
    ("oracle-refine@2,2,0.2:runs/a.pt", OracleSpec("oracle-refine", (2.0, 2.0, 0.2), "runs/a.pt")),
    ("oracle-refine@0,1e6,0.5:x@y:z.pt", OracleSpec("oracle-refine", (0.0, 1e6, 0.5), "x@y:z.pt")),
    ("oracle-driven-refine@2,2,0.2:runs/a.pt", OracleSpec("oracle-driven-refine", (2.0, 2.0, 0.2), "runs/a.pt")),
])
def test_oracle_specs_parse_into_variant_bounds_and_path(spec, parts):
    assert parse_oracle_spec(spec) == parts


@pytest.mark.parametrize(("spec", "problem"), [
    ("oracle-best:a.pt", "unknown oracle 'oracle-best' (the oracles are ['oracle-mode', 'oracle-choice', "
                         "'oracle-refine', 'oracle-driven-refine'])"),
    ("oracle-mode", "it names no checkpoint"),
    ("oracle-refine@1,1,1:", "it names no checkpoint"),
    ("oracle-mode@1,1,1:a.pt", "oracle-mode takes no bounds, since it does not refine"),
    ("oracle-choice@1,1,1:a.pt", "oracle-choice takes no bounds, since it refines as the checkpoint learned"),
    ("oracle-refine@1,2:a.pt", "the bounds '1,2' are not three comma-separated numbers (x, y, heading)"),
    ("oracle-refine@1,x,2:a.pt", "the bounds '1,x,2' are not three comma-separated numbers (x, y, heading)"),
    ("oracle-refine@:a.pt", "the bounds '' are not three comma-separated numbers (x, y, heading)"),
    ("oracle-refine@1,-0.5,0.05:a.pt", "the bounds '1,-0.5,0.05' must be finite and >= 0"),
    ("oracle-refine@1,nan,0.05:a.pt", "the bounds '1,nan,0.05' must be finite and >= 0"),
])
def test_a_bad_oracle_spec_is_one_error_naming_the_problem_and_the_right_forms(spec, problem):
    with pytest.raises(ValueError) as error:
        make_policy(spec)
    assert str(error.value) == f"policy spec '{spec}': {problem}; write {ORACLE_FORMS}"
    assert "oracle-refine@DX,DY,DHEADING:<checkpoint path>" in ORACLE_FORMS


def test_an_unknown_policy_names_the_oracle_forms_too():
    with pytest.raises(ValueError, match=r"unknown policy 'no-such-policy'; built-in policies are .*'idm'.*"
                                         r"checkpoint:<path> or an oracle: oracle-mode:<checkpoint path>"):
        make_policy("no-such-policy")


def test_each_variant_and_bounds_has_its_own_label_apart_from_the_plain_checkpoint():
    specs = ["checkpoint:runs/a.pt", "oracle-mode:runs/a.pt", "oracle-choice:runs/a.pt", "oracle-refine:runs/a.pt",
             "oracle-refine@2,2,0.2:runs/a.pt", "oracle-refine@1,1,0.1:runs/a.pt"]
    assert [policy_label(spec) for spec in specs] == ["runs/a.pt", *specs[1:]]


def test_an_oracle_needs_the_live_simulator_so_open_loop_refuses_it():
    with pytest.raises(ValueError, match=r"policy 'oracle-mode:runs/a.pt' needs the live simulator"):
        check_open_loop_policy("oracle-mode:runs/a.pt")


def ppo_checkpoint(tiny_checkpoint, path, delta_max, refinement_seed: int | None = None):
    """The tiny checkpoint saved as a "ppo" one with actor delta_max ``delta_max``; with ``refinement_seed``, its
    refinement head's last layer random (nonzero) instead of zero."""
    params = actor_params(CheckpointPolicy(tiny_checkpoint).actor)
    if refinement_seed is not None:
        torch.manual_seed(refinement_seed)
        torch.nn.init.normal_(params.refinement.out.weight, std=0.5)
    save_checkpoint(path, {**load_checkpoint(tiny_checkpoint), "kind": "ppo", "actor_state": heads_state(params),
                           "critic_state": {}, "config": {"actor": {"delta_max": delta_max}}})
    return path


def test_refinement_bounds_default_to_the_checkpoints_actor_delta_max(tiny_checkpoint, tmp_path):
    assert make_policy(f"oracle-mode:{tiny_checkpoint}").refine_bounds is None
    assert make_policy(f"oracle-choice:{tiny_checkpoint}").refine_bounds == LEARNED_REFINEMENT
    np.testing.assert_array_equal(make_policy(f"oracle-refine:{tiny_checkpoint}").refine_bounds,
                                  np.float32(PRETRAIN_DELTA_MAX))
    np.testing.assert_array_equal(make_policy(f"oracle-refine@2,2,0.2:{tiny_checkpoint}").refine_bounds,
                                  np.float32([2, 2, 0.2]))
    # a ppo checkpoint's bounds are those of the actor config it was trained with
    path = ppo_checkpoint(tiny_checkpoint, tmp_path / "ppo.pt", [0.8, 0.4, 0.04])
    np.testing.assert_array_equal(make_policy(f"oracle-refine:{path}").refine_bounds, np.float32([0.8, 0.4, 0.04]))


def test_a_missing_checkpoint_is_the_checkpoints_error(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        make_policy(f"oracle-mode:{tmp_path / 'missing.pt'}")


# ------------------------------------------------------------ plans on a real state
def test_oracle_plans_are_the_mode_nearest_the_expert_and_its_bounded_refinement(tiny_checkpoint, merge_env):
    env, observation = merge_env
    state = env.unwrapped
    checkpoint = CheckpointPolicy(tiny_checkpoint)
    checkpoint.reset(state)
    checkpoint.act(observation, state)
    modes = checkpoint.last_modes.plans
    expert = PDMClosedPolicy().act(observation, state)
    distances = [np.mean([np.hypot(*(mode[t, :2] - expert[t, :2])) for t in range(len(expert))]) for mode in modes]
    nearest = int(np.argmin(distances))
    assert nearest != checkpoint.last_modes.chosen  # the random scorer's pick is not the oracle's here

    def plan_of(spec: str):
        policy = make_policy(spec)
        policy.reset(state)
        plan = policy.act(observation, state)
        np.testing.assert_array_equal(policy.last_modes.plans, modes)  # the checkpoint's modes, named for the video
        assert policy.last_modes.chosen == nearest
        assert plan.shape == (8, 3) and plan.dtype == np.float32
        return plan

    np.testing.assert_array_equal(plan_of(f"oracle-mode:{tiny_checkpoint}"), modes[nearest])

    # bounds that the expert lies within for some waypoint coordinates and beyond for others
    gap = np.abs(expert - modes[nearest])
    bounds = np.median(gap, axis=0)
    plan = plan_of(f"oracle-refine@{','.join(repr(float(b)) for b in bounds)}:{tiny_checkpoint}")
    bounds32 = bounds.astype(np.float32)
    within, beyond = gap < 0.999 * bounds32, gap > 1.001 * bounds32
    assert within.sum() >= 6 and beyond.sum() >= 6
    np.testing.assert_array_equal(plan[within], expert[within])
    assert np.all(np.abs(plan - modes[nearest]) <= bounds32 * (1 + 1e-6))
    np.testing.assert_allclose(np.abs(plan - modes[nearest])[beyond], np.broadcast_to(bounds32, gap.shape)[beyond],
                               rtol=1e-5)

    # the driven variant refines the checkpoint's own argmax mode instead, by the same rule
    driven = checkpoint.last_modes.chosen
    policy = make_policy(f"oracle-driven-refine@{','.join(repr(float(b)) for b in bounds)}:{tiny_checkpoint}")
    policy.reset(state)
    plan = policy.act(observation, state)
    assert policy.last_modes.chosen == driven
    driven_gap = np.abs(expert - modes[driven])
    reach = driven_gap < 0.999 * bounds32
    assert reach.sum() >= 3 and (~reach).sum() >= 3
    np.testing.assert_array_equal(plan[reach], expert[reach])
    np.testing.assert_allclose(np.abs(plan - modes[driven])[~reach],
                               np.broadcast_to(bounds32, driven_gap.shape)[~reach], rtol=1e-5)
    np.testing.assert_array_equal(plan_of(f"oracle-refine@1e6,1e6,1e6:{tiny_checkpoint}"), expert)
    # a pretrain checkpoint's refinement is zero: its own refinement of the nearest mode is that mode
    np.testing.assert_array_equal(plan_of(f"oracle-choice:{tiny_checkpoint}"), modes[nearest])


def test_oracle_choice_drives_the_nearest_mode_with_the_checkpoints_own_refinement(tiny_checkpoint, merge_env,
                                                                                   tmp_path):
    env, observation = merge_env
    state = env.unwrapped
    delta_max = np.float32([2.0, 1.0, 0.1])
    path = ppo_checkpoint(tiny_checkpoint, tmp_path / "refining.pt", delta_max.tolist(), refinement_seed=0)
    checkpoint = CheckpointPolicy(path)
    checkpoint.reset(state)
    own_plan = checkpoint.act(observation, state)
    modes = checkpoint.last_modes
    # every mode's mean refinement, within delta_max of it; the driven plan is the chosen mode's
    delta = modes.refined - modes.plans
    assert modes.refined.shape == modes.plans.shape and np.abs(delta).max() > 0.1 * delta_max.max()
    assert np.all(np.abs(delta) <= delta_max * (1 + 1e-6))
    np.testing.assert_allclose(own_plan, modes.refined[modes.chosen], atol=1e-5)

    expert = PDMClosedPolicy().act(observation, state)
    nearest = int(np.argmin(np.linalg.norm(modes.plans[..., :2] - expert[:, :2], axis=-1).mean(-1)))
    oracle = make_policy(f"oracle-choice:{path}")
    oracle.reset(state)
    plan = oracle.act(observation, state)
    assert oracle.last_modes.chosen == nearest
    np.testing.assert_allclose(plan, modes.refined[nearest], atol=1e-5)
    assert np.abs(plan - modes.plans[nearest]).max() > 0.05  # the refinement is driven, not the bare mode


def test_an_oracle_refuses_a_refinement_it_does_not_know(tiny_checkpoint):
    with pytest.raises(ValueError, match=r"refine_bounds 'mine': pass \(x, y, heading\) bounds, None \(unrefined\) "
                                         r"or 'learned' \(the checkpoint's own refinement\)"):
        OraclePolicy(CheckpointPolicy(tiny_checkpoint), "mine")


# ------------------------------------------------------------ the benchmark
@pytest.mark.slow
def test_oracles_run_in_the_benchmark_beside_the_plain_checkpoint(tiny_checkpoint, tmp_path, capsys):
    oracle_mode, oracle_expert = f"oracle-mode:{tiny_checkpoint}", f"oracle-refine@1e6,1e6,1e6:{tiny_checkpoint}"
    main(["--policy", oracle_mode, "--policy", oracle_expert, "--checkpoint", str(tiny_checkpoint),
          "--policy", "pdm-closed", "--scenarios", "merge", "--episodes", "1", "--workers", "1",
          "--out", str(tmp_path), "--name", "run", "--video", "1", "--film", oracle_mode, "duration=3"])
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert list(saved["aggregates"]) == [oracle_mode, oracle_expert, str(tiny_checkpoint), "pdm-closed"]
    assert all(saved["aggregates"][label]["overall"]["episodes"] == 1 for label in saved["aggregates"])
    assert saved["failures"] == []
    episodes = {episode["policy"]: episode for episode in saved["episodes"]}
    # within unbounded reach the oracle drives the expert's plans, so its episode is PDM-Closed's, but for latency
    same = {key for key in episodes["pdm-closed"] if key not in ("policy", "planning_latency_ms")}
    assert {key: episodes[oracle_expert][key] for key in same} == {key: episodes["pdm-closed"][key] for key in same}
    assert episodes[oracle_mode]["steps"] >= 1
    assert f"| {oracle_mode} | merge |" in capsys.readouterr().out
    assert len(list((tmp_path / "run" / "videos").glob("*.gif"))) == 1


def test_an_oracle_is_checked_against_the_camera_rig_as_its_checkpoint(tiny_checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--policy", f"oracle-mode:{tiny_checkpoint}", "--scenarios", "merge", "--out", str(tmp_path),
              "cameras=null"])
    assert exit_info.value.code == 2
    assert "camera rig mismatch" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
