"""Baselines that need no learning."""

from __future__ import annotations

import numpy as np

from envs.tracker import PLAN_DT, PLAN_STEPS

PLAN_TIMES = np.arange(1, PLAN_STEPS + 1) * PLAN_DT


class ConstantVelocityPolicy:
    """Keep the current speed straight ahead: the open-loop floor every planner must beat."""

    name = "constant-velocity"

    def reset(self, env) -> None:
        pass

    def act(self, observation: dict, env=None) -> np.ndarray:
        speed = float(observation["ego_status"][0])
        plan = np.zeros((PLAN_STEPS, 3), dtype=np.float32)
        plan[:, 0] = speed * PLAN_TIMES
        return plan
