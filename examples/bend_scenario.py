"""A scenario of your own (README "Your own scenario"): a two-lane road with a 90-degree bend, through the same
registration as the built-in ones.

    VETERANAD_SCENARIOS=examples.bend_scenario .venv/bin/python -m rl_veteranad.eval.evaluate --policy pdm-closed \\
        --scenarios bend --episodes 2

The class is all a scenario is: its name, its config file (merged over configs/env/common.yaml), the road, and
the traffic with the ego's route.  ``VETERANAD_SCENARIOS`` (comma-separated module names) makes every process,
the spawned workers too, import this module and so register ``bend``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from highway_env import utils
from highway_env.envs.highway_env import HighwayEnv
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork

from envs.driving_env import TrajectoryDrivingEnv
from envs.scenarios import register_scenario

STRAIGHT = 150.0  # [m] before and after the bend
RADIUS = 80.0  # [m] of the bend of lane 0; lane 1, beside it, bends on RADIUS - lane width


@register_scenario
class BendScenario(TrajectoryDrivingEnv, HighwayEnv):
    """Two lanes: 150 m straight, a 90-degree right bend, 150 m straight; slower traffic ahead of the ego."""

    SCENARIO = "bend"
    CONFIG_FILE = str(Path(__file__).with_name("bend.yaml"))

    def _make_road(self) -> None:
        network, width = RoadNetwork(), StraightLane.DEFAULT_WIDTH
        limit = self.config["speed_limit"]
        solid, striped, none = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
        for lane in range(2):
            y = lane * width
            lines = (solid, striped) if lane == 0 else (none, solid)
            radius = RADIUS - y  # one centre for both lanes, so the arcs run parallel
            network.add_lane("a", "b", StraightLane([0.0, y], [STRAIGHT, y], line_types=lines, speed_limit=limit))
            network.add_lane("b", "c", CircularLane([STRAIGHT, RADIUS], radius, np.deg2rad(-90), np.deg2rad(0),
                                                    clockwise=True, line_types=lines, speed_limit=limit))
            network.add_lane("c", "d", StraightLane([STRAIGHT + radius, RADIUS],
                                                    [STRAIGHT + radius, RADIUS + STRAIGHT], line_types=lines,
                                                    speed_limit=limit))
        self.road = Road(network=network, np_random=self.np_random)

    def _make_vehicles(self):
        rng = self.np_random
        ego = self._spawn_ego(("a", "b", int(rng.integers(2))), 20.0, self.config["ego_speed"])
        other_type = utils.class_from_path(self.config["other_vehicles_type"])
        for k in range(self.config["vehicles_count"]):
            lane = ("a", "b", int(rng.integers(2)))
            longitudinal = 60.0 + 30.0 * k + rng.uniform(-5.0, 5.0)
            vehicle = other_type.make_on_lane(self.road, lane, longitudinal, speed=rng.uniform(8.0, 12.0))
            vehicle.randomize_behavior()
            self.road.vehicles.append(vehicle)
        self._others_check_collisions()
        lanes = self._route_to(ego.lane_index, "d")
        length = sum(self.road.network.get_lane(lane).length for lane in lanes) - 20.0 - 10.0
        return lanes, length
