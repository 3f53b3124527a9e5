"""TrajectoryDrivingEnv on the four veteranad/* scenarios: spaces, seeding, plan validation,
frame conversion of observations and labels, and how episodes end.

Constructed scenes start from a highway reset, clear the traffic and place
plain kinematic ``Vehicle``s (constant speed and heading: highway-env's IDM
would brake or steer) at known offsets from the ego.  highway-env's world y
grows to the RIGHT of travel, so "one lane to the left" is world y - 4.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

import envs  # noqa: F401  (registers the scenarios)
from envs.driving_env import EGO_STATUS_FIELDS, PRIVILEGED_STATE_FIELDS, STEP_INFO_FIELDS, InvalidPlanError
from envs.labels import AGENT_FIELDS, BEV_CLASSES
from envs.scenarios import SCENARIOS, env_id, scenario_seeds
from envs.tracker import PLAN_DT, PLAN_STEPS
from policies import make_policy

PLAN_TIMES = np.arange(1, PLAN_STEPS + 1) * PLAN_DT
HIGHWAY_SEED = 1  # the ego starts in lane 1 of 4, so there is a lane on each side


def constant_velocity(speed: float) -> np.ndarray:
    plan = np.zeros((PLAN_STEPS, 3), dtype=np.float32)
    plan[:, 0] = speed * PLAN_TIMES
    return plan


def braking(speed: float, decel: float = 4.0) -> np.ndarray:
    t = np.minimum(PLAN_TIMES, speed / decel)
    plan = np.zeros((PLAN_STEPS, 3), dtype=np.float32)
    plan[:, 0] = speed * t - 0.5 * decel * t**2
    return plan


def assert_obs_equal(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)


@pytest.fixture(scope="module")
def highway():
    env = gym.make(env_id("highway"))
    yield env
    env.close()


def clear_scene(env, seed: int = HIGHWAY_SEED):
    """Reset, then remove all traffic: the ego alone on the highway."""
    env.reset(seed=seed)
    u = env.unwrapped
    u.road.vehicles = [u.vehicle]
    u.road.objects = []
    return u


def place(u, forward: float, left: float, speed: float) -> Vehicle:
    """A kinematic car at an ego-relative offset (world y = ego y - left), heading along the ego."""
    ego = u.vehicle
    c, s = np.cos(ego.heading), np.sin(ego.heading)
    position = ego.position + forward * np.array([c, s]) + left * np.array([s, -c])
    car = Vehicle(u.road, position, ego.heading, speed)
    u.road.vehicles.append(car)
    return car


# --------------------------------------------------------------- scenarios / spaces
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_scenario_makes_resets_and_steps(scenario):
    env = gym.make(env_id(scenario))
    u = env.unwrapped
    obs, info = env.reset(seed=7)
    assert env.observation_space.contains(obs), {k: (v.shape, v.dtype) for k, v in obs.items()}
    for key, space in env.observation_space.spaces.items():
        assert obs[key].shape == space.shape and obs[key].dtype == space.dtype
    assert obs["ego_status"].shape == (len(EGO_STATUS_FIELDS),)
    assert obs["agents"].shape == (u.config["agents_max"], len(AGENT_FIELDS))
    assert obs["ego_status"][0] == pytest.approx(u.config["ego_speed"], abs=1e-5)
    assert obs["ego_status"][3:].sum() == 1.0  # one-hot driving command
    assert set(np.unique(obs["agents"][:, 7])) <= {0.0, 1.0}
    assert env.action_space.shape == (PLAN_STEPS, 3)

    shapes = u.label_shapes()
    assert set(shapes) == {"bev_semantics", "agent_boxes", "depth"}
    assert shapes["bev_semantics"] == ((128, 64), np.uint8)
    assert shapes["depth"] == ((3, 72, 128), np.float16)  # one per camera pixel
    for name, (shape, dtype) in shapes.items():
        assert info[name].shape == shape and info[name].dtype == dtype, name
    assert set(np.unique(info["bev_semantics"])) <= set(range(len(BEV_CLASSES)))
    assert (info["bev_semantics"] == 1).any(), "the ego stands on a road"

    policy = make_policy("constant-velocity")
    policy.reset(u)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(policy.act(obs, u))
        assert env.observation_space.contains(obs)
        assert isinstance(reward, float) and np.isfinite(reward)
        assert isinstance(terminated, bool) and isinstance(truncated, bool)
        for name, dtype in STEP_INFO_FIELDS.items():
            assert info[name].shape == () and info[name].dtype == dtype, name
        for name, (shape, dtype) in shapes.items():
            assert info[name].shape == shape and info[name].dtype == dtype, name
        assert 0.0 <= info["pdms"] <= 1.0 and 0.0 <= info["route_progress"] <= 1.0
        if terminated or truncated:
            break
    env.close()


def test_labels_off():
    env = gym.make(env_id("merge"), config={"compute_labels": False})
    _, info = env.reset(seed=0)
    assert env.unwrapped.label_shapes() == {}
    assert "bev_semantics" not in info and "agent_boxes" not in info
    _, _, _, _, info = env.step(constant_velocity(20.0))
    assert "bev_semantics" not in info and set(STEP_INFO_FIELDS) <= set(info)
    env.close()


def test_unknown_config_key_is_refused():
    with pytest.raises(ValueError, match="duratoin"):
        gym.make(env_id("highway"), config={"duratoin": 5}).reset(seed=0)


# --------------------------------------------------------------------- seeding
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_same_seed_same_episode_different_seed_differs(scenario):
    env = gym.make(env_id(scenario))
    obs_a, info_a = env.reset(seed=11)
    step_a = env.step(constant_velocity(float(obs_a["ego_status"][0])))
    env.reset(seed=12)
    obs_b, info_b = env.reset(seed=11)
    step_b = env.step(constant_velocity(float(obs_b["ego_status"][0])))
    assert_obs_equal(obs_a, obs_b)
    assert_obs_equal(info_a, info_b)
    assert_obs_equal(step_a[0], step_b[0])
    assert step_a[1] == step_b[1]
    obs_c, _ = env.reset(seed=12)
    assert any(not np.array_equal(obs_a[k], obs_c[k]) for k in obs_a), "seeds 11 and 12 gave the same scene"
    env.close()


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_seed_splits_are_disjoint(scenario):
    config = gym.make(env_id(scenario)).unwrapped.config
    ranges = {split: tuple(config["seed_splits"][split]) for split in ("train", "val", "test")}
    for split, (start, stop) in ranges.items():
        assert start < stop
        seeds = scenario_seeds(config, split, 100)
        assert seeds == list(range(start, start + 100))
    names = sorted(ranges)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            (a0, a1), (b0, b1) = ranges[a], ranges[b]
            assert a1 <= b0 or b1 <= a0, f"seed splits {a} {ranges[a]} and {b} {ranges[b]} overlap"
    assert not set(scenario_seeds(config, "train", 1000)) & set(scenario_seeds(config, "test", 1000))
    with pytest.raises(ValueError, match="unknown seed split"):
        scenario_seeds(config, "dev", 1)
    size = ranges["val"][1] - ranges["val"][0]
    with pytest.raises(ValueError, match="requested"):
        scenario_seeds(config, "val", size + 1)


def test_unknown_scenario_name():
    with pytest.raises(ValueError, match="unknown scenario 'parking'"):
        env_id("parking")


# ------------------------------------------------------------------ plan checks
def test_plan_validation_messages(highway):
    highway.reset(seed=0)
    u = highway.unwrapped
    before = (u.vehicle.position.copy(), u.time, u.steps)

    with pytest.raises(InvalidPlanError, match=r"shape \(8, 3\); got shape \(8, 2\)"):
        highway.step(np.zeros((8, 2), dtype=np.float32))
    with pytest.raises(InvalidPlanError, match=r"got shape \(3,\)"):
        highway.step(np.zeros(3))
    nan_plan = constant_velocity(20.0)
    nan_plan[3, 1] = np.nan
    nan_plan[5, 2] = np.inf
    with pytest.raises(InvalidPlanError, match=r"non-finite values at poses \[3, 5\]"):
        highway.step(nan_plan)
    with pytest.raises(InvalidPlanError, match=r"implied speed 60\.0 m/s exceeds plan\.max_speed=45"):
        highway.step(constant_velocity(60.0))
    reversing = constant_velocity(0.0)
    reversing[:, 0] = -5.0
    with pytest.raises(InvalidPlanError, match=r"x -5\.0 m reverses beyond plan\.max_backward=2"):
        highway.step(reversing)
    wide = constant_velocity(20.0)
    wide[:, 1] = np.linspace(10, 70, 8)  # 8 m/s per pose sideways: only the lateral limit is broken
    with pytest.raises(InvalidPlanError, match=r"exceeds plan\.max_lateral=60") as err:
        highway.step(wide)
    assert "plan.invalid=clip" in str(err.value)
    # nothing reached the simulator
    np.testing.assert_array_equal(u.vehicle.position, before[0])
    assert (u.time, u.steps) == before[1:]
    # a feasible plan passes unchanged, as float64
    plan = u.validate_plan(constant_velocity(25.0))
    assert plan.dtype == np.float64
    np.testing.assert_array_equal(plan, constant_velocity(25.0))


def clip_env():
    env = gym.make(env_id("merge"), config={"plan": {"invalid": "clip"}})
    env.reset(seed=0)
    return env


def implied_speed(plan: np.ndarray) -> np.ndarray:
    knots = np.concatenate([np.zeros((1, 2)), plan[:, :2]])
    return np.linalg.norm(np.diff(knots, axis=0), axis=1) / PLAN_DT


def test_clip_returns_a_plan_within_the_limits():
    env = clip_env()
    u = env.unwrapped
    limits = u.config["plan"]
    rng = np.random.default_rng(0)
    for _ in range(200):
        absurd = rng.normal(0.0, 80.0, (PLAN_STEPS, 3)) * rng.uniform(0.1, 3.0)
        plan = u.validate_plan(absurd)
        assert plan.shape == (PLAN_STEPS, 3) and np.isfinite(plan).all()
        assert implied_speed(plan).max() <= limits["max_speed"] + 1e-9
        assert np.abs(plan[:, 1]).max() <= limits["max_lateral"] + 1e-9
        assert plan[:, 0].min() >= -limits["max_backward"] - 1e-9
    # a too-fast straight plan is shortened to the speed limit along the same line
    plan = u.validate_plan(constant_velocity(60.0))
    np.testing.assert_allclose(plan[:, 0], limits["max_speed"] * PLAN_TIMES)
    np.testing.assert_allclose(plan[:, 1:], 0.0)
    # non-finite plans are never clipped
    bad = constant_velocity(10.0)
    bad[0, 0] = np.nan
    with pytest.raises(InvalidPlanError, match="non-finite"):
        u.validate_plan(bad)
    # and the env steps on a clipped plan
    _, reward, *_ = env.step(constant_velocity(100.0))
    assert np.isfinite(reward)
    env.close()


def test_clipped_plan_passes_validation():
    """Regression: a step shortened to exactly max_speed * PLAN_DT used to re-measure a few ulps too fast."""
    env = clip_env()
    u = env.unwrapped
    rng = np.random.default_rng(0)
    clipped = [u.validate_plan(rng.normal(0.0, 80.0, (PLAN_STEPS, 3))) for _ in range(50)]
    u.config["plan"]["invalid"] = "raise"
    for plan in clipped:
        u.validate_plan(plan)  # a clipped plan is within the limits, so it must be accepted as is
    env.close()


# ----------------------------------------------------------- frames in the env
def test_car_ahead_left_in_agents_and_bev(highway):
    u = clear_scene(highway)
    ego = u.vehicle
    assert ego.lane_index[2] == 1 and ego.heading == 0.0
    car = place(u, forward=20.0, left=4.0, speed=ego.speed)  # one lane to the left: world y - 4
    np.testing.assert_allclose(car.position - ego.position, [20.0, -4.0])
    assert car.lane_index[2] == 0

    rows = u.agent_rows(u.config["perception_range"])
    np.testing.assert_allclose(rows[0], [20.0, 4.0, 0.0, 5.0, 2.0, ego.speed, 0.0, 1.0], atol=1e-5)
    assert (rows[1:] == 0).all()

    # through the public step: both drive straight at the same speed, so the offset stays
    obs, _, terminated, truncated, info = highway.step(constant_velocity(ego.speed))
    assert not terminated and not truncated
    row = obs["agents"][0]
    assert row[0] == pytest.approx(20.0, abs=0.05) and row[1] == pytest.approx(4.0, abs=0.05)
    assert row[2] == pytest.approx(0.0, abs=1e-3) and row[7] == 1.0
    assert row[5] == pytest.approx(ego.speed, abs=0.05) and abs(row[6]) < 0.05
    assert obs["agents"][1:, 7].sum() == 0
    np.testing.assert_allclose(info["agent_boxes"], obs["agents"], atol=1e-6)

    bev = info["bev_semantics"]
    cells = u.bev_grid()
    assert bev.shape == cells.shape[:2] == (128, 64)

    def label_at(x, y):
        i, j = np.unravel_index(np.argmin(np.linalg.norm(cells - [x, y], axis=-1)), cells.shape[:2])
        return bev[i, j]

    assert label_at(row[0], row[1]) == 3  # under the placed car
    assert label_at(row[0] + 2.0, row[1] + 0.5) == 3
    assert label_at(row[0], -row[1]) == 1  # the mirrored spot, one lane to the right, is empty road
    assert label_at(0.5, 0.5) == 1  # the ego's own footprint: road (the ego is not an agent row)
    assert label_at(0.5, 30.5) == 0  # 30 m to the left: off the road
    assert label_at(0.5, -30.5) == 0  # 30 m to the right
    assert label_at(10.5, 2.0) == 2 or label_at(12.5, 2.0) == 2  # striped marking between lanes 0 and 1
    # the vehicle cells are those whose centre lies in the car's 5 x 2 m box: 5 x 2 cells at 1 m
    # resolution, 6 x 2 when the box edges fall on cell centres (the box is closed)
    vehicle_cells = cells[bev == 3]
    assert 10 <= len(vehicle_cells) <= 12
    assert (np.abs(vehicle_cells[:, 0] - row[0]) <= 2.5 + 1e-3).all()
    assert (np.abs(vehicle_cells[:, 1] - row[1]) <= 1.0 + 1e-3).all()


def test_bev_labels_cover_the_whole_grid(highway):
    """Regression: labels used to drop objects beyond perception_range (80 m) though the grid reaches 96 m."""
    u = clear_scene(highway)
    place(u, forward=90.0, left=0.0, speed=u.vehicle.speed)  # inside the grid (x up to 96 m), keeps its gap
    *_, labels = highway.step(constant_velocity(u.vehicle.speed))
    cells = u.bev_grid()
    i, j = np.unravel_index(np.argmin(np.linalg.norm(cells - [90.0, 0.0], axis=-1)), cells.shape[:2])
    assert labels["agent_boxes"][:, 7].sum() == 1
    assert labels["bev_semantics"][i, j] == 3


def test_left_plan_moves_the_ego_to_the_left_lane(highway):
    u = clear_scene(highway)
    ego = u.vehicle
    y0, speed = ego.position[1], ego.speed
    plan = constant_velocity(speed)
    u_ = PLAN_TIMES / 4.0
    plan[:, 1] = 4.0 * (10 * u_**3 - 15 * u_**4 + 6 * u_**5)  # ego-frame +y: left
    obs, *_ = highway.step(plan)
    assert ego.position[1] < y0  # world y shrinks to the left
    assert ego.heading < 0.0  # world headings are clockwise
    assert obs["ego_status"][2] > 0.0  # ego-frame yaw rate is counter-clockwise
    for _ in range(7):  # keep re-planning towards the left lane's centre
        offset = 4.0 - (y0 - ego.position[1])
        plan[:, 1] = offset * (10 * u_**3 - 15 * u_**4 + 6 * u_**5)
        highway.step(plan)
    assert ego.lane_index[2] == 0
    assert ego.position[1] == pytest.approx(y0 - 4.0, abs=0.5)


def test_ego_status_and_command(highway):
    obs, _ = highway.reset(seed=0)
    u = highway.unwrapped
    np.testing.assert_allclose(obs["ego_status"], [u.vehicle.speed, 0.0, 0.0, 0.0, 1.0, 0.0], atol=1e-5)
    obs, *_ = highway.step(braking(float(u.vehicle.speed), 2.0))
    assert obs["ego_status"][1] == pytest.approx(-2.0, abs=0.5)  # the last sim step's acceleration
    assert obs["ego_status"][0] == pytest.approx(u.vehicle.speed, abs=1e-5)


def intersection_with(destination: str):
    env = gym.make(env_id("intersection"))
    for seed in range(50):
        env.reset(seed=seed)
        if env.unwrapped.route_lanes[-1][1] == destination:
            return env
    raise AssertionError(f"no seed below 50 routes to {destination}")


def test_privileged_state_is_the_route_ahead_time_left_and_the_last_scores():
    env = gym.make(env_id("highway"), config={"privileged_state": True, "cameras": None})
    u = clear_scene(env)
    assert "privileged_state" not in gym.make(env_id("highway"), config={"cameras": None}).observation_space.spaces
    state = dict(zip(PRIVILEGED_STATE_FIELDS, u._observe()["privileged_state"]))
    # after reset: nothing driven, the whole time left, no infraction yet; the straight route lies ahead along x
    assert state["route_progress"] == 0.0 and state["time_left"] == u.config["duration"]
    assert state["speed_limit"] == u.config["speed_limit"]
    assert state["last_ep"] == state["last_ttc"] == state["last_comfort"] == 1.0
    for d in (10, 20, 40):
        assert state[f"route_x_{d}m"] == pytest.approx(d, abs=0.05)
        assert state[f"route_y_{d}m"] == pytest.approx(0.0, abs=0.05) and state[f"route_heading_{d}m"] == 0.0
    # one plan one lane to the left: the route (the start lane) is now to the ego's right
    plan = constant_velocity(u.vehicle.speed)
    plan[:, 1] = np.minimum(PLAN_TIMES / 2.0, 1.0) * 4.0
    for _ in range(4):
        obs, _, _, _, info = env.step(plan)
    state = dict(zip(PRIVILEGED_STATE_FIELDS, obs["privileged_state"]))
    assert env.observation_space.contains(obs)
    assert state["time_left"] == pytest.approx(u.config["duration"] - 4 * PLAN_DT)
    assert state["route_progress"] == pytest.approx(info["route_progress"])
    assert (state["last_ep"], state["last_ttc"], state["last_comfort"]) == (info["ep"], info["ttc"], info["comfort"])
    assert state["route_y_0m"] < -1.0 and state["route_y_40m"] < -1.0
    env.close()


@pytest.mark.parametrize("destination, turn", [("o1", 0), ("o3", 2)])
def test_intersection_turn_command_matches_geometry(destination, turn):
    env = intersection_with(destination)
    u = env.unwrapped
    ego = u.vehicle
    end_xy = u.route.xy[-1]
    # the turn's side from the geometry: ego-frame y of the route's end (+ left)
    (end_local,), _ = envs.frames.world_to_ego(end_xy[None], None, ego.position, ego.heading)
    assert (end_local[1] > 0) == (turn == 0)
    commands = set()
    for s in np.arange(0.0, u.route.length, 2.0):
        u.route_s = s
        commands.add(u.driving_command())
    assert commands == {1, turn}, f"route to {destination}: commands {commands}"
    env.close()


# --------------------------------------------------------------- episode ends
def test_time_limit_truncates():
    env = gym.make(env_id("highway"), config={"duration": 2})
    u = clear_scene(env)
    steps = 0
    while True:
        _, reward, terminated, truncated, info = env.step(constant_velocity(u.vehicle.speed))
        steps += 1
        if terminated or truncated:
            break
        assert steps < 10
    assert steps == 4  # 2 s of 0.5 s plans
    assert truncated is True and terminated is False
    assert not info["collision"] and not info["route_completed"]
    assert u.time == pytest.approx(2.0)
    env.close()


def test_route_completion_truncates():
    env = gym.make(env_id("highway"), config={"route_length": 30})
    u = clear_scene(env)
    steps = 0
    for steps in range(1, 10):
        _, _, terminated, truncated, info = env.step(constant_velocity(u.vehicle.speed))
        if terminated or truncated:
            break
    assert truncated is True and terminated is False
    assert bool(info["route_completed"]) and info["route_progress"] == pytest.approx(1.0, abs=0.05)
    assert steps == 3  # 25 m/s: 12.5 m per plan, 29 m needed
    env.close()


@pytest.mark.parametrize("penalty", [0.0, 1.0])
def test_driving_into_a_stopped_car_terminates_at_fault(penalty):
    env = gym.make(env_id("highway"), config={"reward": {"terminal_penalty": penalty}})
    u = clear_scene(env)
    place(u, forward=15.0, left=0.0, speed=0.0)
    _, reward, terminated, truncated, info = env.step(constant_velocity(u.vehicle.speed))
    assert terminated is True and truncated is False
    assert bool(info["collision"]) and bool(info["at_fault_collision"])
    assert not info["static_collision"]  # a vehicle, not a static object
    assert info["nc"] == 0.0 and info["pdms"] == 0.0
    assert reward == pytest.approx(-penalty)  # NC = 0 zeroes the PDMS reward; the penalty is on top
    assert u.vehicle.crashed
    assert u.steps == 4  # 10 m gap at 25 m/s: contact in the 4th sim step, the segment stops there
    env.close()


def test_hit_from_behind_is_not_at_fault():
    env = gym.make(env_id("highway"), config={"reward": {"terminal_penalty": 1.0}})
    u = clear_scene(env)
    speed = u.vehicle.speed
    place(u, forward=-8.0, left=0.0, speed=speed + 15.0)  # kinematic: it will not brake
    _, reward, terminated, truncated, info = env.step(braking(speed))
    assert bool(info["collision"]) and not info["at_fault_collision"]
    assert info["nc"] == 1.0
    assert terminated is True and truncated is False  # highway-env disables a crashed ego
    assert reward >= 0.0  # no terminal penalty for a collision the ego did not cause
    assert info["pdms"] > 0.0
    env.close()


def test_leaving_the_road_terminates():
    env = gym.make(env_id("highway"), config={"reward": {"terminal_penalty": 1.0}})
    u = clear_scene(env)
    plan = constant_velocity(u.vehicle.speed)
    plan[:, 1] = -np.minimum(PLAN_TIMES, 1.0) * 30.0  # hard right, off the 4-lane road
    for _ in range(6):
        _, reward, terminated, truncated, info = env.step(plan)
        if terminated or truncated:
            break
    assert terminated is True and truncated is False
    assert bool(info["off_road"]) and info["dac"] == 0.0 and not info["collision"]
    assert reward == pytest.approx(-1.0)
    env.close()


def lane_change_left(env, steps: int = 8):
    """Re-plan toward the centre of the lane left of the start lane for ``steps`` plans or until the episode ends;
    the (deviation, reward, terminated, info) of each step."""
    u = env.unwrapped
    ego = u.vehicle
    y0 = ego.position[1]
    plan = constant_velocity(ego.speed)
    blend = PLAN_TIMES / 4.0
    out = []
    for _ in range(steps):
        offset = 4.0 - (y0 - ego.position[1])
        plan[:, 1] = offset * (10 * blend**3 - 15 * blend**4 + 6 * blend**5)
        _, reward, terminated, truncated, info = env.step(plan)
        out.append((u.deviation(), reward, terminated, info))
        if terminated or truncated:
            break
    return out


def test_a_lane_change_is_no_lane_departure_on_the_highway():
    env = gym.make(env_id("highway"), config={"lane_departure": {"terminate": True}})
    clear_scene(env)
    steps = lane_change_left(env)
    assert len(steps) == 8 and env.unwrapped.vehicle.lane_index[2] == 0  # it changed lanes, and drove on
    assert not any(terminated or info["lane_departure"] for _, _, terminated, info in steps)
    # the nearest lane's centreline: the offset grows to at most half a lane, then shrinks in the new lane
    distances = [distance for (distance, _), *_ in steps]
    assert 1.0 < max(distances) <= 2.0 + 1e-6 and distances[-1] < 0.5
    env.close()


@pytest.mark.parametrize("limits, departs_by", [({"reference": "route", "max_distance": 2.0}, "distance"),
                                                ({"max_distance": 100.0, "max_heading": 3.0}, "heading")])
def test_a_departure_terminates_with_its_penalty_on_the_step_it_crosses_a_limit(limits, departs_by):
    """Off the route's lane (the route stays in the start lane), or turned more than the heading limit: the step
    that crosses it ends the episode, with the reward the same step has without the switch, less the penalty."""
    free, watched = (gym.make(env_id("highway"), config={"lane_departure": {**limits, "terminate": terminate,
                                                                              "penalty": 0.75}})
                     for terminate in (False, True))
    clear_scene(free)
    clear_scene(watched)
    without, with_switch = lane_change_left(free), lane_change_left(watched)
    crossed = len(with_switch) - 1
    (distance, heading), reward, terminated, info = with_switch[-1]
    limit = {"distance": (distance, 2.0), "heading": (heading, np.radians(3.0))}[departs_by]
    assert terminated and bool(info["lane_departure"]) and not info["off_road"] and not info["collision"]
    assert limit[0] > limit[1] and 0 < crossed < len(without)
    assert all(not info["lane_departure"] for *_, info in with_switch[:-1])
    assert reward == pytest.approx(without[crossed][1] - 0.75)
    assert not without[crossed][2] and not without[crossed][3]["lane_departure"]  # switched off: no departure
    for env in (free, watched):
        env.close()


def test_an_unknown_lane_departure_reference_is_refused():
    with pytest.raises(ValueError, match="lane_departure.reference"):
        gym.make(env_id("merge"), config={"lane_departure": {"reference": "lane"}})


# --------------------------------------------------------------- sub-step callbacks
def test_substep_callbacks_see_every_simulation_step_and_stop_when_removed(highway, monkeypatch):
    u = clear_scene(highway)
    car = place(u, forward=30.0, left=4.0, speed=20.0)
    seen = []  # (env.steps, ego state, the car's position) at each callback
    stepped = []  # the same, read by a class-level wrapper of highway-env's Road.step as each road step ends
    original = Road.step

    def wrapped(road, dt):
        original(road, dt)
        stepped.append((u.steps + 1, u.vehicle.state, car.position.copy()))  # the env counts the step after

    def callback():
        seen.append((u.steps, u.vehicle.state, car.position.copy()))

    monkeypatch.setattr(Road, "step", wrapped)
    u.add_substep_callback(callback)
    try:
        for _ in range(2):
            highway.step(constant_velocity(u.vehicle.speed))
    finally:
        u.remove_substep_callback(callback)
    assert [steps for steps, *_ in seen] == list(range(1, 2 * u.substeps + 1)) and u.steps == 2 * u.substeps
    for (steps, ego, other), (steps_, ego_, other_) in zip(seen, stepped, strict=True):
        assert steps == steps_
        np.testing.assert_array_equal(ego, ego_)
        np.testing.assert_array_equal(other, other_)
    highway.step(constant_velocity(u.vehicle.speed))
    assert len(seen) == 2 * u.substeps  # removed: not called any more
    with pytest.raises(ValueError):
        u.remove_substep_callback(callback)


def test_a_crash_ends_the_substeps_and_their_callbacks(highway):
    u = clear_scene(highway)
    place(u, forward=15.0, left=0.0, speed=0.0)
    seen = []

    def callback():
        seen.append(u.steps)

    u.add_substep_callback(callback)
    try:
        highway.step(constant_velocity(u.vehicle.speed))
    finally:
        u.remove_substep_callback(callback)
    assert u.vehicle.crashed and seen == [1, 2, 3, 4] and u.steps == 4


@pytest.mark.parametrize("max_speed, valid", [(45.0, True), (1.0, False)])
def test_the_expert_plan_label_says_whether_the_env_would_take_it_as_a_plan(max_speed, valid):
    """Off its route PDM-Closed's plan can leap back tens of metres; the label carries the env's own verdict on
    it (``plan_problems``, the check ``validate_plan`` raises or clips by), here made to fail by a speed limit
    below the scenario's traffic."""
    env = gym.make(env_id("highway"), config={"expert_plan_label": True, "compute_labels": False, "cameras": None,
                                              "plan": {"max_speed": max_speed}})
    u = env.unwrapped
    assert u.label_shapes() == {"expert_plan": ((PLAN_STEPS, 3), np.float32), "expert_plan_valid": ((), np.bool_)}
    _, info = env.reset(seed=0)
    for _ in range(2):
        assert info["expert_plan_valid"].dtype == np.bool_ and bool(info["expert_plan_valid"]) is valid
        assert (u.plan_problems(info["expert_plan"].astype(np.float64)) == []) is valid
        *_, info = env.step(constant_velocity(0.5))
    reversing = constant_velocity(0.0)
    reversing[:, 0] = -5.0
    assert u.plan_problems(reversing)[-1] == "x -5.0 m reverses beyond plan.max_backward=2.0"
    env.close()
