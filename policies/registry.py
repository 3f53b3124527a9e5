"""Built-in policies by name, for the command lines."""

from __future__ import annotations

from policies.baselines import ConstantVelocityPolicy
from policies.experts import IDMPolicy, PDMClosedPolicy

BUILTIN_POLICIES = {
    ConstantVelocityPolicy.name: ConstantVelocityPolicy,
    IDMPolicy.name: IDMPolicy,
    PDMClosedPolicy.name: PDMClosedPolicy,
}


def make_policy(name: str):
    if name not in BUILTIN_POLICIES:
        raise ValueError(f"unknown policy '{name}'; built-in policies are {sorted(BUILTIN_POLICIES)}")
    return BUILTIN_POLICIES[name]()
