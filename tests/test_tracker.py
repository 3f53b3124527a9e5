"""Tracker (pure pursuit + speed control on highway-env's bicycle) on feasible plans.

Plans are built analytically in highway-env's world frame, from a car at the
origin heading along +x with the plan's initial speed, so the tracked states
can be compared pose by pose with the plan at 0.5 .. 4.0 s.
"""

from __future__ import annotations

import numpy as np
import pytest
from highway_env.road.road import Road, RoadNetwork

from envs.driving_env import PlanFollowingVehicle
from envs.tracker import PLAN_DT, PLAN_STEPS, Reference, TrackerConfig, bicycle_step, rollout

CONFIG = TrackerConfig()
STEPS = int(round(PLAN_STEPS * PLAN_DT / CONFIG.dt))  # 40 simulation steps = 4 s
PER_POSE = int(round(PLAN_DT / CONFIG.dt))  # 5 simulation steps between planned poses
PLAN_TIMES = np.arange(1, PLAN_STEPS + 1) * PLAN_DT
TOLERANCE = 0.5  # [m]


def lane_change(speed: float = 25.0, offset: float = 4.0, duration: float = 4.0, t: np.ndarray = PLAN_TIMES):
    """Quintic (minimum-jerk) lateral shift at constant forward speed; zero lateral speed/accel at both ends."""
    u = np.clip(t / duration, 0.0, 1.0)
    y = offset * (10 * u**3 - 15 * u**4 + 6 * u**5)
    return np.stack([speed * t, y], axis=-1)


def braking(speed: float = 15.0, decel: float = 4.0, t: np.ndarray = PLAN_TIMES):
    stop = speed / decel
    tt = np.minimum(t, stop)
    return np.stack([speed * tt - 0.5 * decel * tt**2, np.zeros_like(t)], axis=-1)


def arc(radius: float = 22.0, speed: float = 8.0, sign: float = 1.0, t: np.ndarray = PLAN_TIMES):
    """Circle through the origin tangent to +x; sign +1 turns towards +y (right in highway-env's world)."""
    phi = speed / radius * t
    return np.stack([radius * np.sin(phi), sign * radius * (1 - np.cos(phi))], axis=-1)


def start_state(speed: float) -> np.ndarray:
    return np.array([[0.0, 0.0, 0.0, speed]])


CASES = {
    "lane change 25 m/s": (25.0, lane_change()),
    "lane change to the other side": (25.0, lane_change(offset=-4.0)),
    "braking to a stop 15 m/s at 4 m/s^2": (15.0, braking()),
    "roundabout arc r=22 m at 8 m/s (right)": (8.0, arc(sign=1.0)),
    "roundabout arc r=22 m at 8 m/s (left)": (8.0, arc(sign=-1.0)),
    "pulling away from standstill at 2 m/s^2": (0.0, np.stack([PLAN_TIMES**2, np.zeros(PLAN_STEPS)], axis=-1)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_feasible_plan_is_tracked_within_half_a_metre(name):
    speed, plan = CASES[name]
    states = rollout(start_state(speed), plan[None], STEPS, CONFIG)
    assert states.shape == (1, STEPS + 1, 4)
    at_poses = states[0, PER_POSE::PER_POSE, :2]  # states at 0.5, 1.0, ..., 4.0 s
    assert at_poses.shape == (PLAN_STEPS, 2)
    errors = np.linalg.norm(at_poses - plan, axis=1)
    assert errors.max() < TOLERANCE, f"{name}: pose errors {np.round(errors, 3)}"
    assert errors[-1] < TOLERANCE


def test_lane_change_ends_aligned_with_the_new_lane():
    states = rollout(start_state(25.0), lane_change()[None], STEPS, CONFIG)
    final = states[0, -1]
    assert abs(final[1] - 4.0) < TOLERANCE
    assert abs(final[2]) < 0.05  # heading back along the road
    assert abs(final[3] - 25.0) < 0.5
    # the path never overshoots the target lane by more than the tolerance
    assert states[0, :, 1].max() < 4.0 + TOLERANCE
    assert states[0, :, 1].min() > -TOLERANCE


def test_braking_stops_without_reversing():
    states = rollout(start_state(15.0), braking()[None], STEPS, CONFIG)
    speed = states[0, :, 3]
    assert (speed >= -1e-9).all(), f"speed went negative: {speed.min()}"
    assert speed[-1] < 0.5
    x = states[0, :, 0]
    assert (np.diff(x) >= -1e-9).all(), "the car backed up"
    assert abs(x[-1] - 15.0**2 / (2 * 4.0)) < TOLERANCE


def test_arc_keeps_its_radius():
    radius = 22.0
    states = rollout(start_state(8.0), arc(radius)[None], STEPS, CONFIG)
    centre = np.array([0.0, radius])
    r = np.linalg.norm(states[0, :, :2] - centre, axis=1)
    assert np.abs(r - radius).max() < TOLERANCE
    # the direction of motion (body heading + slip angle) follows the arc's tangent, which turns
    # clockwise-positive in highway-env's world at speed / radius
    step = np.diff(states[0, :, :2], axis=0)
    motion = np.arctan2(step[:, 1], step[:, 0])
    tangent = 8.0 / radius * np.arange(STEPS) * CONFIG.dt
    assert np.abs(motion - tangent).max() < 0.1
    assert states[0, -1, 2] > 1.2  # the body turned about 75 deg, the right way


def test_reference_passes_through_plan_and_starts_at_the_car():
    state = start_state(25.0)
    plan = lane_change()[None]
    ref = Reference(state, plan)
    np.testing.assert_allclose(ref.position(PLAN_TIMES)[0], plan[0], atol=1e-9)
    np.testing.assert_allclose(ref.position(np.array([0.0]))[0, 0], [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ref.velocity(np.array([0.0]))[0, 0], [25.0, 0.0], atol=1e-9)
    # beyond 4 s the curve continues at its final velocity
    v_end = ref.velocity(np.array([4.0 + 1e-9, 5.0]))[0]
    np.testing.assert_allclose(v_end[0], v_end[1])
    np.testing.assert_allclose(ref.position(np.array([5.0]))[0, 0], plan[0, -1] + v_end[1] * 1.0, atol=1e-9)


def test_rollout_matches_highway_env_vehicle_step():
    """The ego in a real highway-env road, stepped by Vehicle.step, ends where the batched model says."""
    network = RoadNetwork.straight_road_network(lanes=3, length=1000.0)
    road = Road(network=network, np_random=np.random.RandomState(0))
    lane = network.get_lane(("0", "1", 0))
    start = lane.position(100.0, 0.0)
    ego = PlanFollowingVehicle(road, start.copy(), lane.heading_at(100.0), 25.0, TrackerConfig())
    road.vehicles.append(ego)
    plan_world = lane_change(offset=4.0) + start  # towards lane 1 (world +y)
    ego.follow(plan_world, STEPS)
    trajectory = [ego.state]
    for _ in range(STEPS):
        ego.act()
        ego.step(CONFIG.dt)
        trajectory.append(ego.state)
    simulated = np.array(trajectory)
    expected = rollout(np.array([[*start, lane.heading_at(100.0), 25.0]]), plan_world[None], STEPS, CONFIG)[0]
    np.testing.assert_allclose(simulated, expected, atol=1e-6, rtol=0)
    assert ego.lane_index == ("0", "1", 1), "ended in the target lane"
    # once the plan is used up the ego coasts: no steering, no acceleration
    ego.act()
    assert ego.action == {"steering": 0.0, "acceleration": 0.0}


def test_batched_rollout_equals_single_rollouts():
    states = np.array([[0.0, 0.0, 0.0, 25.0], [10.0, -3.0, 0.2, 15.0], [-5.0, 7.0, -0.4, 8.0]])
    plans = []
    for state, plan in zip(states, (lane_change(), braking(), arc(sign=-1.0))):
        c, s = np.cos(state[2]), np.sin(state[2])
        rotation = np.array([[c, -s], [s, c]])
        plans.append(plan @ rotation.T + state[:2])
    plans = np.array(plans)
    batched = rollout(states, plans, STEPS, CONFIG)
    assert batched.shape == (3, STEPS + 1, 4)
    for b in range(3):
        single = rollout(states[b:b + 1], plans[b:b + 1], STEPS, CONFIG)
        np.testing.assert_allclose(batched[b], single[0], atol=1e-12, rtol=0)
    # and the three plans really are different
    assert np.abs(batched[0, -1] - batched[1, -1]).max() > 1.0


def test_standstill_plan_keeps_a_stopped_car_stopped():
    state = np.array([[50.0, 4.0, 0.3, 0.0]])
    plan = np.repeat(state[:, None, :2], PLAN_STEPS, axis=1)
    states = rollout(state, plan, STEPS, CONFIG)
    assert (states[0, :, 3] >= 0.0).all()
    assert np.linalg.norm(states[0, :, :2] - state[0, :2], axis=1).max() < 0.1
    assert np.abs(states[0, :, 2] - 0.3).max() < 1e-6


def test_standstill_plan_stops_a_slowly_rolling_car():
    state = np.array([[0.0, 0.0, 0.0, 1.0]])
    plan = np.zeros((1, PLAN_STEPS, 2))
    states = rollout(state, plan, STEPS, CONFIG)
    assert (states[0, :, 3] >= -1e-12).all()
    assert states[0, -1, 3] < 1e-6
    assert np.linalg.norm(states[0, -1, :2]) < 0.5


def test_bicycle_step_matches_highway_env_formula():
    state = np.array([[1.0, 2.0, 0.1, 10.0]])
    out = bicycle_step(state, np.array([2.0]), np.array([0.2]), CONFIG)
    beta = np.arctan(0.5 * np.tan(0.2))
    expected = [
        1.0 + 10.0 * np.cos(0.1 + beta) * 0.1,
        2.0 + 10.0 * np.sin(0.1 + beta) * 0.1,
        0.1 + 10.0 * np.sin(beta) / 2.5 * 0.1,
        10.0 + 2.0 * 0.1,
    ]
    np.testing.assert_allclose(out[0], expected, atol=1e-12)


def test_rollout_matches_highway_env_above_its_max_speed():
    """Plans may imply up to plan.max_speed = 45 m/s; highway-env's Vehicle clamps at MAX_SPEED = 40 m/s
    (Vehicle.clip_actions), and the batched model must clamp the same way."""
    network = RoadNetwork.straight_road_network(lanes=2, length=2000.0)
    road = Road(network=network, np_random=np.random.RandomState(0))
    ego = PlanFollowingVehicle(road, np.array([10.0, 0.0]), 0.0, 38.0, TrackerConfig())
    road.vehicles.append(ego)
    plan = np.stack([10.0 + 38.0 * PLAN_TIMES + PLAN_TIMES**2, np.zeros(PLAN_STEPS)], axis=-1)  # 38 -> 46 m/s
    ego.follow(plan, STEPS)
    for _ in range(STEPS):
        ego.act()
        ego.step(CONFIG.dt)
    expected = rollout(np.array([[10.0, 0.0, 0.0, 38.0]]), plan[None], STEPS, CONFIG)[0, -1]
    np.testing.assert_allclose(ego.state, expected, atol=1e-6, rtol=0)
