"""RoadMap rasters, Route projection and route lanes on highway-env road networks.

The straight network: two 4 m lanes along x from 0 to 200 m, centred at y = 0
(lane 0) and y = 4 (lane 1) in highway-env's world frame; a continuous edge
line at y = -2 and y = 6 and a striped line at y = 2 (lane 1's left side).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.controller import ControlledVehicle

import envs  # noqa: F401  (registers the scenarios)
from envs.road_map import STRIPE_LENGTH, STRIPE_PERIOD, RoadMap, Route, lane_path, lanes_to


@pytest.fixture(scope="module")
def straight():
    network = RoadNetwork.straight_road_network(lanes=2, length=200.0)
    return network, RoadMap(network)


def points(x, y) -> np.ndarray:
    x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    return np.stack([x, y], axis=-1)


def test_drivable_on_lanes_not_beyond_the_shoulder(straight):
    _, road_map = straight
    xs = np.arange(1.0, 199.0, 7.3)
    for y in (0.0, 4.0, -1.9, 5.9, 2.0):
        assert road_map.is_drivable(points(xs, y)).all(), f"y={y} should be drivable"
    # the 0.4 m shoulder: a box corner may stick out a little
    assert road_map.is_drivable(points(xs, -2.2)).all()
    assert road_map.is_drivable(points(xs, 6.2)).all()
    for y in (-3.0, 7.0, -10.0, 20.0):
        assert not road_map.is_drivable(points(xs, y)).any(), f"y={y} is off the road"
    # before the start / past the end of the road, and outside the raster altogether
    assert not road_map.is_drivable(points([-5.0, 205.0, -1e4, 1e4], [0.0, 0.0, 0.0, 0.0])).any()
    assert road_map.is_drivable(points(xs, 0.0)).dtype == bool


def test_lane_at(straight):
    network, road_map = straight
    assert road_map.lane_indices == [("0", "1", 0), ("0", "1", 1)]
    xs = np.arange(1.0, 199.0, 11.0)
    np.testing.assert_array_equal(road_map.lane_at(points(xs, 0.0)), 0)
    np.testing.assert_array_equal(road_map.lane_at(points(xs, 1.5)), 0)
    np.testing.assert_array_equal(road_map.lane_at(points(xs, 4.0)), 1)
    np.testing.assert_array_equal(road_map.lane_at(points(xs, 2.5)), 1)
    np.testing.assert_array_equal(road_map.lane_at(points(xs, -5.0)), -1)
    np.testing.assert_array_equal(road_map.lane_at(points([1e4], [0.0])), -1)
    assert road_map.lanes[1] is network.get_lane(("0", "1", 1))
    # no junction on a straight road
    assert not road_map.in_junction(points(np.arange(0.0, 200.0, 0.5)[:, None], np.array([0.0, 2.0, 4.0]))).any()


def test_striped_marking_between_lanes(straight):
    _, road_map = straight
    k = np.arange(40)  # stripes along the road
    on = k * STRIPE_PERIOD + 0.5 * STRIPE_LENGTH  # middle of each stripe
    off = k * STRIPE_PERIOD + 0.5 * (STRIPE_LENGTH + STRIPE_PERIOD)  # middle of each gap
    y = 2.05
    assert road_map.marking_at(points(on, y)).all()
    assert not road_map.marking_at(points(off, y)).any()
    # no marking in the lane centres
    assert not road_map.marking_at(points(np.arange(1.0, 199.0, 0.7), 0.0)).any()
    assert not road_map.marking_at(points(np.arange(1.0, 199.0, 0.7), 4.0)).any()
    # continuous edge lines, with no gaps
    assert road_map.marking_at(points(np.arange(0.5, 199.5, 0.7), -2.0)).all()
    assert road_map.marking_at(points(np.arange(0.5, 199.5, 0.7), 6.0)).all()
    # dilation widens a marking: 0.6 m from the stripe's centre is outside it, but within 2 cells of it
    assert not road_map.marking_at(points(on, 2.6)).any()
    assert road_map.marking_at(points(on, 2.6), dilation_cells=3).all()


def test_route_project_on_a_lane(straight):
    network, _ = straight
    route = Route.through_lanes(network, [("0", "1", 0)], start_s=10.0, length=150.0)
    assert route.length == pytest.approx(150.0)
    s, d = route.project(np.array([[50.0, 3.0], [10.0, 0.0], [123.4, -1.5], [5.0, 0.0], [170.0, 0.0]]))
    np.testing.assert_allclose(s, [40.0, 0.0, 113.4, 0.0, 150.0], atol=1e-9)
    np.testing.assert_allclose(d, [3.0, 0.0, 1.5, 5.0, 10.0], atol=1e-9)
    xy, heading = route.pose_at(np.array([0.0, 75.0, 1e3]))
    np.testing.assert_allclose(xy, [[10.0, 0.0], [85.0, 0.0], [160.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(heading, 0.0, atol=1e-12)
    assert route.speed_limit_at(30.0) == pytest.approx(network.get_lane(("0", "1", 0)).speed_limit)
    with pytest.raises(ValueError, match="route_length"):
        Route.through_lanes(network, [("0", "1", 0)], start_s=10.0, length=500.0)


def test_route_project_polyline_and_window():
    # an L: 10 m along x, then 10 m along y
    route = Route(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), np.full(3, 20.0))
    s, d = route.project(np.array([[12.0, 5.0], [5.0, -1.0], [11.0, -1.0]]))
    np.testing.assert_allclose(s, [15.0, 5.0, 10.0], atol=1e-12)
    np.testing.assert_allclose(d, [2.0, 1.0, np.sqrt(2.0)], atol=1e-12)
    # shapes are kept
    s, d = route.project(np.zeros((2, 3, 2)))
    assert s.shape == d.shape == (2, 3)
    # a U-turn: a point near both legs goes to the leg inside the search window
    u = Route(np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 4.0], [0.0, 4.0]]), np.full(4, 20.0))
    s, d = u.project(np.array([50.0, 1.0]))
    assert (float(s), float(d)) == pytest.approx((50.0, 1.0))
    s, d = u.project(np.array([50.0, 1.0]), near_s=170.0)
    assert (float(s), float(d)) == pytest.approx((154.0, 3.0))
    assert route.heading_change(5.0, 10.0) == pytest.approx(np.pi / 2)  # clockwise-positive: +y is a right turn
    assert u.heading_change(50.0, 60.0) == pytest.approx(-np.pi)  # a U-turn, wrapped to [-pi, pi)



def every_segment_projection(route: Route, xy: np.ndarray, near_s=None, window=(-30.0, 200.0)):
    """Route.project by measuring every segment: the first nearest foot."""
    rel = xy[:, None, :] - route.xy[None, :-1]
    t = np.clip(np.einsum("nsk,sk->ns", rel, route.seg_dir), 0.0, route.seg_len)
    dist = np.linalg.norm(xy[:, None, :] - (route.xy[None, :-1] + t[..., None] * route.seg_dir), axis=-1)
    if near_s is not None:
        dist[:, (route.s[1:] < near_s + window[0]) | (route.s[:-1] > near_s + window[1])] = np.inf
    k = dist.argmin(axis=1)
    n = np.arange(len(xy))
    return route.s[k] + t[n, k], dist[n, k]


def test_route_project_on_long_curved_routes_is_the_nearest_of_every_segment():
    # a roundabout's loop of 1 m chords twice round (a route that passes itself) and a 2 km straight one far from
    # the origin; points on the centreline, beside it and far from it
    angle = np.arange(0.0, 4 * np.pi, 1.0 / 30.0)
    loop = Route(np.stack([1000.0 + 30.0 * np.cos(angle), -500.0 + 30.0 * np.sin(angle)], axis=1),
                 np.full(len(angle), 10.0))
    line = Route(np.stack([np.linspace(-3000.0, -1000.0, 2001), np.full(2001, 40.0)], axis=1), np.full(2001, 30.0))
    rng = np.random.default_rng(0)
    for route in (loop, line):
        on = route.xy[rng.integers(len(route.xy), size=200)]
        xy = np.concatenate([on, on + rng.normal(scale=3.0, size=on.shape), on + rng.normal(scale=60.0, size=on.shape)])
        for near_s in (None, 150.0, route.length - 50.0):
            s, d = route.project(xy, near_s=near_s)
            expected_s, expected_d = every_segment_projection(route, xy, near_s)
            np.testing.assert_array_equal(s, expected_s)
            np.testing.assert_array_equal(d, expected_d)
    # the window keeps the first lap's points on the second lap, one lap (60 pi m) on
    lap = loop.project(loop.xy[:50], near_s=loop.length / 2 + 25.0)[0] - loop.s[:50]
    assert len(loop.seg_len) > 300 and np.abs(lap - 60.0 * np.pi).max() < 0.05

def test_lane_path_follows_and_reports_running_out(straight):
    network, _ = straight
    xy, heading, ran_out = lane_path(network, ("0", "1", 1), start_s=20.0, length=50.0)
    assert not ran_out
    np.testing.assert_allclose(xy[:, 1], 4.0)
    assert xy[0, 0] == pytest.approx(20.0)
    assert xy[-1, 0] >= 69.0
    np.testing.assert_allclose(heading, 0.0)
    xy, _, ran_out = lane_path(network, ("0", "1", 0), start_s=150.0, length=100.0)
    assert ran_out
    assert xy[-1, 0] == pytest.approx(200.0)


@pytest.fixture(scope="module")
def roundabout():
    env = gym.make("veteranad/roundabout-v0")
    env.reset(seed=0)
    yield env.unwrapped
    env.close()


@pytest.mark.parametrize("exit_node", ["exr", "nxr", "wxr"])
def test_lanes_to_on_the_roundabout(roundabout, exit_node):
    network = roundabout.road.network
    start = ("ser", "ses", 0)
    lanes = lanes_to(network, start, exit_node)
    assert lanes[0] == start
    assert lanes[-1][1] == exit_node
    for a, b in zip(lanes[:-1], lanes[1:]):
        assert a[1] == b[0], f"{a} does not lead into {b}"
        assert b[1] in network.graph[b[0]] and b[2] < len(network.graph[b[0]][b[1]])
        end = network.get_lane(a).position(network.get_lane(a).length, 0.0)
        start_b = network.get_lane(b).position(0.0, 0.0)
        assert np.linalg.norm(end - start_b) < 6.0  # highway-env leaves ~5.6 m jumps at the ring's entries/exits
    assert [l[0] for l in lanes] + [exit_node] == [start[0]] + network.shortest_path(start[1], exit_node)

    # the same lanes highway-env's own ControlledVehicle follows along that route
    road = Road(network=network, np_random=np.random.RandomState(0))
    vehicle = ControlledVehicle.make_on_lane(road, start, 100.0, speed=8.0)
    vehicle.target_speed = 8.0
    road.vehicles.append(vehicle)
    vehicle.plan_route_to(exit_node)
    followed = [vehicle.target_lane_index]
    for _ in range(600):
        vehicle.act()
        vehicle.step(0.1)
        if vehicle.target_lane_index != followed[-1]:
            followed.append(vehicle.target_lane_index)
        if vehicle.lane_index[1] == exit_node:
            break
    assert followed == lanes

    # the route centreline through those lanes is drivable all along, jumps included
    route = Route.through_lanes(network, lanes, start_s=100.0)
    xy, _ = route.pose_at(np.arange(0.0, route.length, 0.5))
    assert roundabout.road_map.is_drivable(xy).all()


def test_lanes_to_errors_and_trivial_cases(roundabout):
    network = roundabout.road.network
    assert lanes_to(network, ("ser", "ses", 0), None) == [("ser", "ses", 0)]
    assert lanes_to(network, ("ser", "ses", 0), "ses") == [("ser", "ses", 0)]
    with pytest.raises(ValueError, match="no road leads"):
        lanes_to(network, ("exs", "exr", 0), "ser")


def test_scenario_route_ends_at_a_configured_exit(roundabout):
    assert roundabout.route_lanes[-1][1] in roundabout.config["exits"]
    assert roundabout.route_lanes[0] == roundabout.vehicle.lane_index
