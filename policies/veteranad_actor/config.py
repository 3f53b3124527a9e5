"""The ``actor:`` and ``critic:`` sections of configs/ppo.yaml, typed."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from rl_veteranad.common.config import ConfigError, from_dict, load_yaml


@dataclass
class ActorConfig:
    temperature: float = 1.0                 # mode logits are S_f / temperature
    init_sigma: float = 0.3                  # initial std of u (pre-tanh, in units of delta_max)
    delta_max: float | list[float] = field(default_factory=lambda: [1.0, 0.5, 0.05])  # [m, m, rad] on x, y, heading
    refinement_hidden: int = 64              # hidden width of the refinement head (0: a single linear layer)
    mode_residual_hidden: int = 64           # hidden width of the residual on the mode logits (0: one linear layer)
    refinement_bev: int = 0                  # 0: the refinement reads Q_traj alone; > 0: also F_BEV's cells around
                                             # the ego (actor.refinement_window), embedded to this width
    # [m] those cells: behind the ego, ahead of it, to either side.  Where a lane lies relative to the ego, and so
    # how far a plan must bend back to it: the pose probe (benchmarks/pose_probe.py) reads the lateral offset to
    # the lane from these cells, not from Q_traj
    refinement_window: list[float] = field(default_factory=lambda: [4.0, 16.0, 8.0])
    # > 0: the refinement also reads the ego status (speed, acceleration, yaw rate, the driving command), embedded to
    # this width.  The planner's modes barely answer the command (a left-turn command moves them by centimetres), so
    # without it the heads cannot tell a roundabout's exits or an intersection's turns apart
    refinement_status: int = 0
    # > 0: the residual on the mode logits also reads the ego status, embedded (on its own) to this width.  The
    # planner's scores pick a right-turn anchor at a roundabout exit the route does not take while the command says
    # left, a switch the refinement's few metres cannot undo; a mode choice that reads the command can learn not to
    # (with guidance.mode_weight > 0)
    mode_residual_status: int = 0
    # > 0: the residual on the mode logits also reads F_BEV's cells in actor.refinement_window, on its own embedding
    # of this width.  Trained toward the expert's mode on the status alone, it chose faster modes on the highway and
    # collided twice as often; the window shows it the car ahead and the lanes beside (one seed: it collided as often)
    mode_residual_bev: int = 0
    # > 0: the refinement also reads a set of agent boxes (actor.refinement_agents_from), each row embedded and the
    # rows max-pooled to this width.  Before its intersection collisions the status recipe's refinement barely
    # brakes where the expert stops for crossing traffic, which the F_BEV window in front of the ego may not show
    refinement_agents: int = 0
    # detected: the planner's own agent boxes (its agent decoder; each weighed by its validity probability), a
    # deployable input | privileged: the env's privileged ``agents`` observation, a diagnosis (if the refinement yields
    # with the true agents and not with the detected ones, the perception is the gap), not a camera-only policy
    refinement_agents_from: Literal["detected", "privileged"] = "detected"
    compile: bool = False                    # plan with VeteranAD.compiled_planning where no gradient is taken

    def __post_init__(self):
        if not self.temperature > 0:
            raise ConfigError(f"actor.temperature must be > 0, got {self.temperature}")
        if not self.init_sigma > 0:
            raise ConfigError(f"actor.init_sigma must be > 0, got {self.init_sigma}")
        if isinstance(self.delta_max, (int, float)):
            self.delta_max = [float(self.delta_max)] * 3
        if len(self.delta_max) != 3 or not all(d > 0 for d in self.delta_max):
            raise ConfigError(f"actor.delta_max must be 3 positive bounds (x, y, heading), got {self.delta_max}")
        behind, ahead, side = self.refinement_window if len(self.refinement_window) == 3 else (0, 0, 0)
        if not (behind >= 0 and ahead > 0 and side > 0):
            raise ConfigError("actor.refinement_window must be [behind, ahead, side] in metres, behind >= 0 and the "
                              f"others > 0, got {self.refinement_window}")
        for name in ("refinement_hidden", "mode_residual_hidden", "refinement_bev", "refinement_status",
                     "mode_residual_status", "mode_residual_bev", "refinement_agents"):
            if getattr(self, name) < 0:
                raise ConfigError(f"actor.{name} must be >= 0, got {getattr(self, name)}")

@dataclass
class CriticConfig:
    hidden: int = 64                         # value MLP hidden width
    inputs: Literal["scene_feature", "privileged", "both"] = "privileged"  # CRITIC_INPUTS

    def __post_init__(self):
        if self.hidden <= 0:
            raise ConfigError(f"critic.hidden must be > 0, got {self.hidden}")

def load_policy_config(config: Any = None) -> tuple[ActorConfig, CriticConfig]:
    """The ``actor:`` and ``critic:`` sections of a PPO config: a typed config (rl_veteranad.train.config), a YAML
    path, a plain mapping (a checkpoint's saved config; keys it lacks take the defaults), or None for defaults."""
    if isinstance(getattr(config, "actor", None), ActorConfig):
        return config.actor, config.critic
    data = load_yaml(Path(config)) if isinstance(config, (str, Path)) else (config or {})
    return tuple(from_dict(cls, {**asdict(cls()), **(data.get(name) or {})}, name)
                 for name, cls in (("actor", ActorConfig), ("critic", CriticConfig)))
