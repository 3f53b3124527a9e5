"""Policies by spec, for the command lines: a built-in name, ``checkpoint:<path>`` of a trained planner, or an
oracle on a checkpoint's modes (policies.oracles): ``oracle-mode:<path>``, ``oracle-choice:<path>``,
``oracle-refine[@DX,DY,DHEADING]:<path>``, ``oracle-driven-refine[@DX,DY,DHEADING]:<path>``.
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

from policies.baselines import ConstantVelocityPolicy
from policies.checkpoint_policy import CheckpointPolicy
from policies.experts import IDMPolicy, PDMClosedPolicy
from policies.oracles import LEARNED_REFINEMENT, OraclePolicy

BUILTIN_POLICIES = {
    ConstantVelocityPolicy.name: ConstantVelocityPolicy,
    IDMPolicy.name: IDMPolicy,
    PDMClosedPolicy.name: PDMClosedPolicy,
}
CHECKPOINT_PREFIX = "checkpoint:"
ORACLE_PREFIX = "oracle"
ORACLE_VARIANTS = ("oracle-mode", "oracle-choice", "oracle-refine", "oracle-driven-refine")
UNBOUNDED_ORACLES = {"oracle-mode": "it does not refine", "oracle-choice": "it refines as the checkpoint learned"}
ORACLE_FORMS = ("oracle-mode:<checkpoint path>, oracle-choice:<checkpoint path> (the nearest mode with the "
                "checkpoint's own refinement), oracle-refine:<checkpoint path> (within the checkpoint's actor "
                "delta_max), oracle-refine@DX,DY,DHEADING:<checkpoint path> (within DX m, DY m, DHEADING rad, "
                "e.g. oracle-refine@2,2,0.2:runs/pretrain/best.pt) or oracle-driven-refine[@DX,DY,DHEADING]:"
                "<checkpoint path> (the checkpoint's argmax mode refined so)")
# '@' and ',' are no glob characters (brackets are: zsh refuses an unmatched one), and a path may hold '@' or ':'
ORACLE_SPEC = re.compile(r"(?P<variant>[^@:]*)(?:@(?P<bounds>[^:]*))?(?::(?P<path>.*))?", re.DOTALL)


class OracleSpec(NamedTuple):
    variant: str  # one of ORACLE_VARIANTS
    bounds: tuple[float, float, float] | None  # the refining oracles', in m, m, rad; None: the checkpoint's delta_max
    path: str  # the checkpoint


def parse_oracle_spec(spec: str) -> OracleSpec:
    """An oracle spec's parts; ValueError naming what is wrong, with the right forms."""
    parts = ORACLE_SPEC.fullmatch(spec)  # every string matches: the parts are checked here, one at a time
    variant, bounds, path = parts["variant"], parts["bounds"], parts["path"]

    def bad(problem: str) -> ValueError:
        return ValueError(f"policy spec '{spec}': {problem}; write {ORACLE_FORMS}")

    if variant not in ORACLE_VARIANTS:
        raise bad(f"unknown oracle '{variant}' (the oracles are {list(ORACLE_VARIANTS)})")
    if not path:
        raise bad("it names no checkpoint")
    if bounds is None:
        return OracleSpec(variant, None, path)
    if variant in UNBOUNDED_ORACLES:
        raise bad(f"{variant} takes no bounds, since {UNBOUNDED_ORACLES[variant]}")
    try:
        values = tuple(float(value) for value in bounds.split(","))
    except ValueError:
        values = ()
    if len(values) != 3:
        raise bad(f"the bounds '{bounds}' are not three comma-separated numbers (x, y, heading)")
    if not all(math.isfinite(value) and value >= 0 for value in values):
        raise bad(f"the bounds '{bounds}' must be finite and >= 0")
    return OracleSpec(variant, values, path)


def make_policy(spec: str):
    """The policy a spec names; the only place specs become policies, in the main process and in the workers.

    A spec is the name of a built-in policy, ``checkpoint:<path>`` for a pretrain / ppo checkpoint (a missing,
    corrupt or wrong file raises rl_veteranad.common.checkpoint.CheckpointError, a ValueError), or an oracle on
    such a checkpoint (ORACLE_FORMS; a malformed one raises ValueError).
    """
    if spec.startswith(CHECKPOINT_PREFIX):
        path = spec[len(CHECKPOINT_PREFIX):]
        if not path:
            raise ValueError(f"policy spec '{spec}' names no checkpoint; write checkpoint:<path of a .pt file>")
        return CheckpointPolicy(path)
    if spec.startswith(ORACLE_PREFIX):
        oracle = parse_oracle_spec(spec)
        policy = CheckpointPolicy(oracle.path)
        if oracle.variant == "oracle-mode":
            return OraclePolicy(policy)
        if oracle.variant == "oracle-choice":
            return OraclePolicy(policy, LEARNED_REFINEMENT)
        return OraclePolicy(policy, policy.actor_config.delta_max if oracle.bounds is None else oracle.bounds,
                            mode="driven" if oracle.variant == "oracle-driven-refine" else "nearest")
    if spec not in BUILTIN_POLICIES:
        raise ValueError(f"unknown policy '{spec}'; built-in policies are {sorted(BUILTIN_POLICIES)}, the others "
                         f"checkpoint:<path> or an oracle: {ORACLE_FORMS}")
    return BUILTIN_POLICIES[spec]()


def policy_label(spec: str) -> str:
    """How a spec is shown in tables and records: a checkpoint by its path, a built-in policy by its name, an
    oracle by its whole spec (its variant, bounds and path; never a plain checkpoint's label)."""
    return spec[len(CHECKPOINT_PREFIX):] if spec.startswith(CHECKPOINT_PREFIX) else spec
