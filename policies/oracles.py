"""Privileged oracles on a checkpoint's modes: closed-loop upper bounds that split where a planner fails.

A VeteranAD checkpoint drives by three parts: a generator plans M modes P_f (M, T, 3), a scorer picks one (argmax
S_f) and the actor's refinement moves it (by at most delta_max per coordinate).  An oracle keeps the generator and
replaces what follows by the privileged PDM-Closed plan from the current state (policies.experts.PDMClosedPolicy),
so that each closed-loop gap is one part's:

- ``oracle-mode``: the mode nearest the expert plan (mean Euclidean distance of the (x, y) waypoints), unrefined:
  a perfect scorer on these modes.  Its gain over the checkpoint is what the scorer loses;
- ``oracle-choice``: that mode with the checkpoint's own learned refinement (the actor's mean, P_f + delta_max
  tanh(mu)): a perfect scorer on the fine-tuned planner.  Its gain over the checkpoint is what the scorer loses
  there, its gap to oracle-refine what the learned refinement lacks; expert guidance trains exactly this mode's
  refinement (rl_veteranad.train.ppo_objective.expert_guidance);
- ``oracle-refine``: that mode moved toward the expert plan, each waypoint coordinate (x [m], y [m], heading [rad])
  by at most ``bounds`` (expert - mode clipped to [-bounds, bounds]): a perfect refinement of that reach.  Its gain
  over oracle-mode is what a refinement bounded so could add; what it still lacks against PDM-Closed is the
  generator's (no mode comes within reach of the plan the expert drives);
- ``oracle-driven-refine``: the checkpoint's own argmax mode (the one it drives), moved toward the expert plan so:
  a perfect refinement of the mode the scorer picked, what ``guidance.refined_mode: driven`` trains toward.  Its
  gap to oracle-refine is what the scorer's choice costs a refinement of that reach.

Oracles read the simulator through ``env`` (the unwrapped TrajectoryDrivingEnv), so they drive closed loop only,
never on stored frames, and their planning latency includes the expert's.  Their specs (``oracle-mode:<path>``,
``oracle-choice:<path>``, ``oracle-refine[@DX,DY,DHEADING]:<path>``, ``oracle-driven-refine[@DX,DY,DHEADING]:<path>``)
are parsed in policies.registry.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from policies.checkpoint_policy import CheckpointPolicy, Perception, PlannedModes
from policies.experts import PDMClosedPolicy
from policies.veteranad_actor.distribution import nearest_modes


def refined_toward(mode: np.ndarray, plan: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """``mode`` (T, 3) moved toward ``plan`` by at most ``bounds`` (3,) per coordinate."""
    # clipping the target, not the difference, gives the plan exactly where it lies within reach
    return np.clip(plan, mode - bounds, mode + bounds).astype(np.float32)


LEARNED_REFINEMENT = "learned"  # OraclePolicy's refine_bounds for the checkpoint's own refinement


class OraclePolicy:
    """A checkpoint policy that drives its mode nearest the PDM-Closed plan (``mode`` "nearest"; "driven": its own
    argmax mode), refined toward that plan within ``refine_bounds`` (x [m], y [m], heading [rad]; None: unrefined;
    LEARNED_REFINEMENT: the checkpoint's own mean refinement of that mode).  Privileged: ``act`` reads ``env``.

    ``reset``, ``check_observation_space``, ``model`` and ``last_perception`` are the wrapped policy's, so
    rl_veteranad.eval.evaluate checks and films it as that checkpoint; ``last_modes`` names the mode the oracle chose.
    """

    def __init__(self, policy: CheckpointPolicy, refine_bounds: Sequence[float] | str | None = None,
                 mode: str = "nearest"):
        if isinstance(refine_bounds, str) and refine_bounds != LEARNED_REFINEMENT:
            raise ValueError(f"refine_bounds '{refine_bounds}': pass (x, y, heading) bounds, None (unrefined) or "
                             f"'{LEARNED_REFINEMENT}' (the checkpoint's own refinement)")
        if mode not in ("nearest", "driven"):
            raise ValueError(f"mode '{mode}': pass nearest (the mode nearest the expert plan) or driven (the "
                             "checkpoint's argmax mode)")
        self.mode = mode
        self.policy = policy
        self.refine_bounds = (refine_bounds if refine_bounds is None or isinstance(refine_bounds, str)
                              else np.asarray(refine_bounds, dtype=np.float32))
        self.expert = PDMClosedPolicy()
        self.last_modes: PlannedModes | None = None

    @property
    def model(self):
        return self.policy.model

    @property
    def last_perception(self) -> Perception | None:
        return self.policy.last_perception

    def check_observation_space(self, observation_space, env_config: dict | None = None,
                                where: str = "the env") -> None:
        self.policy.check_observation_space(observation_space, env_config, where)

    def reset(self, env) -> None:
        self.policy.reset(env)
        self.expert.reset(env)
        self.last_modes = None

    def act(self, observation: dict, env) -> np.ndarray:
        self.policy.act(observation, env)  # its plan is not driven: the forward pass gives the modes and perception
        modes = self.policy.last_modes
        expert_plan = self.expert.act(observation, env)
        chosen = (modes.chosen if self.mode == "driven" else
                  int(nearest_modes(torch.from_numpy(modes.plans), torch.from_numpy(expert_plan))))
        self.last_modes = modes._replace(chosen=chosen)
        if self.refine_bounds is None:
            return modes.plans[chosen].copy()
        if isinstance(self.refine_bounds, str):
            return modes.refined[chosen].copy()
        return refined_toward(modes.plans[chosen], expert_plan, self.refine_bounds)
