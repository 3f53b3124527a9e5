"""PDM scorer on constructed scenes on a real two-lane highway-env road.

Lanes are 4 m wide, centred at y = 0 (lane 0) and y = 4 (lane 1), running along
x from 0 to 400 m; the route follows lane 0 (the junction test builds its own
crossing).  Trajectories are built at constant speed or constant acceleration
along x, so every expected value can be worked out by hand.
"""

from __future__ import annotations

import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.road.road import RoadNetwork

from envs.pdms import (
    AgentTracks,
    PDMConfig,
    collision_report,
    combine,
    comfort,
    drivable_area_compliance,
    ego_progress,
    no_at_fault_collisions,
    pdm_score,
    time_to_collision_within_bound,
    _time_derivative,
)
from envs.road_map import RoadMap, Route

DT = PDMConfig().dt
STATES = 41  # 4 s at 10 Hz


@pytest.fixture(scope="module")
def road() -> tuple[RoadMap, Route]:
    network = RoadNetwork.straight_road_network(lanes=2, length=400.0)
    return RoadMap(network), Route.through_lanes(network, [("0", "1", 0)], start_s=0.0, length=390.0)


def drive(x0: float, y: float, speed: float, accel: float = 0.0, lateral_speed: float = 0.0,
          states: int = STATES) -> np.ndarray:
    """States (states, 4) of a car moving along x at constant acceleration, optionally drifting in y."""
    t = np.arange(states) * DT
    v = speed + accel * t
    assert (v >= 0).all(), "helper covers trajectories that do not stop"
    x = x0 + speed * t + 0.5 * accel * t**2
    heading = np.arctan2(lateral_speed, v) if lateral_speed else np.zeros(states)
    return np.stack([x, y + lateral_speed * t, heading, np.hypot(v, lateral_speed)], axis=-1)


def tracks(*states: np.ndarray, static: tuple[bool, ...] | None = None, valid: np.ndarray | None = None) -> AgentTracks:
    """AgentTracks of 5 m x 2 m agents from per-agent state arrays (N, 4), present throughout unless ``valid``."""
    stacked = np.stack(states, axis=1)  # (N, A, 4)
    n_agents = stacked.shape[1]
    return AgentTracks(
        xy=stacked[..., :2],
        heading=stacked[..., 2],
        speed=stacked[..., 3],
        length=np.full(n_agents, 5.0),
        width=np.full(n_agents, 2.0),
        valid=np.ones(stacked.shape[:2], dtype=bool) if valid is None else valid,
        static=np.array(static if static is not None else (False,) * n_agents),
    )


# ----------------------------------------------------------------- NC
def test_rear_ended_by_faster_follower_is_not_at_fault(road):
    road_map, _ = road
    ego = drive(100.0, 0.0, 10.0)[None]
    # bumpers 10 m apart, closing at 10 m/s: contact at 1 s from behind.  The
    # follower then drives on through the ego and is ahead of it from 1.5 s,
    # which would count as a front hit if every overlap were classified rather
    # than each agent's first.
    follower = drive(85.0, 0.0, 20.0)
    report = collision_report(ego, tracks(follower), road_map)
    assert report.nc[0] == 1.0
    assert report.any_collision[0]
    assert not report.at_fault[0]
    assert report.first_at_fault_step[0] == -1


def test_rear_ended_while_straddling_lanes_is_not_at_fault(road):
    road_map, _ = road
    # a rear collision is classified before a lateral one, so spanning two
    # lanes does not make it the ego's fault
    ego = drive(100.0, 2.0, 10.0)[None]
    report = collision_report(ego, tracks(drive(85.0, 2.0, 20.0)), road_map)
    assert report.any_collision[0]
    assert report.nc[0] == 1.0


def test_front_bumper_into_slower_moving_lead_is_at_fault(road):
    road_map, _ = road
    ego = drive(100.0, 0.0, 20.0)[None]
    lead = drive(130.0, 0.0, 5.0)  # 25 m bumper gap closing at 15 m/s: contact at 1.67 s
    report = collision_report(ego, tracks(lead), road_map)
    assert report.nc[0] == 0.0
    assert report.at_fault[0]
    assert report.first_at_fault_step[0] == 17


def test_hitting_stopped_car_scores_zero_and_static_obstacle_half(road):
    road_map, _ = road
    ego = drive(100.0, 0.0, 20.0)[None]
    parked = drive(150.0, 0.0, 0.0)
    assert no_at_fault_collisions(ego, tracks(parked), road_map)[0] == 0.0
    assert no_at_fault_collisions(ego, tracks(parked, static=(True,)), road_map)[0] == 0.5


def test_side_contact_with_stopped_car_is_at_fault_even_inside_own_lane(road):
    road_map, _ = road
    ego = drive(100.0, 0.0, 10.0, lateral_speed=0.5)[None]  # drifting left, still inside lane 0
    jutting_out = drive(107.5, 2.5, 0.0)  # parked 0.5 m into lane 0
    report = collision_report(ego, tracks(jutting_out), road_map)
    assert report.nc[0] == 0.0
    assert report.first_at_fault_step[0] == 8  # along the ego's side, not its front bumper


def test_collision_while_ego_is_stopped_is_not_at_fault(road):
    road_map, _ = road
    ego = drive(100.0, 0.0, 0.0)[None]
    t = np.arange(STATES) * DT
    wrong_way = np.stack([120.0 - 10.0 * t, np.zeros(STATES), np.full(STATES, np.pi), np.full(STATES, 10.0)], -1)
    report = collision_report(ego, tracks(wrong_way), road_map)  # into the ego's front bumper at 1.5 s
    assert report.any_collision[0]
    assert report.nc[0] == 1.0


def test_lateral_contact_while_straddling_lanes_is_at_fault(road):
    road_map, _ = road
    ego = drive(100.0, 2.0, 10.0)[None]  # on the lane boundary: corners at y = 1 and y = 3
    beside = drive(98.5, 3.8, 10.0)  # 0.2 m lateral overlap, front bumper clear of it
    report = collision_report(ego, tracks(beside), road_map)
    assert report.nc[0] == 0.0
    assert report.first_at_fault_step[0] == 0


def test_side_swiped_by_cut_in_inside_own_lane_is_not_at_fault(road):
    road_map, _ = road
    ego = drive(100.0, 0.0, 10.0)[None]  # corners at y = +-1, inside lane 0
    cutting_in = drive(98.5, 4.0, 10.0, lateral_speed=-1.0)  # from lane 1 into the ego's side
    report = collision_report(ego, tracks(cutting_in), road_map)
    assert report.any_collision[0]
    assert report.nc[0] == 1.0
    assert not report.at_fault[0]


def test_only_agents_overlapping_at_some_state_count(road):
    road_map, _ = road
    ego = drive(100.0, 0.0, 10.0)[None]
    neighbour = drive(100.0, 4.0, 10.0)  # next lane, 2 m of free space between the boxes
    report = collision_report(ego, tracks(neighbour), road_map)
    assert not report.any_collision[0]
    assert report.nc[0] == 1.0


def test_agent_absent_at_the_overlapping_states_is_not_hit(road):
    road_map, _ = road
    ego = drive(100.0, 0.0, 20.0)[None]  # passes through x = 150 between 2.25 s and 2.75 s
    parked = drive(150.0, 0.0, 0.0)
    parked[:30] = np.nan  # absent entries may hold anything
    appears_at_3s = (np.arange(STATES) >= 30)[:, None]
    report = collision_report(ego, tracks(parked, valid=appears_at_3s), road_map)
    assert not report.any_collision[0]
    assert report.nc[0] == 1.0
    # present throughout, the same car is hit
    assert collision_report(ego, tracks(drive(150.0, 0.0, 0.0)), road_map).any_collision[0]


# ----------------------------------------------------------------- DAC
def test_corner_off_road_zeroes_dac(road):
    road_map, _ = road
    off = drive(100.0, -1.5, 10.0)  # right corners at y = -2.5, the road ends at y = -2
    inside = drive(100.0, 0.0, 10.0)
    dac = drivable_area_compliance(np.stack([off, inside]), road_map)
    np.testing.assert_array_equal(dac, [0.0, 1.0])


# ----------------------------------------------------------------- EP
def test_stationary_plan_against_progressing_reference_gets_zero_progress(road):
    _, route = road
    ep, raw = ego_progress(drive(100.0, 0.0, 0.0)[None], route, reference_progress=40.0)
    assert raw[0] == 0.0
    assert ep[0] == 0.0


def test_progress_below_threshold_everywhere_gets_full_progress(road):
    _, route = road
    ep, _ = ego_progress(drive(100.0, 0.0, 0.0)[None], route, reference_progress=3.0)
    assert ep[0] == 1.0


def test_half_the_reference_progress_gets_half(road):
    _, route = road
    ep, raw = ego_progress(drive(100.0, 0.0, 5.0)[None], route, reference_progress=40.0)
    assert raw[0] == pytest.approx(20.0)
    assert ep[0] == pytest.approx(0.5)


def test_without_reference_progress_is_normalized_by_best_proposal(road):
    _, route = road
    ego = np.stack([drive(100.0, 0.0, 5.0), drive(100.0, 0.0, 10.0)])  # 20 m and 40 m
    ep, raw = ego_progress(ego, route, reference_progress=None)
    np.testing.assert_allclose(raw, [20.0, 40.0])
    np.testing.assert_allclose(ep, [0.5, 1.0])


def test_progress_counts_only_as_far_as_nc_times_dac(road):
    _, route = road
    ego = np.stack([drive(100.0, 0.0, 10.0)] * 3)
    ep, _ = ego_progress(ego, route, reference_progress=20.0, multiplier=np.array([1.0, 0.5, 0.0]))
    np.testing.assert_allclose(ep, [1.0, 1.0, 0.0])  # 40 m, 20 m masked and 0 m against max(20, own)


# ----------------------------------------------------------------- C
def test_hard_braking_is_uncomfortable_and_cruising_is_comfortable():
    braking = drive(100.0, 0.0, 30.0, accel=-6.0)
    cruising = drive(100.0, 0.0, 20.0)
    np.testing.assert_array_equal(comfort(np.stack([braking, cruising])), [0.0, 1.0])


def test_hard_cornering_is_uncomfortable():
    def turning(yaw_rate: float) -> np.ndarray:
        states = drive(100.0, 0.0, 20.0)
        states[:, 2] = yaw_rate * np.arange(STATES) * DT  # only speed and heading enter C
        return states

    # 20 m/s at 0.3 rad/s is 6 m/s^2 sideways (bound 4.89); 0.1 rad/s is 2 m/s^2
    np.testing.assert_array_equal(comfort(np.stack([turning(0.3), turning(0.1)])), [0.0, 1.0])


@pytest.mark.parametrize("states", [2, 3, 6, 41])
def test_comfort_works_for_short_segments(states):
    cruising = drive(100.0, 0.0, 20.0, states=states)
    braking = drive(100.0, 0.0, 30.0, accel=-6.0, states=states)
    np.testing.assert_array_equal(comfort(np.stack([cruising, braking])), [1.0, 0.0])



@pytest.mark.parametrize("states", [5, 15, 16, 41])
def test_the_comfort_derivative_is_scipys_savitzky_golay_filter(states):
    """C's derivatives come from a cached matrix (the filter is linear); they must be scipy's filter, its fitted
    edges included, on any leading shape."""
    from scipy.signal import savgol_filter

    config = PDMConfig()
    values = np.random.default_rng(states).normal(scale=10.0, size=(2, 3, states))
    window = min(config.savgol_window, states if states % 2 else states - 1)
    expected = savgol_filter(values, window, config.savgol_polyorder, deriv=1, delta=DT, axis=-1)
    np.testing.assert_allclose(_time_derivative(values, config), expected, rtol=0, atol=1e-9)


# ----------------------------------------------------------------- TTC
def parked_car_ahead(center_x: float, states: int) -> AgentTracks:
    return tracks(drive(center_x, 0.0, 0.0, states=states))


def test_closing_on_stopped_car_within_look_ahead_fails_ttc(road):
    road_map, _ = road
    ego = drive(50.0, 0.0, 15.0)[None]  # front bumper ends at x = 112.5
    # rear at 115.5: 3 m left at the end, less than 0.9 s x 15 m/s; agent futures
    # run 0.9 s past the ego's horizon, as NAVSIM's 5 s observation does
    agents = parked_car_ahead(118.0, STATES + 9)
    assert no_at_fault_collisions(ego, agents, road_map)[0] == 1.0
    assert time_to_collision_within_bound(ego, agents, road_map)[0] == 0.0


def test_stopped_car_far_ahead_passes_ttc(road):
    road_map, _ = road
    ego = drive(50.0, 0.0, 15.0)[None]
    assert time_to_collision_within_bound(ego, parked_car_ahead(200.0, STATES + 9), road_map)[0] == 1.0


def test_ttc_look_ahead_ends_with_the_agent_futures(road):
    road_map, _ = road
    ego = drive(50.0, 0.0, 15.0)[None]
    # the same close car, but agent states stop with the ego's: from the last
    # states the look-ahead has nothing to look at, and earlier ones fall short
    assert time_to_collision_within_bound(ego, parked_car_ahead(118.0, STATES), road_map)[0] == 1.0


def test_look_ahead_hit_off_to_the_side_fails_ttc_only_in_a_junction():
    network = RoadNetwork()
    network.add_lane("a", "b", StraightLane([0.0, 0.0], [200.0, 0.0], width=4.0))
    network.add_lane("c", "d", StraightLane([100.0, -100.0], [100.0, 100.0], width=4.0))  # crosses at x = 100
    road_map = RoadMap(network)

    def side_hit_at(x: float) -> float:
        ego = drive(x, 0.0, 10.0)[None]
        # a stopped car across the ego's path, 27 deg off its heading: clear of
        # the ego's box at the first state, inside the 0.3 s look-ahead
        crossing_car = np.tile([x + 5.5, 2.8, np.pi / 2, 0.0], (STATES + 9, 1))
        return time_to_collision_within_bound(ego, tracks(crossing_car), road_map)[0]

    assert side_hit_at(100.0) == 0.0
    assert side_hit_at(150.0) == 1.0


def test_agent_dropped_from_ttc_after_its_first_harmless_hit(road):
    road_map, _ = road
    ego = drive(100.0, 0.0, 10.0)[None]
    # a faster car cuts in from behind on the left: its first look-ahead hit is
    # 26 deg off the ego's heading (not ahead, ego in one lane), later ones are
    # within 20 deg; NAVSIM ignores a track after a harmless hit, so TTC stays 1
    cutting_in = tracks(drive(92.0, 4.0, 12.0, lateral_speed=-1.0, states=STATES + 9))
    assert collision_report(ego, cutting_in, road_map).nc[0] == 1.0
    assert time_to_collision_within_bound(ego, cutting_in, road_map)[0] == 1.0


# ----------------------------------------------------------------- PDMS
def test_clean_drive_matching_reference_scores_one(road):
    road_map, route = road
    ego = drive(50.0, 0.0, 20.0)[None]
    _, own = ego_progress(ego, route)
    result = pdm_score(ego, AgentTracks.empty(STATES), road_map, route, reference_progress=float(own[0]))
    assert result.score[0] == pytest.approx(1.0)
    assert result.progress[0] == pytest.approx(80.0)


def test_failing_only_comfort_scores_ten_twelfths(road):
    road_map, route = road
    ego = drive(50.0, 0.0, 30.0, accel=-6.0)[None]  # 72 m, braking harder than 4.05 m/s^2
    _, own = ego_progress(ego, route)
    result = pdm_score(ego, AgentTracks.empty(STATES), road_map, route, reference_progress=float(own[0]))
    assert (result.nc[0], result.dac[0], result.ttc[0], result.comfort[0]) == (1.0, 1.0, 1.0, 0.0)
    assert result.ep[0] == pytest.approx(1.0)
    assert result.score[0] == pytest.approx(10.0 / 12.0)


def test_comfort_states_judge_comfort_in_place_of_the_scored_states(road):
    road_map, route = road
    cruising = drive(50.0, 0.0, 20.0, states=6)[None]  # a 0.5 s segment, comfortable on its own
    braking_history = drive(20.0, 0.0, 30.0, accel=-6.0)[None]  # the window it ends: braking harder than 4.05 m/s^2
    alone = pdm_score(cruising, AgentTracks.empty(6), road_map, route)
    judged = pdm_score(cruising, AgentTracks.empty(6), road_map, route, comfort_states=braking_history)
    assert (alone.comfort[0], judged.comfort[0]) == (1.0, 0.0)
    for name in ("nc", "dac", "ep", "ttc", "progress"):
        np.testing.assert_array_equal(getattr(judged, name), getattr(alone, name), err_msg=name)
    assert judged.score[0] == combine(alone.nc[0], alone.dac[0], alone.ep[0], alone.ttc[0], 0.0)
    assert judged.score[0] < alone.score[0]


def test_one_weighting_serves_the_scorer_and_the_step_score_bit_for_bit(road):
    """``combine`` is pdm_score's PDMS and the env's step PDMS; the env computed it as NC x DAC x (weighted sum)
    / 12 in that order, pdm_score as (NC x DAC) x (weighted sum / 12): the bits must not depend on the order."""
    rng = np.random.default_rng(0)
    nc, dac, ttc, c = np.meshgrid([0.0, 0.5, 1.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0], indexing="ij")
    nc, dac, ttc, c = (np.repeat(x.reshape(-1), 50) for x in (nc, dac, ttc, c))
    ep = np.concatenate([[0.0, 1.0], rng.random(len(nc) - 2)])
    combined = combine(nc, dac, ep, ttc, c)
    assert np.array_equal(combined, nc * dac * (5.0 * ep + 5.0 * ttc + 2.0 * c) / 12.0)
    scalars = [combine(*map(float, values)) for values in zip(nc, dac, ep, ttc, c)]
    assert all(isinstance(x, float) for x in scalars) and np.array_equal(scalars, combined)
    custom = PDMConfig(weight_progress=2.0, weight_ttc=1.0, weight_comfort=1.0)
    assert combine(1.0, 1.0, 0.5, 1.0, 0.0, custom) == pytest.approx(0.5)
    road_map, route = road
    ego = np.stack([drive(50.0, 0.0, 20.0), drive(50.0, 0.0, 30.0, accel=-6.0), drive(50.0, 0.0, 5.0)])
    result = pdm_score(ego, AgentTracks.empty(STATES), road_map, route, reference_progress=60.0)
    assert np.array_equal(result.score, result.nc * result.dac * (5 * result.ep + 5 * result.ttc + 2 * result.comfort)
                          / 12)


def test_scene_without_agents_has_no_collision_and_passes_ttc(road):
    road_map, route = road
    result = pdm_score(drive(50.0, 0.0, 20.0)[None], AgentTracks.empty(STATES), road_map, route)
    assert (result.nc[0], result.ttc[0], result.collisions.any_collision[0]) == (1.0, 1.0, False)


def test_at_fault_collision_zeroes_score_and_masks_progress(road):
    road_map, route = road
    ego = np.stack([drive(100.0, 0.0, 20.0), drive(100.0, 4.0, 20.0)])  # lane 0 hits the parked car
    agents = tracks(drive(150.0, 0.0, 0.0))
    result = pdm_score(ego, agents, road_map, route)
    np.testing.assert_array_equal(result.nc, [0.0, 1.0])
    np.testing.assert_array_equal(result.score[0], 0.0)
    np.testing.assert_allclose(result.ep, [0.0, 1.0])
    np.testing.assert_array_equal(result.collisions.at_fault, [True, False])


# ----------------------------------------------------------------- input errors
def test_wrong_ego_shape_is_refused(road):
    road_map, route = road
    with pytest.raises(ValueError, match=r"ego states must have shape \(P, T\+1, 4\).*got \(41, 4\)"):
        pdm_score(drive(100.0, 0.0, 10.0), AgentTracks.empty(STATES), road_map, route)


def test_nan_in_ego_is_refused(road):
    road_map, route = road
    ego = np.stack([drive(100.0, 0.0, 10.0)] * 2)
    ego[1, 5, 0] = np.nan
    with pytest.raises(ValueError, match=r"non-finite values .* in proposals \[1\]"):
        pdm_score(ego, AgentTracks.empty(STATES), road_map, route)


def test_mismatched_agent_arrays_are_refused():
    with pytest.raises(ValueError, match=r"AgentTracks.heading must have shape \(41, 2\)"):
        AgentTracks(
            xy=np.zeros((STATES, 2, 2)),
            heading=np.zeros((STATES, 3)),
            speed=np.zeros((STATES, 2)),
            length=np.full(2, 5.0),
            width=np.full(2, 2.0),
            valid=np.ones((STATES, 2), dtype=bool),
            static=np.zeros(2, dtype=bool),
        )


def test_agent_tracks_shorter_than_ego_are_refused(road):
    road_map, _ = road
    with pytest.raises(ValueError, match="agent tracks cover 6 states but the ego trajectory has 41"):
        no_at_fault_collisions(drive(100.0, 0.0, 10.0)[None], AgentTracks.empty(6), road_map)
