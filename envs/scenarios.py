"""The veteranad/* scenarios: highway-env's roads and traffic, our episode logic.

Each scenario is a small class (as in highway-env): ``SCENARIO`` names it and
its config file ``configs/env/<SCENARIO>.yaml`` (or ``CONFIG_FILE``), ``_make_road``
builds or reuses highway-env's road network, and ``_make_vehicles`` places traffic
and the ego and returns the route (lanes, length).  Everything else is
``TrajectoryDrivingEnv``.  ``register_scenario`` makes a class a scenario every
command takes by name (``scenarios=[...]``, ``--scenarios``): the four built-in
ones here, and a user's own from the modules named in the environment variable
``VETERANAD_SCENARIOS`` (comma-separated), which this module imports last, so that
every process (worker processes too) registers the same scenarios in the same order.
"""

from __future__ import annotations

import importlib
import os
import re

import gymnasium as gym
import numpy as np
from highway_env import utils
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from envs.driving_env import TrajectoryDrivingEnv
from rl_veteranad.common.config import ConfigError, nearest

# the registered scenarios, in registration order (a stored frame records its scenario as an index here)
SCENARIOS: list[str] = []
SCENARIO_MODULES = "VETERANAD_SCENARIOS"  # the environment variable naming the modules of a user's scenarios
OWN_SCENARIO = f"a scenario of your own: envs.scenarios.register_scenario in a module named in {SCENARIO_MODULES}"


Scenario = str  # a registered scenario name, as a config field's type (checked by check_scenarios)


def check_scenarios(where: str, scenarios: list[str]) -> None:
    """Refuse a config's scenario list ``where`` unless it names distinct registered scenarios, at least one."""
    for i, scenario in enumerate(scenarios):
        if scenario not in SCENARIOS:
            raise ConfigError(f"{where}[{i}] must be one of {SCENARIOS}, got '{scenario}'{nearest(scenario, SCENARIOS)}"
                              f" ({OWN_SCENARIO})")
    if not scenarios or len(set(scenarios)) != len(scenarios):
        raise ConfigError(f"{where} must be a non-empty list of distinct scenarios from {list(SCENARIOS)}, "
                          f"got {scenarios}")


def env_id(scenario: str) -> str:
    if scenario not in SCENARIOS:
        # VETERANAD_SCENARIOS may name it since this module was imported: a worker process takes its caller's
        # environment after its imports (rl_veteranad.common.pools)
        import_scenario_modules()
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario '{scenario}'; choose one of {SCENARIOS} ({OWN_SCENARIO})")
    return f"veteranad/{scenario}-v0"


def register_scenario(cls: type[TrajectoryDrivingEnv]) -> type[TrajectoryDrivingEnv]:
    """Register ``cls`` (a TrajectoryDrivingEnv with its ``SCENARIO`` name) as the env veteranad/<name>-v0;
    returns it, so it serves as a class decorator.  Registering the same class again (a module imported twice)
    is a no-op; another class under a taken name is refused."""
    name = cls.SCENARIO
    if not isinstance(name, str) or not re.fullmatch(r"[a-z][a-z0-9_]*", name):
        raise ValueError(f"{cls.__name__}.SCENARIO must be a lower-case name (letters, digits, _), got {name!r}")
    if not issubclass(cls, TrajectoryDrivingEnv):
        raise ValueError(f"{cls.__name__} must subclass envs.driving_env.TrajectoryDrivingEnv (and a highway-env "
                         "env for its road), as the built-in scenarios do")
    if name in SCENARIOS:
        if gym.registry[env_id(name)].entry_point is not cls:
            raise ValueError(f"scenario '{name}' is already registered by another class; choose another SCENARIO")
        return cls
    SCENARIOS.append(name)
    gym.register(id=env_id(name), entry_point=cls, max_episode_steps=None, disable_env_checker=True)
    return cls


def scenario_seeds(config: dict, split: str, count: int) -> list[int]:
    """The first ``count`` seeds of a split; splits are disjoint ranges in the env config."""
    splits = config["seed_splits"]
    if split not in splits:
        raise ValueError(f"unknown seed split '{split}'; choose one of {sorted(splits)}")
    start, stop = splits[split]
    if count > stop - start:
        raise ValueError(f"split '{split}' holds {stop - start} seeds, {count} requested")
    return list(range(start, start + count))


class TrafficVehicle(IDMVehicle):
    """highway-env's IDM+MOBIL vehicle that never reverses: stopped close behind a yielding car, its IDM
    deceleration drives the speed negative and the car backs into whoever is behind it."""

    def step(self, dt: float) -> None:
        super().step(dt)
        self.speed = max(self.speed, 0.0)


def _clear_of(road: Road, position: np.ndarray, gap: float) -> bool:
    return all(np.linalg.norm(v.position - position) >= gap for v in road.vehicles)


@register_scenario
class HighwayScenario(TrajectoryDrivingEnv, HighwayEnv):
    """Dense multi-lane highway; the route runs straight ahead for ``route_length``."""

    SCENARIO = "highway"

    def _road_key(self) -> str:
        return f"highway:{self.config['lanes_count']}:{self.config['route_length']}"

    def _make_road(self) -> None:
        # highway-env's road is 10 km; ours is as long as a route plus the traffic ahead of it
        length = self.config["route_length"] + 600.0
        self.road = Road(
            network=RoadNetwork.straight_road_network(self.config["lanes_count"], length=length,
                                                      speed_limit=self.config["speed_limit"]),
            np_random=self.np_random,
        )

    def _make_vehicles(self):
        other_type = utils.class_from_path(self.config["other_vehicles_type"])
        placed = IDMVehicle.create_random(self.road, speed=self.config["ego_speed"], spacing=2.0)
        ego = self._spawn_ego(placed.lane_index, placed.lane.local_coordinates(placed.position)[0], placed.speed)
        for _ in range(self.config["vehicles_count"]):
            vehicle = other_type.create_random(self.road, spacing=1 / self.config["vehicles_density"])
            vehicle.randomize_behavior()
            self.road.vehicles.append(vehicle)
        self._others_check_collisions()
        return [ego.lane_index], self.config["route_length"]


@register_scenario
class MergeScenario(TrajectoryDrivingEnv, MergeEnv):
    """Two-lane highway with an on-ramp; the ego drives to the end of the road."""

    SCENARIO = "merge"

    def _make_vehicles(self):
        rng = self.np_random
        lane_id = int(rng.integers(2))
        ego = self._spawn_ego(("a", "b", lane_id), 30.0 + rng.uniform(-5, 5), self.config["ego_speed"])
        other_type = utils.class_from_path(self.config["other_vehicles_type"])
        for count, lanes, span, speed in (
            (self.config["highway_vehicles"], [("a", "b", 0), ("a", "b", 1)], (0.0, 220.0), (24.0, 30.0)),
            (self.config["ramp_vehicles"], [("j", "k", 0)], (30.0, 140.0), (18.0, 24.0)),
        ):
            for _ in range(count):
                for _attempt in range(20):
                    lane = self.road.network.get_lane(lanes[int(rng.integers(len(lanes)))])
                    position = lane.position(rng.uniform(*span), 0.0)
                    if _clear_of(self.road, position, 15.0):
                        break
                else:
                    continue
                vehicle = other_type(self.road, position, heading=lane.heading_at(0.0), speed=rng.uniform(*speed))
                vehicle.target_speed = 30.0
                vehicle.randomize_behavior()
                self.road.vehicles.append(vehicle)
        self._others_check_collisions()
        return self._route_to(ego.lane_index, "d"), self.config["route_length"]


@register_scenario
class RoundaboutScenario(TrajectoryDrivingEnv, RoundaboutEnv):
    """Two-lane roundabout; the ego enters from the south and leaves by the exit of its seed."""

    SCENARIO = "roundabout"
    ENTRIES = (("we", "sx"), ("ne", "wx"), ("ee", "nx"), ("se", "ex"), ("eer", "ees"), ("ner", "nes"), ("wer", "wes"))

    def _make_vehicles(self):
        rng = self.np_random
        ego = self._spawn_ego(("ser", "ses", 0), 125.0, self.config["ego_speed"])
        destinations = ["exr", "sxr", "nxr", "wxr"]
        other_type = utils.class_from_path(self.config["other_vehicles_type"])
        for _ in range(self.config["vehicles_count"]):
            for _attempt in range(20):
                start, end = self.ENTRIES[int(rng.integers(len(self.ENTRIES)))]
                lane_index = (start, end, int(rng.integers(len(self.road.network.graph[start][end]))))
                lane = self.road.network.get_lane(lane_index)
                longitudinal = rng.uniform(0.0, lane.length)
                position = lane.position(longitudinal, 0.0)
                if _clear_of(self.road, position, 12.0) and np.linalg.norm(position - ego.position) > 25.0:
                    break
            else:
                continue
            vehicle = other_type.make_on_lane(self.road, lane_index, longitudinal, speed=12.0 + rng.normal() * 2.0)
            vehicle.plan_route_to(destinations[int(rng.integers(len(destinations)))])
            vehicle.randomize_behavior()
            self.road.vehicles.append(vehicle)
        self._others_check_collisions()
        exit_node = self.config["exits"][int(rng.integers(len(self.config["exits"])))]
        lanes = self._route_to(ego.lane_index, exit_node)
        length = sum(self.road.network.get_lane(l).length for l in lanes[:-1]) - 125.0 + self.config["exit_length"]
        return lanes, length


class IntersectionIDMVehicle(TrafficVehicle):
    """highway-env's intersection overrides IDM constants on the class it is given; give it its own."""


@register_scenario
class IntersectionScenario(TrajectoryDrivingEnv, IntersectionEnv):
    """Unsignalized four-way crossing; the ego comes from the south and turns or crosses."""

    SCENARIO = "intersection"

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config["other_vehicles_type"] = f"{__name__}.IntersectionIDMVehicle"
        return config

    def _make_vehicles(self):
        rng = self.np_random
        vehicle_type = utils.class_from_path(self.config["other_vehicles_type"])
        vehicle_type.DISTANCE_WANTED = 7  # highway-env's intersection traffic settings
        vehicle_type.COMFORT_ACC_MAX = 6
        vehicle_type.COMFORT_ACC_MIN = -3
        count = self.config["initial_vehicle_count"]
        for t in range(count - 1):
            self._spawn_vehicle(np.linspace(0, 80, count)[t])
        for _ in range(3 * self.config["simulation_frequency"]):  # let traffic settle, as highway-env does
            self.road.act()
            self.road.step(self.dt)
        self._spawn_vehicle(60, spawn_probability=1.0, go_straight=True, position_deviation=0.1, speed_deviation=0.0)
        longitudinal = 60.0 + 5.0 * rng.normal(1.0)
        ego = self._spawn_ego(("o0", "ir0", 0), longitudinal, self.config["ego_speed"])
        self.road.vehicles = [
            v for v in self.road.vehicles if v is ego or np.linalg.norm(v.position - ego.position) >= 20
        ]
        self._others_check_collisions()
        destination = self.config["destinations"][int(rng.integers(len(self.config["destinations"])))]
        lanes = self._route_to(ego.lane_index, destination)
        length = sum(self.road.network.get_lane(l).length for l in lanes[:-1]) - longitudinal + self.config["exit_length"]
        return lanes, length

    def _after_step(self) -> None:
        self._clear_vehicles()
        self._spawn_vehicle(spawn_probability=self.config["spawn_probability"])
        self._others_check_collisions()


def resolve_env_configs(scenarios: list[str], env_overrides: dict,
                        observation_spaces: dict | None = None) -> dict[str, dict]:
    """Each scenario's full env config with the overrides; a bad override fails here, before any episode runs.

    ``observation_spaces``, if given, is filled with each scenario's observation space.
    """
    configs = {}
    for scenario in scenarios:
        try:
            env = gym.make(env_id(scenario), config=env_overrides)
        except ConfigError as error:
            raise ConfigError(
                f"env override for scenario '{scenario}': {error} "
                "(overrides apply to every scenario; pass --scenarios to leave out those without the key)"
            ) from error
        configs[scenario] = env.unwrapped.config
        if observation_spaces is not None:
            observation_spaces[scenario] = env.observation_space
        env.close()
    return configs


def import_scenario_modules() -> None:
    """Import the modules ``VETERANAD_SCENARIOS`` names, which register their scenarios."""
    for module in filter(None, (m.strip() for m in os.environ.get(SCENARIO_MODULES, "").split(","))):
        try:
            importlib.import_module(module)
        except ImportError as error:
            raise ImportError(f"{SCENARIO_MODULES} names the module '{module}', which cannot be imported "
                              f"({error}); put it on the Python path (PYTHONPATH) or fix the name") from error


import_scenario_modules()
