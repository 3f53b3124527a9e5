"""Trajectory-action driving on highway-env: the episode logic and observations.

``TrajectoryDrivingEnv`` is a mixin put in front of one of highway-env's scenario
classes (see ``envs.scenarios``): it keeps highway-env's road networks and
IDM/MOBIL traffic and replaces its actions, observations and rewards.

One ``step`` = one plan: an (8, 3) ego-frame trajectory (x, y, heading at
0.5 .. 4.0 s) that the ego tracks at 10 Hz for 0.5 s, after which the executed
segment is scored with the PDM sub-metrics and the step reward is formed
(``envs.rewards``, docs/design.md section 5); the labels come from ``envs.labels``.
At-fault collisions and leaving the drivable area terminate; the time limit
and route completion truncate.  With ``lane_departure.terminate`` a departure
(the ego's centre too far from the route's or its lane's centreline, or its
heading too far from theirs) also terminates, with ``lane_departure.penalty``:
RAD's (2025) early failure signal, which ends a drift before it reaches the
road's edge.  A collision the ego is not at fault for also terminates
(highway-env disables a crashed vehicle), but with NC = 1 and no penalty.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from envs import labels, pdms, rewards
from envs.frames import ego_to_world, world_to_ego
from envs.labels import AGENT_FIELDS
from envs.pdm_closed import PDMClosedPlanner
from rl_veteranad.common.config import ConfigError, check_choices, load_yaml, merge
from envs.road_map import RoadMap, Route, lanes_to
from envs.sensors import load_rig
from envs.tracker import PLAN_DT, PLAN_STEPS, Reference, TrackerConfig, control
from envs.traffic import with_memos

EGO_STATUS_FIELDS = ("speed", "acceleration", "yaw_rate", "command_left", "command_straight", "command_right")
ROUTE_END_TOLERANCE = 1.0  # [m]
# the "privileged_state" observation (env config privileged_state: true): what the simulator knows and the cameras
# do not, for an asymmetric critic (policies.veteranad_actor); name -> its typical magnitude, in its unit
ROUTE_LOOKAHEAD = (0.0, 10.0, 20.0, 40.0)  # [m] along the route from the ego's route position
PRIVILEGED_STATE_FIELDS = {
    "route_progress": 1.0,  # fraction of the route driven
    "time_left": 10.0,  # [s] to the time limit
    "speed_limit": 10.0,  # [m/s] at the ego's route position
    "last_ep": 1.0, "last_ttc": 1.0, "last_comfort": 1.0,  # the previous step's PDM sub-scores (1 after reset)
    # the route ahead in the ego frame: at 0 m the lateral offset and the heading error, beyond it the curve
    **{f"route_{axis}_{int(d)}m": scale for d in ROUTE_LOOKAHEAD
       for axis, scale in (("x", 32.0), ("y", 8.0), ("heading", 1.0))},  # [m], [m], [rad]
}
# per-step scores in ``info``: name -> dtype (all scalars)
STEP_INFO_FIELDS = {
    "pdms": np.float32, "nc": np.float32, "dac": np.float32, "ep": np.float32,
    "ttc": np.float32, "comfort": np.float32, "progress": np.float32, "route_progress": np.float32,
    "speed": np.float32, "distance": np.float32, "collision": np.bool_, "at_fault_collision": np.bool_,
    "static_collision": np.bool_, "off_road": np.bool_, "lane_departure": np.bool_, "route_completed": np.bool_,
}


class InvalidPlanError(ValueError):
    """A plan the simulator must not receive; the message says what is wrong and how to fix it."""


class PlanFollowingVehicle(Vehicle):
    """The ego: highway-env's bicycle, steered by the tracker along the current plan."""

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0, tracker: TrackerConfig | None = None):
        super().__init__(road, position, heading, speed)
        self.tracker = tracker or TrackerConfig()
        self._targets = None
        self._plan_step = 0

    @property
    def state(self) -> np.ndarray:
        return np.array([self.position[0], self.position[1], self.heading, self.speed])

    def follow(self, plan_world_xy: np.ndarray, steps: int) -> None:
        self._targets = Reference(self.state[None], plan_world_xy[None]).targets(steps, self.tracker)
        self._plan_step = 0

    def act(self, action: dict | None = None) -> None:
        if self._targets is None or self._plan_step >= self._targets.position.shape[1]:
            self.action = {"steering": 0.0, "acceleration": 0.0}
            return
        acceleration, steering = control(self.state[None], self._targets, self._plan_step, self.tracker)
        self.action = {"steering": float(steering[0]), "acceleration": float(acceleration[0])}
        self._plan_step += 1


_ROAD_MAPS: dict[str, RoadMap] = {}


def _road_map_for(key: str, network) -> RoadMap:
    """Road networks are fixed per scenario and config: rasterize each once per process."""
    if key not in _ROAD_MAPS:
        _ROAD_MAPS[key] = RoadMap(network)
    return _ROAD_MAPS[key]


def object_states(objects: list) -> np.ndarray:
    """(N, 4) x, y, heading, speed of each object, world frame: what the scorer and the recorder log."""
    if not objects:
        return np.zeros((0, 4))
    return np.array([[o.position[0], o.position[1], o.heading, o.speed] for o in objects])


# env-config keys that name one of a few choices (envs/rewards.py, the plan check below)
CONFIG_CHOICES = {"reward.form": ("pdms", "progress"), "reward.progress_reference": ("speed_limit", "pdm_closed"),
                  "plan.invalid": ("raise", "clip"), "lane_departure.reference": ("route", "lanes")}


class TrajectoryDrivingEnv(AbstractEnv):
    """Episode logic shared by the veteranad/* scenarios.

    Scenario hooks: ``_make_road()`` builds ``self.road``; ``_make_vehicles()``
    adds traffic and the ego (``self._spawn_ego``) and returns the route as
    (lanes, length or None); ``_after_step()`` runs after each plan (spawning).

    Observers: ``add_substep_callback(callback)`` has ``callback()`` called after
    every simulation sub-step of ``step`` (``substeps`` a plan, fewer when the ego
    crashes), once the road has moved by ``dt`` and ``steps`` counts the sub-step;
    ``time`` advances once at the end of the plan step.  A callback stays
    registered across resets until ``remove_substep_callback``.
    """

    SCENARIO = ""  # its name (envs.scenarios.register_scenario)
    CONFIG_FILE: str | None = None  # its config over configs/env/common.yaml; None: configs/env/<SCENARIO>.yaml

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        self._substep_callbacks: list[Callable[[], None]] = []
        self._reference_planner = PDMClosedPlanner()  # before AbstractEnv.__init__, whose reset plans
        super().__init__(config, render_mode)

    def add_substep_callback(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` after every simulation sub-step from now on (see the class docstring)."""
        self._substep_callbacks.append(callback)

    def remove_substep_callback(self, callback: Callable[[], None]) -> None:
        """Stop calling ``callback``; ValueError if it is not registered."""
        self._substep_callbacks.remove(callback)

    # ------------------------------------------------------------ configuration
    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(load_yaml("env/common.yaml"))
        return merge(config, load_yaml(cls.CONFIG_FILE or f"env/{cls.SCENARIO}.yaml"), strict=False)

    def configure(self, config: dict | None) -> None:
        """Merge ``config`` over the scenario's defaults, strictly (unknown keys and values of another kind are
        refused), and check the keys that name a choice: a bad env config fails when the env is made."""
        if config:
            self.config = merge(self.config, config, strict=True)
        check_choices(self.config, CONFIG_CHOICES)
        if self.config["simulation_frequency"] % self.config["policy_frequency"]:
            raise ConfigError("simulation_frequency must be a multiple of policy_frequency")
        if self.config.get("offscreen_rendering") is None:
            self.config["offscreen_rendering"] = True

    def define_spaces(self) -> None:
        plan = self.config["plan"]
        low = np.tile(np.array([-plan["max_backward"], -plan["max_lateral"], -np.pi], dtype=np.float32), (PLAN_STEPS, 1))
        high = np.tile(
            np.array([plan["max_speed"] * PLAN_DT * PLAN_STEPS, plan["max_lateral"], np.pi], dtype=np.float32),
            (PLAN_STEPS, 1),
        )
        self.action_space = gym.spaces.Box(low, high, dtype=np.float32)
        n = self.config["agents_max"]
        spaces = {
            "ego_status": gym.spaces.Box(-np.inf, np.inf, (len(EGO_STATUS_FIELDS),), np.float32),
            "agents": gym.spaces.Box(-np.inf, np.inf, (n, len(AGENT_FIELDS)), np.float32),
        }
        if self.config["privileged_state"]:
            size = (len(PRIVILEGED_STATE_FIELDS),)
            spaces["privileged_state"] = gym.spaces.Box(-np.inf, np.inf, size, np.float32)
        cameras = self.config["cameras"]
        if not hasattr(self, "rig") or self._rig_config != cameras:  # a rig precomputes its rays: build it once
            self.rig = load_rig(cameras) if cameras else None
            self._rig_config = cameras
        if self.rig is not None:
            spaces.update(self.rig.observation_spaces())
        self.observation_space = gym.spaces.Dict(spaces)
        self.observation_type = self.action_type = None

    @property
    def substeps(self) -> int:
        return int(self.config["simulation_frequency"] // self.config["policy_frequency"])

    @property
    def dt(self) -> float:
        return 1.0 / self.config["simulation_frequency"]

    # ----------------------------------------------------------------- episode
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        gym.Env.reset(self, seed=seed)
        if options and "config" in options:
            self.configure(options["config"])
        self.define_spaces()
        self.time = self.steps = 0
        self.done = False
        self.pdm_config = pdms.PDMConfig(dt=self.dt)
        self.tracker_config = TrackerConfig(dt=self.dt)
        self._make_road()
        self.road = with_memos(self.road)
        lanes, length = self._make_vehicles()
        network = self.road.network
        self.road_map = _road_map_for(self._road_key(), network)
        start_s = network.get_lane(lanes[0]).local_coordinates(self.vehicle.position)[0]
        self.route_lanes = lanes
        self.route = Route.through_lanes(network, lanes, start_s=max(start_s, 0.0), length=length)
        self.route_s = 0.0
        self.ego_history = [self.vehicle.state]
        self.last_acceleration = 0.0
        self.last_yaw_rate = 0.0
        self.last_scores = {"ep": 1.0, "ttc": 1.0, "comfort": 1.0}
        self._object_ids: dict[int, int] = {}  # stable per-episode ids, so each car keeps its colour
        self._plan_reference()
        return self._observe(), self._labels()

    def _road_key(self) -> str:
        """What the road network depends on; scenarios whose road depends on config extend it."""
        return type(self).__name__

    def _spawn_ego(self, lane_index, longitudinal: float, speed: float) -> PlanFollowingVehicle:
        lane = self.road.network.get_lane(lane_index)
        ego = PlanFollowingVehicle(
            self.road, lane.position(longitudinal, 0.0), lane.heading_at(longitudinal), speed, self.tracker_config
        )
        self.road.vehicles.insert(0, ego)
        self.vehicle = ego
        return ego

    def _route_to(self, lane_index, destination: str | None):
        return lanes_to(self.road.network, lane_index, destination)

    def _after_step(self) -> None:
        """Scenario hook, after each plan."""

    def _others_check_collisions(self) -> None:
        if not self.config["other_vehicles_check_collisions"]:
            for vehicle in self.road.vehicles:
                if vehicle is not self.vehicle:
                    vehicle.check_collisions = False

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        plan = self.validate_plan(action)
        ego = self.vehicle
        world_xy, _ = ego_to_world(plan[:, :2], None, ego.position, ego.heading)
        ego.follow(world_xy, self.substeps)

        tracked = self.nearby_objects()
        ego_states = [ego.state]
        agent_states = [object_states(tracked)]
        for _ in range(self.substeps):
            self.road.act()
            self.road.step(self.dt)
            self.steps += 1
            for callback in self._substep_callbacks:
                callback()
            ego_states.append(ego.state)
            agent_states.append(object_states(tracked))
            if ego.crashed:
                break
        self.time += self.dt * (len(ego_states) - 1)
        segment = np.array(ego_states)[None]
        self.ego_history = (self.ego_history + ego_states[1:])[-self.config["reward"]["comfort_window"]:]
        self.last_acceleration = (segment[0, -1, 3] - segment[0, -2, 3]) / self.dt
        self.last_yaw_rate = -(segment[0, -1, 2] - segment[0, -2, 2]) / self.dt
        scores = self._score_segment(segment, tracked, np.array(agent_states))
        self.last_scores = {k: scores[k] for k in self.last_scores}
        self._after_step()
        self._plan_reference()

        failed = bool(scores["collision"] or scores["dac"] == 0.0)
        # a departure counts only where no collision or off-road ended the episode already, and not past the route's
        # end, where the distance to the route is its end point's
        scores["lane_departure"] = not failed and not scores["route_completed"] and self._departed_lane()
        if scores["lane_departure"]:
            scores["reward"] -= self.config["lane_departure"]["penalty"]
        terminated = failed or scores["lane_departure"]
        route_completed = bool(scores["route_completed"])
        truncated = bool(not terminated and (route_completed or self.time >= self.config["duration"] - 1e-9))
        # numpy scalars, not Python ones: torchrl's info readers need a dtype
        info = {name: np.asarray(scores[name], dtype=dtype) for name, dtype in STEP_INFO_FIELDS.items()}
        info.update(self._labels())
        return self._observe(), float(scores["reward"]), terminated, truncated, info

    def deviation(self) -> tuple[float, float]:
        """The ego's distance [m] from ``lane_departure.reference`` and the absolute angle [rad] between its heading
        and the reference's: the route's centreline near the ego's route position (``route``), or the centreline of
        the ego's nearest lane (``lanes``: highway-env's ``vehicle.lane``, kept after every sub-step by position and
        heading, so a lane change passes to the next lane halfway, at 2 m on 4 m lanes)."""
        ego = self.vehicle
        if self.config["lane_departure"]["reference"] == "route":
            _, distance = self.route.project(ego.position, near_s=self.route_s)
            _, heading = self.route.pose_at(self.route_s)
        else:
            longitudinal, distance = ego.lane.local_coordinates(ego.position)
            heading = ego.lane.heading_at(longitudinal)
        error = (ego.heading - heading + np.pi) % (2 * np.pi) - np.pi
        return abs(float(distance)), abs(float(error))

    def _departed_lane(self) -> bool:
        limits = self.config["lane_departure"]
        if not limits["terminate"]:
            return False
        distance, heading = self.deviation()
        return distance > limits["max_distance"] or heading > np.radians(limits["max_heading"])

    def validate_plan(self, action: Any) -> np.ndarray:
        """The plan as float64 (8, 3), or InvalidPlanError; absurd plans are clipped if the config says so."""
        plan = np.asarray(action, dtype=np.float64)
        if plan.shape != (PLAN_STEPS, 3):
            raise InvalidPlanError(
                f"a plan must be {PLAN_STEPS} ego-frame poses (x, y, heading) at {PLAN_DT} s spacing, "
                f"shape ({PLAN_STEPS}, 3); got shape {plan.shape}"
            )
        if not np.all(np.isfinite(plan)):
            bad = sorted({int(i) for i in np.argwhere(~np.isfinite(plan))[:, 0]})
            raise InvalidPlanError(f"the plan has non-finite values at poses {bad}; the policy produced NaN/inf")
        problems = self.plan_problems(plan)
        if not problems:
            return plan
        if self.config["plan"]["invalid"] != "clip":
            raise InvalidPlanError(
                "physically absurd plan: " + "; ".join(problems) + " (set plan.invalid=clip to clip such plans instead)"
            )
        return self._clip_plan(plan)

    def plan_problems(self, plan: np.ndarray) -> list[str]:
        """What makes a finite (8, 3) plan physically absurd by the ``plan`` limits (empty: none): too fast between
        poses, too far across, reversing too far."""
        limits = self.config["plan"]
        knots = np.concatenate([np.zeros((1, 2)), plan[:, :2]])
        speed = np.linalg.norm(np.diff(knots, axis=0), axis=1) / PLAN_DT
        problems = []
        if speed.max() > limits["max_speed"]:
            problems.append(f"implied speed {speed.max():.1f} m/s exceeds plan.max_speed={limits['max_speed']}")
        if np.abs(plan[:, 1]).max() > limits["max_lateral"]:
            problems.append(f"|y| {np.abs(plan[:, 1]).max():.1f} m exceeds plan.max_lateral={limits['max_lateral']}")
        if plan[:, 0].min() < -limits["max_backward"]:
            problems.append(f"x {plan[:, 0].min():.1f} m reverses beyond plan.max_backward={limits['max_backward']}")
        return problems

    def _clip_plan(self, plan: np.ndarray) -> np.ndarray:
        limits = self.config["plan"]
        out = plan.copy()
        out[:, 0] = np.maximum(out[:, 0], -limits["max_backward"])
        out[:, 1] = np.clip(out[:, 1], -limits["max_lateral"], limits["max_lateral"])
        previous = np.zeros(2)
        for k in range(PLAN_STEPS):  # shorten each step to the speed limit, keeping its direction
            step = out[k, :2] - previous
            length = np.linalg.norm(step)
            cap = limits["max_speed"] * PLAN_DT * (1.0 - 1e-9)  # strictly inside, so the clipped plan validates
            if length > cap:
                out[k, :2] = previous + step * (cap / length)
            previous = out[k, :2]
        return out

    # ---------------------------------------------------------------- scoring
    def nearby_objects(self, reach: float | None = None) -> list:
        """Other vehicles and obstacles (landmarks left out) within ``reach`` [m] of the ego (default: the
        perception range, the objects the step is scored against), in the road's order."""
        ego = self.vehicle
        reach = self.config["perception_range"] if reach is None else reach
        return [
            o
            for o in self.road.vehicles + self.road.objects
            if o is not ego and not isinstance(o, Landmark) and np.linalg.norm(o.position - ego.position) < reach
        ]

    def _score_segment(self, segment: np.ndarray, objects: list, states: np.ndarray) -> dict:
        """The step's scores and reward (``envs.rewards``) and the route progress of the executed segment."""
        duration = (segment.shape[1] - 1) * self.dt
        reward_config = self.config["reward"]
        reference = rewards.reference_progress(reward_config["progress_reference"], self.route, self.route_s,
                                               duration, self._reference_plan, self.dt)
        scores = rewards.segment_scores(segment, rewards.agent_tracks(objects, states),
                                        np.array(self.ego_history)[None], self.road_map, self.route, reference,
                                        self.pdm_config)
        new_s, _ = self.route.project(segment[0, -1, :2], near_s=self.route_s)
        progress = max(float(new_s) - self.route_s, 0.0)
        self.route_s = max(self.route_s, float(new_s))
        return {
            "reward": rewards.step_reward(scores, reward_config),
            "pdms": scores.pdms,
            "nc": scores.nc,
            "dac": scores.dac,
            "ep": scores.ep,
            "ttc": scores.ttc,
            "comfort": scores.comfort,
            "progress": progress,
            "route_progress": self.route_progress(),
            "route_completed": self.route_s >= self.route.length - ROUTE_END_TOLERANCE,
            "collision": bool(scores.any_collision or self.vehicle.crashed),
            "at_fault_collision": scores.at_fault_collision,
            "static_collision": scores.static_collision,
            "off_road": scores.dac == 0.0,
            "speed": float(self.vehicle.speed),
            "distance": float(np.sum(np.linalg.norm(np.diff(segment[0, :, :2], axis=0), axis=1))),
        }

    def _needs_reference_plan(self) -> bool:
        return self.config["expert_plan_label"] or self.config["reward"]["progress_reference"] == "pdm_closed"

    def _plan_reference(self) -> None:
        """The PDM-Closed plan from the current state, when a label or the reward needs it (one plan serves both)."""
        self._reference_plan = None
        if self._needs_reference_plan():
            self._reference_plan = self._reference_planner.plan(self)

    # ------------------------------------------------------- observations
    def driving_command(self) -> int:
        """0 left, 1 straight, 2 right, from the route's heading change ahead."""
        change = self.route.heading_change(self.route_s, self.config["command_lookahead"])
        threshold = self.config["command_turn_threshold"]
        # world headings grow clockwise (to the right of travel)
        return 2 if change > threshold else 0 if change < -threshold else 1

    def _observe(self) -> dict:
        ego = self.vehicle
        command = np.zeros(3, dtype=np.float32)
        command[self.driving_command()] = 1.0
        status = np.concatenate([[ego.speed, self.last_acceleration, self.last_yaw_rate], command]).astype(np.float32)
        boxes, objects = self.object_boxes(self.config["perception_range"])
        observation = {"ego_status": status, "agents": labels.agent_table(boxes, self.config["agents_max"])}
        if self.config["privileged_state"]:
            observation["privileged_state"] = self._privileged_state()
        if self.rig is not None:
            observation.update(self._camera_observation(boxes, objects))
        return observation

    def route_progress(self) -> float:
        """The fraction of the route driven; a route counts as done within ROUTE_END_TOLERANCE of its end."""
        return min(self.route_s / (self.route.length - ROUTE_END_TOLERANCE), 1.0)

    def _privileged_state(self) -> np.ndarray:
        """PRIVILEGED_STATE_FIELDS, in their order."""
        ego = self.vehicle
        xy, heading = self.route.pose_at(self.route_s + np.array(ROUTE_LOOKAHEAD))
        ahead_xy, ahead_heading = world_to_ego(xy, heading, ego.position, ego.heading)
        ahead = np.concatenate([ahead_xy, ahead_heading[:, None]], axis=1).ravel()
        state = [self.route_progress(),
                 self.config["duration"] - self.time, float(self.route.speed_limit_at(self.route_s)),
                 *self.last_scores.values(), *ahead]
        return np.asarray(state, dtype=np.float32)

    def agent_rows(self, reach: float, region: tuple[float, float, float, float] | None = None) -> np.ndarray:
        """(agents_max, 8) ego-frame boxes of the nearest objects within ``reach`` (and an ego-frame x/y region)."""
        return labels.agent_table(self.object_boxes(reach, region)[0], self.config["agents_max"])

    def object_boxes(self, reach: float, region: tuple[float, float, float, float] | None = None
                     ) -> tuple[np.ndarray, list]:
        """Ego-frame rows (N, 8) of all objects within ``reach`` (and region), nearest first, and the objects."""
        return labels.object_rows(self.vehicle, self.nearby_objects(reach), reach, region)

    # ----------------------------------------------------------------- cameras
    def _camera_observation(self, boxes: np.ndarray, objects: list) -> dict:
        """Images of every object in perception range (not only the agents_max nearest), each in its own colour;
        with labels on, the ray caster's per-pixel depth is kept for the ``depth`` label of the same frame."""
        ids = np.array([self._object_ids.setdefault(id(o), len(self._object_ids)) for o in objects], dtype=np.int64)
        ego = self.vehicle
        if self.config["compute_labels"]:
            images, pixel_labels = self.rig.render(self.road_map, ego.position, ego.heading, boxes, ids=ids,
                                                   return_labels=True)
            self._depth = pixel_labels["depth"].astype(labels.DEPTH_DTYPE)
        else:
            images = self.rig.render(self.road_map, ego.position, ego.heading, boxes, ids=ids)
        return {"images": images, "camera_intrinsics": self.rig.intrinsics(), "camera_to_ego": self.rig.camera_to_ego()}

    # ----------------------------------------------------------------- labels
    def bev_grid(self) -> np.ndarray:
        """Ego-frame centres (H, W, 2) of the BEV label cells."""
        return labels.bev_grid(self.config["bev"])

    def bev_semantics(self, agent_boxes: np.ndarray | None = None) -> np.ndarray:
        """(H, W) uint8: 0 background, 1 drivable, 2 lane marking, 3 vehicle (``agent_boxes``: the label rows,
        if already computed)."""
        bev = self.config["bev"]
        rows = self.agent_rows(np.inf, labels.bev_region(bev)) if agent_boxes is None else agent_boxes
        return labels.bev_semantics(self.road_map, self.vehicle, bev, rows)

    def label_shapes(self) -> dict[str, tuple[tuple[int, ...], type]]:
        """Shape and dtype of each label in ``info`` (empty when labels are off)."""
        return labels.label_shapes(self.config, None if self.rig is None else self.rig.image_shape)

    def _labels(self) -> dict:
        out = {}
        if self.config["expert_plan_label"]:
            # off its route (a wrong exit taken), PDM-Closed's plan from the ego can leap back tens of metres:
            # not a plan from this state, and the env would refuse it as one
            plan = self._reference_plan.plan
            out = {"expert_plan": plan, "expert_plan_valid": np.asarray(not self.plan_problems(plan))}
        if not self.config["compute_labels"]:
            return out
        agent_boxes = self.agent_rows(np.inf, labels.bev_region(self.config["bev"]))
        out |= {"bev_semantics": self.bev_semantics(agent_boxes), "agent_boxes": agent_boxes}
        return out | ({"depth": self._depth} if self.rig is not None else {})
