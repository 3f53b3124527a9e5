"""envs.traffic: the memoized neighbour search and yielding rules give highway-env's own answers, so the traffic
drives exactly as on the road it replaces, in every scenario."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import Road, RoadNetwork

import envs  # noqa: F401  (registers the scenarios)
from envs import traffic
from envs.scenarios import SCENARIOS, env_id
from policies import make_policy

STEPS = 16  # plan steps of 0.5 s: 8 s of traffic, lane changes and (intersection) yielding included


def make_env(scenario: str):
    return gym.make(env_id(scenario), config={"cameras": None}).unwrapped


def drive(scenario: str, seed: int = 0) -> list[np.ndarray]:
    """Every vehicle's x, y, heading, speed and the reward after each step of an IDM-driven episode."""
    env, policy = make_env(scenario), make_policy("idm")
    observation, _ = env.reset(seed=seed)
    policy.reset(env)
    trace = []
    for _ in range(STEPS):
        observation, reward, terminated, truncated, _ = env.step(policy.act(observation, env))
        trace.append(np.array([[*v.position, v.heading, v.speed] for v in env.road.vehicles]).ravel())
        trace.append(np.array([reward]))
        if terminated or truncated:
            break
    return trace


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_traffic_on_the_memo_road_drives_exactly_as_on_highway_envs_road(scenario, monkeypatch):
    memo = drive(scenario)
    monkeypatch.setattr(traffic, "MEMO_ROADS", {})  # every road stays the scenario's own
    plain = drive(scenario)
    assert len(memo) == len(plain) > 2
    for step, (a, b) in enumerate(zip(memo, plain)):
        np.testing.assert_array_equal(a, b, err_msg=f"{scenario}, entry {step} of the trace")


@pytest.mark.parametrize("scenario, road_class", [("highway", Road), ("intersection", RegulatedRoad)])
def test_a_scenario_road_gets_the_memo_and_keeps_its_class_and_state(scenario, road_class):
    env, policy = make_env(scenario), make_policy("idm")
    observation, _ = env.reset(seed=0)
    policy.reset(env)
    road = env.road
    assert isinstance(road, traffic.MemoRoad) and isinstance(road, road_class)
    assert type(road) is traffic.MEMO_ROADS[road_class]
    assert all(thing.road is road for thing in road.vehicles + road.objects)
    assert len(road.vehicles) > 5
    attributes = set(vars(road))
    for _ in range(2):
        observation = env.step(policy.act(observation, env))[0]
    # the memos are emptied after each act() and check: nothing of one step is read in the next
    assert set(vars(road)) == attributes and all(getattr(road, name) is None for name in type(road).MEMOS)


def test_a_road_of_another_class_is_left_as_it_is():
    class OwnRoad(Road):
        pass

    road = OwnRoad()
    assert traffic.with_memos(road) is road


@pytest.mark.parametrize("connected_lanes", [False, True])
@pytest.mark.parametrize("scenario", ["merge", "roundabout"])
def test_neighbours_inside_and_outside_act_are_highway_envs_for_every_vehicle_and_lane(scenario, connected_lanes):
    env = make_env(scenario)
    observation, _ = env.reset(seed=3)
    for _ in range(4):
        observation = env.step(make_policy("constant-velocity").act(observation, env))[0]
    road = env.road
    road.neighbour_vehicles_connected_lanes = connected_lanes
    lanes = [(a, b, i) for a, ends in road.network.graph.items() for b, lanes in ends.items() for i in range(len(lanes))]
    asks = [(vehicle, lane) for vehicle in road.vehicles for lane in [None, *lanes]]
    expected = [Road.neighbour_vehicles(road, vehicle, lane) for vehicle, lane in asks]
    outside = [road.neighbour_vehicles(vehicle, lane) for vehicle, lane in asks]
    road._projections = {}  # as inside act(): the projections are kept and reused
    inside = [road.neighbour_vehicles(vehicle, lane) for vehicle, lane in asks]
    again = [road.neighbour_vehicles(vehicle, lane) for vehicle, lane in asks]
    road._projections = None
    found = sum(front is not None or rear is not None for front, rear in expected)
    assert found > len(asks) // 4  # the scene has neighbours to find
    assert outside == expected and inside == expected and again == expected


def test_conflicts_within_an_enforcement_are_highway_envs_for_every_pair():
    env = make_env("intersection")
    observation, _ = env.reset(seed=0)
    for _ in range(6):  # after step 6 of seed 0, 3 of the 45 pairs conflict
        observation = env.step(make_policy("constant-velocity").act(observation, env))[0]
    road = env.road
    pairs = [(a, b) for i, a in enumerate(road.vehicles) for b in road.vehicles[i + 1:]]
    expected = [bool(RegulatedRoad.is_conflict_possible(a, b)) for a, b in pairs]
    outside = [road.is_conflict_possible(a, b) for a, b in pairs]
    road._predictions = {}  # as inside enforce_road_rules(): each vehicle predicted once
    inside = [road.is_conflict_possible(a, b) for a, b in pairs]
    assert len(road._predictions) == len(road.vehicles)
    road._predictions = None
    assert 0 < sum(expected) < len(pairs)  # the scene has conflicts and pairs without one
    assert outside == expected and inside == expected


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_the_nearest_lane_is_highway_envs_anywhere_on_the_network(scenario):
    env = make_env(scenario)
    env.reset(seed=0)
    network = env.road.network
    assert type(network) is traffic.NearestLaneNetwork
    rng = np.random.default_rng(0)
    lanes = [lane for to_dict in network.graph.values() for lanes in to_dict.values() for lane in lanes]
    # points on, beside and far from every lane, with any heading and without one; and the exact lane ends, where
    # two lanes meet at the same distance (the first in the network's order wins)
    points = [lane.position(s, lateral) for lane in lanes for s in (0.0, lane.length / 3, lane.length)
              for lateral in (0.0, 2.0, -7.0)] + list(rng.uniform(-150, 400, (200, 2)))
    for point in points:
        for heading in (None, float(rng.uniform(-np.pi, np.pi))):
            assert network.get_closest_lane_index(point, heading) == \
                RoadNetwork.get_closest_lane_index(network, point, heading), (point, heading)
