"""A scenario of your own (README "Your own scenario"): examples/bend_scenario.py registered like the built-in
ones, driven through pretrain -> ppo -> evaluate at a toy budget, its module imported in the worker processes too."""

from __future__ import annotations

import json

import gymnasium as gym
import pytest

import examples.bend_scenario  # noqa: F401  (registers "bend" in this process)
from envs.driving_env import TrajectoryDrivingEnv
from envs.scenarios import SCENARIO_MODULES, SCENARIOS, env_id, import_scenario_modules, register_scenario
from policies import make_policy
from rl_veteranad.common.config import ConfigError, load_config
from rl_veteranad.eval import evaluate
from rl_veteranad.train import ppo, pretrain
from rl_veteranad.train.config import PPOConfig


def test_the_bend_is_a_scenario_like_the_built_in_ones():
    assert SCENARIOS[:4] == ["highway", "merge", "roundabout", "intersection"] and SCENARIOS[4] == "bend"
    env = gym.make(env_id("bend"))
    observation, _ = env.reset(seed=2000000)
    road = env.unwrapped
    assert road.config["vehicles_count"] == 3 and road.config["duration"] == 40  # examples/bend.yaml over common
    assert [lane[:2] for lane in road.route_lanes] == [("a", "b"), ("b", "c"), ("c", "d")]
    expert = make_policy("pdm-closed")
    expert.reset(road)
    for _ in range(10):
        observation, reward, terminated, truncated, info = env.step(expert.act(observation, road))
    assert not (terminated or truncated) and not info["off_road"] and 0.0 < reward <= 1.0
    env.close()
    assert load_config(PPOConfig, "ppo.yaml", overrides=["scenarios=[bend,merge]"]).scenarios == ["bend", "merge"]
    with pytest.raises(ConfigError, match=r"scenarios\[0\] must be one of .*'bend'\], got 'bnd' \(did you mean "
                                          r"'bend'\?\) \(a scenario of your own: .*VETERANAD_SCENARIOS"):
        load_config(PPOConfig, "ppo.yaml", overrides=["scenarios=[bnd]"])


def test_registration_refuses_a_taken_name_a_bad_name_and_a_missing_module(monkeypatch):
    assert register_scenario(examples.bend_scenario.BendScenario) is examples.bend_scenario.BendScenario  # again
    other = type("OtherBend", (examples.bend_scenario.BendScenario,), {})
    with pytest.raises(ValueError, match="scenario 'bend' is already registered by another class"):
        register_scenario(other)
    with pytest.raises(ValueError, match="SCENARIO must be a lower-case name"):
        register_scenario(type("Unnamed", (TrajectoryDrivingEnv,), {"SCENARIO": "My Road"}))
    monkeypatch.setenv(SCENARIO_MODULES, "examples.no_such_scenario")
    with pytest.raises(ImportError, match="VETERANAD_SCENARIOS names the module 'examples.no_such_scenario', which "
                                          "cannot be imported"):
        import_scenario_modules()
    assert SCENARIOS.count("bend") == 1


@pytest.mark.slow
def test_a_scenario_of_your_own_goes_through_pretrain_ppo_and_evaluate(tmp_path, monkeypatch):
    monkeypatch.setenv(SCENARIO_MODULES, "examples.bend_scenario")  # the worker processes register it too
    assert pretrain.main([f"data.root={tmp_path / 'data'}", f"run_dir={tmp_path / 'pretrain'}",
                          "data.scenarios=[bend]", "data.train_seeds=2", "data.val_seeds=1", "data.workers=2",
                          "data.shard_size=1", "data.env={duration: 20}", "anchors.n_init=2", "training.threads=1",
                          "training.batch_size=8", "training.epochs=1", "training.log_every=2"]) == 0
    manifest = json.loads((tmp_path / "data" / "manifest.json").read_text())
    assert set(manifest["env_configs"]) == {"bend"}
    assert ppo.main(["--init", str(tmp_path / "pretrain" / "best.pt"), f"run_dir={tmp_path / 'ppo'}",
                     "scenarios=[bend]", "iterations=1", "collector.workers=2", "collector.frames_per_batch=16",
                     "optim.minibatch_size=8", "optim.critic_warmup_iterations=0", "eval.episodes=1", "eval.workers=1",
                     "eval.perception_episodes=0", "env={duration: 5}", "threads=1"]) == 0
    evaluate.main(["--checkpoint", str(tmp_path / "ppo" / "best.pt"), "--policy", "pdm-closed", "--scenarios",
                   "bend", "--episodes", "2", "--workers", "2", "--out", str(tmp_path), "--name", "bend",
                   "duration=10"])
    aggregates = json.loads((tmp_path / "bend" / "metrics.json").read_text())["aggregates"]
    for policy in (str(tmp_path / "ppo" / "best.pt"), "pdm-closed"):
        assert set(aggregates[policy]) == {"bend", "overall"} and aggregates[policy]["bend"]["episodes"] == 2
        assert 0.0 < aggregates[policy]["bend"]["pdms"] <= 1.0
