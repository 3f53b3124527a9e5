"""The scenarios as torchrl environments: specs, typed info entries, agreement with the gym env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

import envs  # noqa: F401
from envs.driving_env import STEP_INFO_FIELDS
from envs.scenarios import SCENARIOS, env_id
from envs.torchrl_env import make_torchrl_env
from envs.tracker import PLAN_DT, PLAN_STEPS

TORCH = {np.float32: torch.float32, np.bool_: torch.bool}
PLAN_TIMES = torch.arange(1, PLAN_STEPS + 1, dtype=torch.float32) * PLAN_DT


def constant_velocity(td):
    speed = td["ego_status"][..., 0]
    action = torch.zeros(td.batch_size + (PLAN_STEPS, 3))
    action[..., 0] = speed[..., None] * PLAN_TIMES
    td["action"] = action
    return td


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_check_env_specs(scenario):
    # random actions from the action box are mostly absurd plans: clip them
    env = make_torchrl_env(scenario, {"plan": {"invalid": "clip"}})
    env.set_seed(0)
    check_env_specs(env)
    env.close()


def test_rollout_carries_typed_scores_and_labels():
    env = make_torchrl_env("highway")
    env.set_seed(3)
    td = env.rollout(4, constant_velocity, break_when_any_done=True)
    steps = td.batch_size[0]
    assert steps == 4 and not td["next", "done"].any()  # constant velocity on an open highway: no episode end
    for name, dtype in STEP_INFO_FIELDS.items():
        assert td["next", name].dtype == TORCH[dtype], name
        assert td["next", name].shape == (steps,), name
        assert td[name].dtype == TORCH[dtype], name
    assert td["next", "bev_semantics"].dtype == torch.uint8
    assert td["next", "bev_semantics"].shape == (steps, 128, 64)
    assert td["next", "agent_boxes"].shape == (steps, 16, 8)
    assert td["next", "agent_boxes"].dtype == torch.float32
    assert td["next", "reward"].dtype == torch.float32
    assert td["action"].shape == (steps, PLAN_STEPS, 3)
    # scores are zero on reset (the reset info has none) and in range after a step
    assert td["pdms"][0] == 0.0 and not td["collision"][0]
    pdms = td["next", "pdms"]
    assert ((pdms >= 0) & (pdms <= 1)).all() and (pdms > 0).any()
    assert (td["next", "speed"] > 20.0).all()  # 25 m/s at reset, kept by the plan
    # the next observation of step k is the observation of step k + 1
    torch.testing.assert_close(td["next", "ego_status"][:-1], td["ego_status"][1:])
    env.close()


def test_torchrl_env_agrees_with_the_gym_env():
    env = make_torchrl_env("highway", {"compute_labels": False})
    # note: env.set_seed(5) followed by rollout() would play the episode *after* seed 5's
    # (set_seed resets with the seed, rollout resets again); reset(seed=...) plays seed 5's own
    start = env.reset(seed=5)
    td = env.rollout(4, constant_velocity, auto_reset=False, tensordict=start, break_when_any_done=True)
    env.close()

    g = gym.make(env_id("highway"), config={"compute_labels": False})
    obs, _ = g.reset(seed=5)
    np.testing.assert_allclose(td["ego_status"][0].numpy(), obs["ego_status"])
    np.testing.assert_allclose(td["agents"][0].numpy(), obs["agents"])
    for k in range(td.batch_size[0]):
        plan = np.zeros((PLAN_STEPS, 3), dtype=np.float32)
        plan[:, 0] = obs["ego_status"][0] * PLAN_TIMES.numpy()
        obs, reward, terminated, truncated, info = g.step(plan)
        assert td["next", "reward"][k, 0].item() == pytest.approx(reward, abs=1e-6)
        for name in ("pdms", "speed", "progress", "distance"):
            assert td["next", name][k].item() == pytest.approx(float(info[name]), abs=1e-5), name
        assert bool(td["next", "terminated"][k]) == terminated
        assert bool(td["next", "truncated"][k]) == truncated
    g.close()


def test_info_key_selection_and_unknown_keys():
    env = make_torchrl_env("merge", info_keys=["pdms", "bev_semantics"])
    td = env.reset()
    assert "pdms" in td.keys() and "bev_semantics" in td.keys()
    assert "nc" not in td.keys() and "agent_boxes" not in td.keys()
    env.close()
    with pytest.raises(ValueError, match="bogus"):
        make_torchrl_env("merge", info_keys=["pdms", "bogus"])
    # labels are not reported when they are off
    with pytest.raises(ValueError, match="bev_semantics"):
        make_torchrl_env("merge", {"compute_labels": False}, info_keys=["bev_semantics"])
    env = make_torchrl_env("merge", {"compute_labels": False})
    td = env.reset()
    assert "bev_semantics" not in td.keys() and "pdms" in td.keys()
    env.close()
