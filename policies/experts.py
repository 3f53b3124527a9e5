"""Privileged experts: highway-env's IDM+MOBIL as ego, and the PDM-Closed-style planner."""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from envs.frames import world_to_ego
from envs.pdm_closed import PDMClosedConfig, PDMClosedPlanner
from envs.tracker import PLAN_DT, PLAN_STEPS


class IDMPolicy:
    """highway-env's IDM (longitudinal) + MOBIL (lane changes) driving the ego.

    A shadow ``IDMVehicle`` keeps MOBIL's state (target lane, decision timer)
    across plans; each plan rolls a copy of it forward 4 s against the scene as
    it is now.  Only the first 0.5 s is executed before the next plan, so closed
    loop it is highway-env's IDM+MOBIL deciding at 2 Hz.
    """

    name = "idm"

    def reset(self, env) -> None:
        ego = env.vehicle
        # as highway-env's own vehicles, the desired speed is the speed at the start
        self.shadow = IDMVehicle(env.road, ego.position, ego.heading, ego.speed, target_speed=ego.speed,
                                 route=list(env.route_lanes))

    def act(self, observation: dict, env) -> np.ndarray:
        ego = env.vehicle
        shadow = self.shadow
        shadow.position = ego.position.copy()
        shadow.heading, shadow.speed = ego.heading, ego.speed
        shadow.on_state_update()
        shadow.act()  # MOBIL decides on the live scene; its choice persists in the shadow
        shadow.timer += PLAN_DT
        clone = IDMVehicle.create_from(shadow)
        clone.route = list(shadow.route) if shadow.route else None
        clone.timer = 0.0  # no new lane decision inside the rollout
        dt = env.dt
        every = int(round(PLAN_DT / dt))
        poses = []
        for k in range(PLAN_STEPS * every):
            clone.act()
            clone.step(dt)
            clone.speed = max(clone.speed, 0.0)  # highway-env's IDM brakes into reverse when stopped too close
            if (k + 1) % every == 0:
                poses.append((clone.position.copy(), clone.heading))
        xy, heading = world_to_ego(np.array([p for p, _ in poses]), np.array([h for _, h in poses]),
                                   ego.position, ego.heading)
        return np.concatenate([xy, heading[:, None]], axis=1).astype(np.float32)


class PDMClosedPolicy:
    """The PDM-Closed-style planner of ``envs.pdm_closed`` as a driving policy."""

    name = "pdm-closed"

    def __init__(self, config: PDMClosedConfig | None = None):
        self.planner = PDMClosedPlanner(config)

    def reset(self, env) -> None:
        pass

    def act(self, observation: dict, env) -> np.ndarray:
        return self.planner.plan(env).plan
