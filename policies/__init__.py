"""What drives: baselines, privileged experts and the VeteranAD actor.

A driving policy has ``reset(env)`` and ``act(observation, env) -> (8, 3)``
ego-frame plan.  Privileged policies read the simulator through ``env`` (the
unwrapped ``TrajectoryDrivingEnv``); camera-only ones use the observation only.
"""

from policies.registry import BUILTIN_POLICIES, CHECKPOINT_PREFIX, make_policy, policy_label

__all__ = ["BUILTIN_POLICIES", "CHECKPOINT_PREFIX", "make_policy", "policy_label"]
