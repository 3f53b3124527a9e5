"""PDM-Closed's gap acceptance at junctions (envs.pdm_closed._junction_stop_lines), on the intersection's road.

The ego drives straight north through the crossing (lane o0 -> ir0 -> il2, x = 2 m, heading -y); its junction
stretch crosses the horizontal road, whose lanes have right of way (highway-env priority 3 against 1).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from envs import pdms
from envs.pdm_closed import PDMClosedPlanner
from envs.road_map import Route, lane_path
from envs.scenarios import env_id
from envs.tracker import PLAN_DT, PLAN_STEPS

DT = 0.1
TIMES = np.arange(int(round(PLAN_STEPS * PLAN_DT / DT)) + 1) * DT  # 4 s of profile
AGENT_STATES = len(TIMES) + 9  # the forecasts' extra 0.9 s (TTC look-ahead)
S0 = 54.0  # [m] along the path: the ego at y = 17 m, its front 5.5 m before the junction (y = 9 m)


@pytest.fixture(scope="module")
def world():
    env = gym.make(env_id("intersection"), config={"cameras": None, "compute_labels": False})
    env.reset(seed=0)
    base = env.unwrapped
    network = base.road.network
    route = [("o0", "ir0", 0), ("ir0", "il2", None), ("il2", "o2", None)]
    xy, _, _ = lane_path(network, ("o0", "ir0", 0), 40.0, 120.0, route, 2.0)
    yield base.road_map, Route(xy, np.full(len(xy), 10.0)), base.pdm_config
    env.close()


def crossing_traffic(xy: tuple[float, float], heading: float, speed: float) -> pdms.AgentTracks:
    """One car at ``xy`` the whole forecast (a stream of crossing cars, as far as the check can tell)."""
    n = AGENT_STATES
    return pdms.AgentTracks(xy=np.tile(np.array(xy, dtype=float), (n, 1, 1)), heading=np.full((n, 1), heading),
                            speed=np.full((n, 1), speed), length=np.array([5.0]), width=np.array([2.0]),
                            valid=np.ones((n, 1), dtype=bool), static=np.zeros(1, dtype=bool))


def stop_lines(world, agents: pdms.AgentTracks, s0: float, speeds=(8.0, 2.0, 0.5)) -> np.ndarray:
    road_map, path, pdm_config = world
    profiles = s0 + np.array(speeds)[:, None] * TIMES[None]  # constant-speed rows
    agent_s, agent_d = path.project(agents.xy)
    return PDMClosedPlanner()._junction_stop_lines(profiles, s0, path, agents, agent_s, agent_d, TIMES, pdm_config,
                                                   road_map)


def entry_of(world, s0: float) -> float:
    road_map, path, _ = world
    inside = np.flatnonzero(road_map.in_junction(path.xy) & (path.s > s0 + 2.5))
    return float(path.s[inside[0]])


def test_a_profile_that_would_meet_crossing_traffic_with_right_of_way_stops_at_the_junction_entry(world):
    s0 = S0
    eastbound = crossing_traffic((4.5, 2.0), 0.0, 8.0)  # on the lane with right of way, 2.5 m beside the path
    lines = stop_lines(world, eastbound, s0)
    entry = entry_of(world, s0)
    # 8 m/s crosses its lane in 4 s; 2 m/s crawls to within a car length of it by the forecasts' 4.9 s, its front
    # in the junction; 0.5 m/s never enters the junction
    assert lines[0] == lines[1] == pytest.approx(entry) and np.isinf(lines[2])
    assert entry > s0 + 2.5  # the stop line is ahead of the ego's front


def test_no_stop_line_without_traffic_with_right_of_way_or_once_inside(world):
    s0 = S0
    assert np.all(np.isinf(stop_lines(world, pdms.AgentTracks.empty(AGENT_STATES), s0)))
    # the northern approach's left turn (priority 0) yields to the ego, as highway-env's traffic does by priority
    assert np.all(np.isinf(stop_lines(world, crossing_traffic((4.5, 0.26), np.deg2rad(30.0), 8.0), s0)))
    # a car standing there is an obstacle for the IDM, not traffic to yield to
    assert np.all(np.isinf(stop_lines(world, crossing_traffic((4.5, 2.0), 0.0, 0.0), s0)))
    # driving along the path (a leader), not across it
    assert np.all(np.isinf(stop_lines(world, crossing_traffic((2.0, 2.0), -np.pi / 2, 8.0), s0)))
    # the ego's front already in the junction: stopping there is no better than getting out, the scorer decides
    assert np.all(np.isinf(stop_lines(world, crossing_traffic((4.5, 2.0), 0.0, 8.0), entry_of(world, s0))))
