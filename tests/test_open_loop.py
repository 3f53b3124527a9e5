"""Open-loop PDMS on logged frames (envs.open_loop): the expert's own future, constant velocity, determinism,
L2, and a constructed off-road frame.

The dataset is tiny: one 10 s PDM-Closed episode each of the roundabout and the intersection (seed 0 of the
train split, no cameras), 13 frames each.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import all_frames

from envs import open_loop
from envs.open_loop import OpenLoopScene, l2_errors, score_dataset, score_plans
from envs.scenarios import SCENARIOS
from policies.baselines import ConstantVelocityPolicy
from rl_veteranad.data import collect, load_dataset

ENV = {"duration": 10, "cameras": None}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("open_loop")
    collect(root, env_overrides=ENV, scenarios=["roundabout", "intersection"], seeds_per_scenario=1, split="train",
            workers=1, shard_size=1, progress=False)
    return load_dataset(root, "train")


@pytest.fixture(scope="module")
def frames(dataset):
    return all_frames(dataset)


def constant_velocity(frames) -> np.ndarray:
    policy = ConstantVelocityPolicy()
    return np.stack([policy.act({"ego_status": status.numpy()}) for status in frames["ego_status"]])


@pytest.fixture(scope="module")
def reports(dataset, frames):
    return {
        "future_plan": score_dataset(dataset, frames["future_plan"]),
        "expert_plan": score_dataset(dataset, frames["expert_plan"]),
        "constant_velocity": score_dataset(dataset, constant_velocity(frames)),
    }


def test_every_logged_agent_is_present_at_its_frame_and_within_perception_range(frames):
    valid, size, futures = frames["agent_valid"], frames["agent_size"], frames["agent_futures"]
    slot = size[..., 0] > 0
    assert torch.equal(valid.any(dim=1), slot) and torch.equal(valid[:, 0], slot)  # nobody appears later
    assert torch.equal(frames["ego_state"][:, :3], frames["ego_pose"])
    distance = (futures[:, 0, :, :2] - frames["ego_state"][:, None, :2]).norm(dim=-1)
    assert bool((distance[slot] < 80.0).all())
    ordered = torch.where(slot, distance, torch.inf)
    assert torch.equal(ordered, ordered.sort(dim=1).values)  # nearest first


def test_the_experts_logged_future_scores_high_on_its_own_frames(dataset, reports):
    assert len(dataset) == 26 and dataset.scenarios == ["roundabout", "intersection"]
    future = reports["future_plan"]
    means = future.means()
    print({name: {k: round(v, 3) for k, v in r.means().items()} for name, r in reports.items()})
    # what the expert drove, re-tracked against the traffic as it was: no collision, on the road, no TTC breach
    assert means["NC"] == 1.0 and means["TTC"] >= 0.9 and means["DAC"] >= 0.9
    # EP is against PDM-Closed's plan at the frame, which is more optimistic than what the expert later did
    assert means["EP"] > 0.8
    # comfort is the sub-score it loses most on (2 Hz replanning; the roundabout's lane kinks): measured 0.949
    assert means["PDMS"] > 0.9 and means["C"] < means["TTC"]
    without_comfort = future.nc * future.dac * (5 * future.ep + 5 * future.ttc + 2) / 12
    assert without_comfort.mean() > 0.9
    # the plan PDM-Closed made at the frame is the EP reference: it scores EP 1 wherever it is safe
    expert = reports["expert_plan"]
    assert np.all(expert.ep[expert.nc * expert.dac > 0] == 1.0) and expert.means()["PDMS"] > 0.85


def test_constant_velocity_scores_lower_on_the_roundabout_and_the_intersection(reports):
    future, cv = reports["future_plan"], reports["constant_velocity"]
    assert cv.means()["PDMS"] < future.means()["PDMS"] - 0.2
    for scenario in ("roundabout", "intersection"):
        index = SCENARIOS.index(scenario)
        assert cv.means(cv.scenario == index)["PDMS"] < future.means(future.scenario == index)["PDMS"], scenario
    # straight ahead on a ring leaves the road
    assert cv.means(cv.scenario == SCENARIOS.index("roundabout"))["DAC"] < 0.5
    assert np.all(cv.comfort == 1.0)  # constant speed, straight: trivially comfortable


def test_l2_of_the_logged_future_against_itself_is_zero(reports, frames):
    future = reports["future_plan"]
    assert future.l2.shape == (26, 4) and np.all(future.l2 == 0.0) and future.means()["L2_avg"] == 0.0
    shifted = frames["future_plan"].numpy().copy()
    shifted[..., :2] += np.array([3.0, 4.0], dtype=np.float32)
    np.testing.assert_allclose(l2_errors(shifted, frames["future_plan"]), 5.0, rtol=1e-5)
    cv = reports["constant_velocity"].means()
    assert 0 < cv["L2_1s"] < cv["L2_2s"] < cv["L2_3s"] < cv["L2_4s"]
    assert cv["L2_avg"] == pytest.approx(np.mean([cv[f"L2_{t}s"] for t in (1, 2, 3, 4)]))


def test_scoring_is_deterministic_and_takes_plain_arrays(dataset, frames, reports):
    rows = [0, 7, 20, 25]
    again = score_dataset([dataset[i] for i in rows], frames["future_plan"][rows],
                          env_configs=open_loop.env_configs_of(dataset.manifest))
    first = reports["future_plan"]
    for name in ("nc", "dac", "ttc", "comfort", "ep", "pdms", "progress", "l2"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name)[rows], err_msg=name)
    # a frame as a plain dict of numpy arrays, and several proposals at once
    frame = {k: dataset[20][k].numpy() for k in open_loop.FRAME_KEYS + ("expert_plan",)}
    scene = OpenLoopScene.from_frame(frame, open_loop.env_configs_of(dataset.manifest)["intersection"])
    plans = np.stack([frames["future_plan"][20].numpy(), frames["expert_plan"][20].numpy()])
    result = score_plans(scene, plans, frame["expert_plan"])
    assert result.score[0] == first.pdms[20] and result.score[1] == reports["expert_plan"].pdms[20]
    assert scene.rollout(plans).shape == (2, 41, 4) and scene.agents.num_states == 50


def _highway_frame(agents: list[tuple[float, float, float]] = ()) -> dict:
    """A constructed frame on the default 4-lane highway (lane centres at world y = 0, 4, 8, 12): the ego in the
    second lane at x = 100 m, 20 m/s, heading along the road; ``agents`` (x, y, speed) drive straight."""
    futures = np.zeros((50, 24, 4))
    valid = np.zeros((50, 24), dtype=bool)
    size = np.zeros((24, 2))
    t = np.arange(50) * 0.1
    for a, (x, y, speed) in enumerate(agents):
        futures[:, a] = np.stack([x + speed * t, np.full(50, y), np.zeros(50), np.full(50, speed)], axis=1)
        valid[:, a] = True
        size[a] = (5.0, 2.0)
    route_x = 80.0 + 2.0 * np.arange(111)
    return {
        "scenario": np.int64(SCENARIOS.index("highway")), "ego_state": np.array([100.0, 4.0, 0.0, 20.0]),
        "agent_futures": futures, "agent_valid": valid, "agent_size": size, "agent_static": np.zeros(24, bool),
        "route_xy": np.stack([route_x, np.full(111, 4.0)], axis=1), "route_speed_limit": np.full(111, 30.0),
    }


def test_a_plan_off_the_road_gets_dac_zero_on_a_constructed_frame():
    scene = OpenLoopScene.from_frame(_highway_frame())
    times = np.arange(1, 9) * 0.5
    straight = np.stack([20.0 * times, np.zeros(8), np.zeros(8)], axis=1)
    one_lane_right = straight.copy()
    one_lane_right[:, 1] = -4.0 * np.clip(times / 2.0, 0.0, 1.0)  # ego frame y is left: right is world +y
    off_left = straight.copy()
    off_left[:, 1] = 8.0 * times  # 32 m left of the second lane: off the road's left edge (world y < -2.4)
    result = score_plans(scene, np.stack([straight, one_lane_right, off_left]), straight)
    assert result.dac.tolist() == [1.0, 1.0, 0.0]
    assert result.score[2] == 0.0 and result.nc.tolist() == [1.0, 1.0, 1.0]
    assert result.score[0] == 1.0 and result.ep[0] == 1.0  # the reference itself: perfect
    # a stopped car ahead in the lane: driving straight into it is an at-fault collision, the lane change is not
    blocked = OpenLoopScene.from_frame(_highway_frame([(150.0, 4.0, 0.0)]))
    result = score_plans(blocked, np.stack([straight, one_lane_right]), None)
    assert result.nc.tolist() == [0.0, 1.0] and result.score[0] == 0.0
