"""Policies by spec, for the command lines: a built-in name, or ``checkpoint:<path>`` of a trained planner."""

from __future__ import annotations

from policies.baselines import ConstantVelocityPolicy
from policies.checkpoint_policy import CheckpointPolicy
from policies.experts import IDMPolicy, PDMClosedPolicy

BUILTIN_POLICIES = {
    ConstantVelocityPolicy.name: ConstantVelocityPolicy,
    IDMPolicy.name: IDMPolicy,
    PDMClosedPolicy.name: PDMClosedPolicy,
}
CHECKPOINT_PREFIX = "checkpoint:"


def make_policy(spec: str):
    """The policy a spec names; the only place specs become policies, in the main process and in the workers.

    A spec is the name of a built-in policy, or ``checkpoint:<path>`` for a pretrain / ppo checkpoint
    (a missing, corrupt or wrong file raises rl_veteranad.common.checkpoint.CheckpointError, a ValueError).
    """
    if spec.startswith(CHECKPOINT_PREFIX):
        path = spec[len(CHECKPOINT_PREFIX):]
        if not path:
            raise ValueError(f"policy spec '{spec}' names no checkpoint; write checkpoint:<path of a .pt file>")
        return CheckpointPolicy(path)
    if spec not in BUILTIN_POLICIES:
        raise ValueError(f"unknown policy '{spec}'; built-in policies are {sorted(BUILTIN_POLICIES)}")
    return BUILTIN_POLICIES[spec]()


def policy_label(spec: str) -> str:
    """How a spec is shown in tables and records: a checkpoint by its path, a built-in policy by its name."""
    return spec[len(CHECKPOINT_PREFIX):] if spec.startswith(CHECKPOINT_PREFIX) else spec
