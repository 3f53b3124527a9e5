"""The VeteranAD RL policy (docs/design.md section 7): one distribution over a packed (mode, refinement) action.

The planner is VeteranAD or any other of rl_veteranad/model/planners.py (AgentsMLP on the privileged ``agents``): the
actor reads the planner's own ``observation_shapes`` keys and its forward's scores, trajectories, features and
scene_feature, so one actor, critic and PPO loop serve them all.

Action semantics.  VeteranAD gives M refined trajectories P_f (B, M, T, 3) and their logits S_f (B, M).  The
actor samples

    k     ~ Categorical(logits = S_f / temperature + r)   r = ResidualHead(Q_traj) per mode, zero at initialization
    u     ~ Normal(mu_k, sigma)                     mu = ResidualHead(Q_traj), zero at initialization
    delta = delta_max * tanh(u)                     bounded, per waypoint coordinate (x, y, heading)
    plan  = P_f[k] + delta                          the env's "action", ego frame (T, 3)

and stores the PACKED sample ``packed_action`` (..., 1 + T*3) = [k, delta.flatten()].  The distribution
``AnchoredModeRefinement`` evaluates

    log_prob(packed) = log Categorical(k) + sum log N(atanh(delta / delta_max) | mu_k, sigma) - log|d delta / d u|

on the STORED mode k: PPO's re-evaluation never re-samples the mode, so the importance ratio is exactly 1
before any update (chaining two probabilistic modules re-samples the mode; docs/design.md section 7: ratio 0.73).

torchrl wiring (``make_actor``): a ``ProbabilisticActor`` with out_keys ``["packed_action", "action"]``.  The
distribution is built with ``with_plan=True``, so its sample / mode / deterministic_sample return the pair
(packed, plan) that fills both keys, and ``log_prob(packed, plan=None)`` ignores the plan.  The log-prob is
written to ``"sample_log_prob"``.  ClipPPOLoss picks the first sample key, ``packed_action``, as its action key
(``actor.dist_sample_keys[0]``), so the loss evaluates the stored (mode, delta).

Critic (``make_critic``, ``critic.inputs``): a ``ValueOperator``, one of
- ``scene_feature``: a value MLP on the actor's VeteranAD scene feature (Q_traj averaged over the modes), which
  the actor writes beside its distribution params (detached).  It never runs the trunk: a second VeteranAD forward
  per value, as a critic with its own pass over the trunk needs, tripled the learner's cost (measured: GAE on 256
  frames + 256 next frames plus the loss's value calls, ~10 s of a ~50 s iteration on two cores), and its gradients
  would move the planner.  GAE needs V of the "next" observations, which the collector never ran the actor on:
  ``add_next_scene_features`` copies them from the following frame (next[t] == obs[t+1] within an episode) and
  runs the trunk only where an episode ended or the batch was cut.
- ``privileged``: an asymmetric critic (Pinto et al. 2018; CaRL's "value measurements") on what the simulator
  knows and the cameras do not: the true ``agents`` table, ``ego_status`` and ``privileged_state`` (the route
  ahead in the ego frame, route progress, time left, the last step's sub-scores; env config
  ``privileged_state: true``).  The actor stays camera-only; the critic is needed in training only, where the
  env has the state anyway, and it needs no trunk pass for the "next" values.
- ``both``: the privileged inputs and the scene feature.

Stored inputs (``storing_actor`` / ``stored_input_actor``): the collectors' actor can write, beside its action,
what a learner that keeps part of the policy frozen reads in place of the cameras, and the learner runs the same
parameters on it: the Scene the frozen perception saw (SCENE_KEY; the learner runs the planning) or the frozen
planner's outputs P_f, S_f, Q_traj and the scene feature (PLAN_KEY, ``optim.train: heads``; the learner runs the
mode residual, the refinement head and log_std, small MLPs: RAD-2's scorer over a frozen generator, ResiP's bounded
residual over a frozen policy).  ``ActorConfig.compile`` plans with ``VeteranAD.compiled_planning`` wherever no
gradient is taken (the collectors, the val episodes).

For the PPO loop: VeteranAD's input checks are data-dependent, so torch.vmap cannot run the critic; build the
advantage with ``GAE(..., value_network=critic, deactivate_vmap=True)`` (ClipPPOLoss's default estimator uses
vmap).  Pass ``auto_register_policy_transforms=False`` to torchrl's Collector (the actor needs no InitTracker).
Re-evaluating a batch of B frames reproduces the collected (B=1) log-probs to float rounding (~1e-6 in the log
ratio); frame by frame it is bit-exact (tests/test_veteranad_actor.py).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torch.distributions import Categorical, Distribution, constraints
from torchrl.modules import ProbabilisticActor, ValueOperator

from envs.driving_env import PRIVILEGED_STATE_FIELDS
from rl_veteranad.common.checkpoint import CheckpointError
from rl_veteranad.common.config import ConfigError, from_dict, load_yaml
from rl_veteranad.model.agents_mlp import AGENT_FEATURES, normalized_ego_status, pool_agents
from rl_veteranad.model.config import EGO_STATUS_FIELDS
from rl_veteranad.model.heads import MLP
from rl_veteranad.model.perception import SCENE_STORED, Scene

PACKED_KEY = "packed_action"
ACTION_KEY = "action"
LOG_PROB_KEY = "sample_log_prob"
VALUE_KEY = "state_value"
DIST_KEYS = ("mode_logits", "mode_plans", "delta_loc", "delta_scale")
FEATURE_KEY = "scene_feature"  # written by the actor beside DIST_KEYS, read by the critic
SCENE_KEY = "scene"  # a batch's stored perception (add_scenes, storing_actor), read by stored_input_actor
PLAN_KEY = "planner"  # a batch's stored planner outputs (storing_actor), read by stored_input_actor
PLAN_STORED = ("trajectories", "scores", "features", "scene_feature")  # P_f, S_f, Q_traj and the scene feature:
#                                                                         all the actor reads of a planner
STORED_INPUTS = {SCENE_KEY: SCENE_STORED, PLAN_KEY: PLAN_STORED}
MODE_RESIDUAL = "mode_residual"  # ActorParams' residual on the mode logits, absent from checkpoints before it
PRIVILEGED_KEYS = ("agents", "ego_status", "privileged_state")  # the env's true state, for the critic only
CRITIC_INPUTS = {"scene_feature": (FEATURE_KEY,), "privileged": PRIVILEGED_KEYS,
                 "both": (*PRIVILEGED_KEYS, FEATURE_KEY)}
_EDGE = 1e-6  # samples are kept |delta| <= (1 - _EDGE) delta_max so atanh stays finite


class ActionError(ValueError):
    """A packed action the distribution cannot evaluate; the message says what is wrong."""


# ------------------------------------------------------------------ config
@dataclass
class ActorConfig:
    temperature: float = 1.0                 # mode logits are S_f / temperature
    init_sigma: float = 0.3                  # initial std of u (pre-tanh, in units of delta_max)
    delta_max: float | list[float] = field(default_factory=lambda: [1.0, 0.5, 0.05])  # [m, m, rad] on x, y, heading
    refinement_hidden: int = 64              # hidden width of the refinement head (0: a single linear layer)
    mode_residual_hidden: int = 64           # hidden width of the residual on the mode logits (0: one linear layer)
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
        for name in ("refinement_hidden", "mode_residual_hidden"):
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


# ------------------------------------------------------------------ the distribution
class AnchoredModeRefinement(Distribution):
    """Mode k ~ Categorical(mode_logits), delta = delta_max tanh(u), u ~ N(delta_loc[k], delta_scale).

    mode_logits (..., M); mode_plans P_f (..., M, T, 3); delta_loc mu (..., M, T, 3) in pre-tanh units;
    delta_scale sigma (..., T, 3) or broadcastable; delta_max (3,) or (T, 3).  The event is the packed action
    (1 + T*3,) = [k, delta.flatten()].  With ``with_plan`` the sampling methods return (packed, plan) with
    plan = P_f[k] + delta (..., T, 3), for a torchrl module with two out_keys.
    """

    arg_constraints: ClassVar[dict] = {}
    has_rsample = False

    def __init__(self, mode_logits: torch.Tensor, mode_plans: torch.Tensor, delta_loc: torch.Tensor,
                 delta_scale: torch.Tensor, delta_max: torch.Tensor | list | float = 1.0, with_plan: bool = False,
                 validate_args: bool | None = None):
        M = mode_logits.shape[-1]
        if mode_plans.shape[-3] != M or delta_loc.shape != mode_plans.shape:
            raise ActionError(f"mode_plans {tuple(mode_plans.shape)} and delta_loc {tuple(delta_loc.shape)} must "
                              f"both be (..., M={M}, T, 3) for mode_logits {tuple(mode_logits.shape)}")
        self.mode_logits, self.mode_plans, self.delta_loc = mode_logits, mode_plans, delta_loc
        self.T, self.F = mode_plans.shape[-2:]
        self.delta_scale = delta_scale.expand(mode_logits.shape[:-1] + (self.T, self.F))
        self.delta_max = torch.as_tensor(delta_max, dtype=mode_plans.dtype, device=mode_plans.device).expand(
            self.T, self.F)
        self.with_plan = with_plan
        self.categorical = Categorical(logits=mode_logits)
        super().__init__(batch_shape=mode_logits.shape[:-1], event_shape=torch.Size([1 + self.T * self.F]),
                         validate_args=False)

    @property
    def support(self):
        return constraints.real_vector

    # --- packing
    def pack(self, mode: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
        return torch.cat([mode.to(delta.dtype)[..., None], delta.flatten(-2)], dim=-1)

    def unpack(self, packed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """packed (..., 1 + T*3) -> mode (...) long, delta (..., T, 3); refuses a wrong shape, mode or bound."""
        n = 1 + self.T * self.F
        if not isinstance(packed, torch.Tensor) or packed.shape[-1:] != (n,):
            got = tuple(packed.shape) if isinstance(packed, torch.Tensor) else type(packed).__name__
            raise ActionError(f"packed action has shape {got}, expected (..., {n}) = [mode, delta (T={self.T}, "
                              f"{self.F}) flattened]; pass the stored '{PACKED_KEY}', not the executed plan")
        raw_mode, delta = packed[..., 0], packed[..., 1:].unflatten(-1, (self.T, self.F))
        mode = raw_mode.round().long()
        M = self.mode_logits.shape[-1]
        if not torch.equal(mode.to(raw_mode.dtype), raw_mode) or (mode < 0).any() or (mode >= M).any():
            raise ActionError(f"packed action mode index must be an integer in [0, {M}), got values "
                              f"{raw_mode.flatten()[:8].tolist()}")
        if not torch.isfinite(delta).all() or (delta.abs() > self.delta_max).any():
            worst = (delta.abs() / self.delta_max).nan_to_num(float("inf")).max().item()
            raise ActionError(f"packed action delta lies outside the bound +-delta_max={self.delta_max[0].tolist()} "
                              f"(largest |delta| / delta_max = {worst:.3g}); it cannot come from this policy")
        return mode, delta

    def _gather(self, x: torch.Tensor, mode: torch.Tensor) -> torch.Tensor:
        """x (..., M, T, 3), mode (...) -> (..., T, 3)."""
        index = mode[..., None, None, None].expand(mode.shape + (1, self.T, self.F))
        return x.expand(mode.shape + x.shape[-3:]).gather(-3, index).squeeze(-3)

    def _output(self, mode: torch.Tensor, delta: torch.Tensor):
        packed = self.pack(mode, delta)
        if not self.with_plan:
            return packed
        return packed, self._gather(self.mode_plans, mode) + delta

    # --- sampling
    def _squash(self, u: torch.Tensor) -> torch.Tensor:
        return self.delta_max * torch.tanh(u).clamp(-1 + _EDGE, 1 - _EDGE)

    @torch.no_grad()
    def sample(self, sample_shape: torch.Size | tuple = ()):
        sample_shape = torch.Size(sample_shape)
        if not (torch.isfinite(self.mode_logits).all() and torch.isfinite(self.delta_loc).all()):
            # a diverged policy: mode 0 unrefined, whose log-prob is NaN, so that the loss reports the divergence
            # (the training loop skips the step) rather than the sampler failing on it; torchrl's PPO loss samples
            # for its entropy exactly when the analytic one is not finite
            mode = torch.zeros(sample_shape + self.batch_shape, dtype=torch.long, device=self.mode_logits.device)
            return self._output(mode, torch.zeros(mode.shape + (self.T, self.F), dtype=self.delta_loc.dtype,
                                                  device=self.delta_loc.device))
        mode = self.categorical.sample(sample_shape)
        loc, scale = self._gather(self.delta_loc, mode), self.delta_scale.expand(mode.shape + (self.T, self.F))
        u = loc + scale * torch.randn_like(loc)
        return self._output(mode, self._squash(u))

    @property
    def deterministic_sample(self):
        """The argmax mode with the mean refinement (delta_max tanh(mu_k))."""
        mode = self.mode_logits.argmax(-1)
        return self._output(mode, self._squash(self._gather(self.delta_loc, mode)).detach())

    @property
    def mode(self):
        return self.deterministic_sample

    def mean_plan(self, mode: torch.Tensor | None = None) -> torch.Tensor:
        """Mode k's plan with the mean refinement, P_f[k] + delta_max tanh(mu_k) (..., T, 3), differentiable in P_f
        and mu (``deterministic_sample`` detaches the refinement): what a BC regularization (the argmax mode, the
        default) and the expert guidance (the mode nearest the expert plan) pull on."""
        mode = self.mode_logits.argmax(-1) if mode is None else mode
        return self._gather(self.mode_plans + self.delta_max * torch.tanh(self.delta_loc), mode)

    @property
    def mean(self):
        return self.deterministic_sample

    # --- densities
    def log_prob(self, value: torch.Tensor, plan: torch.Tensor | None = None) -> torch.Tensor:
        """log p(k) + log p(delta | k) of the STORED packed action; ``plan`` (the executed plan) is ignored."""
        mode, delta = self.unpack(value)
        ratio = (delta / self.delta_max).clamp(-1 + _EDGE, 1 - _EDGE)
        u = torch.atanh(ratio)
        loc = self._gather(self.delta_loc, mode)
        scale = self.delta_scale.expand(mode.shape + (self.T, self.F))
        gaussian = -((u - loc) ** 2) / (2 * scale**2) - scale.log() - 0.5 * math.log(2 * math.pi)
        log_det = torch.log(self.delta_max) + torch.log1p(-ratio**2)  # d delta / du = delta_max (1 - tanh^2)
        return self.categorical.log_prob(mode) + (gaussian - log_det).sum((-2, -1))

    def entropy(self) -> torch.Tensor:
        """H(k) + E_k[H(delta | k)]; the squash term E[log|d delta/du|] is taken at u = mu_k (an estimate)."""
        gaussian = (self.delta_scale.log() + 0.5 * math.log(2 * math.pi * math.e)).sum((-2, -1))
        tanh_mu = torch.tanh(self.delta_loc)
        log_det = (torch.log(self.delta_max) + torch.log1p(-(tanh_mu**2).clamp(max=1 - _EDGE))).sum((-2, -1))
        return self.categorical.entropy() + gaussian + (self.categorical.probs * log_det).sum(-1)


def nearest_modes(mode_plans: torch.Tensor, plan: torch.Tensor) -> torch.Tensor:
    """The index (...) of the mode of ``mode_plans`` (..., M, T, 3) whose (x, y) waypoints lie nearest ``plan``'s
    (..., T, 3), on average: the mode an expert plan labels."""
    return torch.linalg.vector_norm(mode_plans[..., :2] - plan[..., None, :, :2], dim=-1).mean(-1).argmin(-1)


# ------------------------------------------------------------------ modules
class ResidualHead(nn.Module):
    """Q_traj (..., M, C) -> (..., M, *shape); the last layer is zero, so the output is 0 at initialization: the
    refinement mu (shape (T, 3), pre-tanh) and the residual on the mode logits (shape ())."""

    def __init__(self, channels: int, hidden: int, shape: tuple[int, ...]):
        super().__init__()
        self.shape = shape
        net = MLP(channels, *([hidden] if hidden else []), math.prod(shape), activation=nn.GELU)
        # out is registered before net, so the parameters come in the order of saved optimizer states
        self.out = net[-1]
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.net = net

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features).view(*features.shape[:-1], *self.shape)


def observation_keys(model: nn.Module) -> list[str]:
    """The observation keys a planner reads (rl_veteranad/model/planners.py), in its forward's argument order."""
    return list(model.observation_shapes)


def run_planner(model: nn.Module, *observations: torch.Tensor, with_scene: bool = False,
                compiled: bool = False) -> dict[str, torch.Tensor]:
    """A planner on its observations (``observation_keys(model)`` order) with any leading batch shape (none,
    (B,), (B, T), ...); ``with_scene`` (VeteranAD): also the tensors of the Scene it perceived (SCENE_STORED), by
    their names; ``compiled`` (VeteranAD): its planning compiled (``VeteranAD.compiled_planning``)."""
    shapes = model.observation_shapes
    first = observations[0]
    lead = first.shape[:first.ndim - len(next(iter(shapes.values())))]
    batch = {k: x.reshape((-1,) + x.shape[x.ndim - len(shape):]) for (k, shape), x in zip(shapes.items(), observations)}
    if with_scene or compiled and hasattr(model, "perceive"):
        scene, perception = model.perceive(batch)
        out = {**perception, **model.plan(scene, batch["ego_status"], compiled)}
        out |= scene.stored() if with_scene else {}
    else:
        out = model(batch)
    return {k: v.reshape(lead + v.shape[1:]) for k, v in out.items()}


class ActorParams(nn.Module):
    """Observations -> the distribution params: mode logits S_f / temperature + the mode residual, P_f, mu, sigma;
    then the scene feature and the planner's outputs named in ``perception_keys`` (``make_actor(keep_perception=
    True)``).  What the heads read of the planner is PLAN_STORED, so they also run on stored planner outputs."""

    def __init__(self, model: nn.Module, config: ActorConfig, perception_keys: tuple[str, ...] = ()):
        super().__init__()
        self.model = model
        self.perception_keys = perception_keys
        self.temperature = config.temperature
        self.compiled = config.compile
        steps = model.anchors.shape[-2]
        self.refinement = ResidualHead(model.cfg.channels, config.refinement_hidden, (steps, 3))
        self.log_std = nn.Parameter(torch.full((steps, 3), math.log(config.init_sigma)))
        # registered last: its parameters come after those of checkpoints saved before it (MODE_RESIDUAL)
        self.mode_residual = ResidualHead(model.cfg.channels, config.mode_residual_hidden, ())

    def forward(self, *observations):
        return self.distribution_params(run_planner(self.model, *observations, compiled=self.compiled))

    def distribution_params(self, out: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """The planner's outputs (PLAN_STORED at least) -> DIST_KEYS, the scene feature and the perception_keys
        outputs."""
        scale = self.log_std.exp().expand(out["scores"].shape[:-1] + self.log_std.shape)
        logits = out["scores"] / self.temperature + self.mode_residual(out["features"])
        return (logits, out["trajectories"], self.refinement(out["features"]), scale,
                out["scene_feature"].detach(), *(out[k].detach() for k in self.perception_keys))


class StoredScenePlanning(nn.Module):
    """ActorParams on stored scenes (SCENE_KEY): VeteranAD's planning alone, with the same parameters; for the
    learner when the perception is frozen, so that it perceives each frame once per batch, not once per pass."""

    def __init__(self, params: ActorParams):
        super().__init__()
        self.params = params

    def forward(self, ego_status: torch.Tensor, *stored: torch.Tensor):
        model = self.params.model
        lead = ego_status.shape[:-1]
        tensors = {name: x.reshape((-1,) + x.shape[len(lead):]) for name, x in zip(SCENE_STORED, stored)}
        cams = model.cfg.cameras
        scene = Scene.from_stored(tensors, (cams.height, cams.width))
        out = model.plan(scene, ego_status.reshape(-1, ego_status.shape[-1]))
        return self.params.distribution_params({k: v.reshape(lead + v.shape[1:]) for k, v in out.items()})


class StoredPlanHeads(nn.Module):
    """ActorParams on stored planner outputs (PLAN_KEY): the heads alone, with the same parameters; for the learner
    when the planner is frozen whole (``optim.train: heads``), so that an update runs small MLPs only."""

    def __init__(self, params: ActorParams):
        super().__init__()
        self.params = params

    def forward(self, *stored: torch.Tensor):
        return self.params.distribution_params(dict(zip(PLAN_STORED, stored)))


class StoringParams(nn.Module):
    """ActorParams that also write what a learner on stored inputs reads (STORED_INPUTS[key]: the Scene the
    perception saw, or the planner's outputs), for a collector whose learner reads them: the learner then runs no
    frame through what is frozen again.  The same parameters; what is stored is what the action was sampled from."""

    def __init__(self, params: ActorParams, key: str):
        super().__init__()
        self.params, self.key = params, key

    def forward(self, *observations):
        out = run_planner(self.params.model, *observations, with_scene=self.key == SCENE_KEY,
                          compiled=self.params.compiled)
        return (*self.params.distribution_params(out), *(out[name].detach() for name in STORED_INPUTS[self.key]))


def storing_actor(actor: ProbabilisticActor, key: str) -> ProbabilisticActor:
    """The same policy (the same parameters, inputs and samples) writing each frame's stored inputs under ``key``
    (SCENE_KEY: as ``add_scenes`` would, 640 KB a frame of the tiny model; PLAN_KEY: 7 KB)."""
    params = actor_params(actor)
    return probabilistic_actor(StoringParams(params, key), observation_keys(params.model),
                               (*params.perception_keys, *((key, name) for name in STORED_INPUTS[key])),
                               actor.module[-1].distribution_kwargs)


@torch.no_grad()
def add_scenes(batch: TensorDictBase, actor: ProbabilisticActor, chunk: int = 32) -> None:
    """Write each frame's perceived Scene (``SCENE_KEY``: the tensors of ``Scene.stored``) into a collected batch,
    for ``stored_input_actor(actor, SCENE_KEY)``; VeteranAD's perception runs once per frame, ``chunk`` frames at
    a time (on 256 frames, two threads: 1.5 s in chunks of 8-32, 2.5 s in chunks of 64, whose activations outgrow
    the caches; the same scenes to the bit)."""
    model = actor_params(actor).model
    keys = observation_keys(model)
    flat = batch.reshape(-1)
    parts = [model.perceive({k: part[k] for k in keys})[0].stored() for part in flat.split(chunk)]
    for name in SCENE_STORED:
        values = torch.cat([part[name] for part in parts])
        batch.set((SCENE_KEY, name), values.reshape(batch.shape + values.shape[1:]))


def stored_input_actor(actor: ProbabilisticActor, key: str) -> ProbabilisticActor:
    """The same policy (the same parameters) reading the stored inputs under ``key`` instead of the cameras: the
    planning on stored scenes (SCENE_KEY, with ego_status), or the heads on stored planner outputs (PLAN_KEY)."""
    params = actor_params(actor)
    stored = [(key, name) for name in STORED_INPUTS[key]]
    if key == SCENE_KEY:
        module, in_keys = StoredScenePlanning(params), ["ego_status", *stored]
    else:
        module, in_keys = StoredPlanHeads(params), stored
    return probabilistic_actor(module, in_keys, params.perception_keys, actor.module[-1].distribution_kwargs)


class ValueHead(nn.Module):
    """scene_feature (..., C) -> V(s) (..., 1)."""

    def __init__(self, channels: int, config: CriticConfig):
        super().__init__()
        self.net = nn.Sequential(nn.LayerNorm(channels), *MLP(channels, config.hidden, 1, activation=nn.GELU))

    def forward(self, scene_feature: torch.Tensor) -> torch.Tensor:
        return self.net(scene_feature)


class PrivilegedValueHead(nn.Module):
    """(agents (..., Q, 8), ego_status (..., 6), privileged_state (..., S)[, scene_feature (..., C)]) -> V(s)
    (..., 1): the agents pooled over their valid rows (as AgentsMLP), the state fields divided by their typical
    magnitudes (PRIVILEGED_STATE_FIELDS), the scene feature (``scene_channels`` > 0) layer-normed."""

    POSITION_SCALE, SPEED_SCALE = 32.0, 10.0  # [m], [m/s]: as the planners' position_scale and speed_scale

    def __init__(self, config: CriticConfig, scene_channels: int = 0):
        super().__init__()
        H = config.hidden
        self.agent_encoder = MLP(AGENT_FEATURES, H, H, activation=nn.GELU)
        self.register_buffer("state_scale", torch.tensor(list(PRIVILEGED_STATE_FIELDS.values())), persistent=False)
        self.scene_norm = nn.LayerNorm(scene_channels) if scene_channels else None
        width = H + EGO_STATUS_FIELDS + len(PRIVILEGED_STATE_FIELDS) + scene_channels
        self.net = MLP(width, H, H, 1, activation=nn.GELU)

    def forward(self, agents: torch.Tensor, ego_status: torch.Tensor, privileged_state: torch.Tensor,
                scene_feature: torch.Tensor | None = None) -> torch.Tensor:
        parts = [pool_agents(self.agent_encoder, agents.float(), self.POSITION_SCALE, self.SPEED_SCALE),
                 normalized_ego_status(ego_status.float(), self.SPEED_SCALE),
                 privileged_state.float() / self.state_scale]
        if self.scene_norm is not None:
            parts.append(self.scene_norm(scene_feature))
        return self.net(torch.cat(parts, dim=-1))


@torch.no_grad()
def add_next_scene_features(batch: TensorDictBase, actor: ProbabilisticActor, chunk: int = 64) -> None:
    """Write ("next", scene_feature) of a collected batch (..., time), so that GAE can value the next states.

    Within an episode the next observation is the following frame's, so its feature is copied from there; where
    an episode ended (done) or the batch ends, the trunk runs on the next observation (batched, ``chunk`` at a
    time).  The copied features were computed by the same weights (the collector's policy) as the run ones.
    """
    feature = batch[FEATURE_KEY]
    next_feature = torch.empty_like(feature)
    next_feature[..., :-1, :] = feature[..., 1:, :]
    run = batch["next", "done"].squeeze(-1).clone()
    run[..., -1] = True
    if run.any():
        model = actor_params(actor).model
        keys = observation_keys(model)
        observations = batch["next"][run].select(*keys)
        next_feature[run] = torch.cat([
            run_planner(model, *(part[k] for k in keys))["scene_feature"]
            for part in observations.split(chunk)])
    batch["next", FEATURE_KEY] = next_feature


def make_actor(model: nn.Module, config: ActorConfig | None = None, keep_perception: bool = False
               ) -> ProbabilisticActor:
    """The ProbabilisticActor: the planner's observation keys -> ``packed_action`` (stored for PPO), ``action`` (the executed
    plan, (…, 8, 3) ego frame) and ``sample_log_prob``.  Exploration (``set_exploration_type(RANDOM)``) samples;
    the default / DETERMINISTIC interaction takes the argmax mode with the mean refinement.

    ``keep_perception`` also writes the planner's ``perception_keys`` outputs (VeteranAD's agent_boxes and
    bev_logits) from the same forward, for a driving policy's pictures; PPO leaves them out, since they would
    fill every collected frame."""
    config = config or ActorConfig()
    perception_keys = tuple(model.perception_keys) if keep_perception else ()
    return probabilistic_actor(ActorParams(model, config, perception_keys), observation_keys(model), perception_keys,
                               {"delta_max": torch.tensor(config.delta_max), "with_plan": True})


def probabilistic_actor(params: nn.Module, in_keys: list, written: tuple, distribution_kwargs: dict
                        ) -> ProbabilisticActor:
    """The ProbabilisticActor over ``params`` (a module writing DIST_KEYS, the scene feature and the ``written``
    keys: perception outputs, a scene) and the AnchoredModeRefinement of ``distribution_kwargs`` (delta_max,
    with_plan)."""
    module = TensorDictModule(params, in_keys=in_keys, out_keys=[*DIST_KEYS, FEATURE_KEY, *written])
    return ProbabilisticActor(
        module,
        in_keys=list(DIST_KEYS),
        out_keys=[PACKED_KEY, ACTION_KEY],
        distribution_class=AnchoredModeRefinement,
        distribution_kwargs=distribution_kwargs,
        return_log_prob=True,
        log_prob_keys=[LOG_PROB_KEY],
        default_interaction_type=InteractionType.DETERMINISTIC,
    )


def make_critic(model: nn.Module, config: CriticConfig | None = None) -> ValueOperator:
    """The critic on ``config.inputs`` (CRITIC_INPUTS), writing ``state_value`` (…, 1)."""
    config = config or CriticConfig()
    if config.inputs == "scene_feature":
        head = ValueHead(model.cfg.channels, config)
    else:
        head = PrivilegedValueHead(config, model.cfg.channels if config.inputs == "both" else 0)
    return ValueOperator(head, in_keys=list(CRITIC_INPUTS[config.inputs]), out_keys=[VALUE_KEY])


def critic_reads_scene_feature(critic: ValueOperator) -> bool:
    """Whether GAE needs ("next", scene_feature) from ``add_next_scene_features``."""
    return FEATURE_KEY in critic.in_keys


def critic_reads_privileged_state(critic_config: CriticConfig) -> bool:
    """Whether the training envs must give the ``privileged_state`` observation (env privileged_state: true)."""
    return "privileged_state" in CRITIC_INPUTS[critic_config.inputs]


def actor_params(actor: ProbabilisticActor) -> ActorParams:
    """The ActorParams module inside a make_actor, stored_input_actor or storing_actor actor (the heads, log_std,
    the planner)."""
    module = actor.module[0].module
    return module.params if isinstance(module, (StoredScenePlanning, StoredPlanHeads, StoringParams)) else module


def make_actor_critic(model: nn.Module, config: str | Path | dict | None = None
                      ) -> tuple[ProbabilisticActor, ValueOperator]:
    """Actor and critic sharing ``model``, from configs/ppo.yaml's actor/critic sections."""
    actor_cfg, critic_cfg = load_policy_config(config)
    return make_actor(model, actor_cfg), make_critic(model, critic_cfg)


# ------------------------------------------------------------------ the heads' state in checkpoints
def heads_state(module: nn.Module) -> dict:
    """A state dict without the shared planner (``model.*``): refinement head, log_std and mode residual, or the
    value head."""
    return {k: v.detach().cpu().clone() for k, v in module.state_dict().items() if not k.startswith("model.")}


def policy_state(actor: ProbabilisticActor, critic: ValueOperator) -> dict:
    return {"actor_state": heads_state(actor_params(actor)), "critic_state": heads_state(critic.module)}


def load_heads_state(module: nn.Module, checkpoint: dict, key: str, where: str) -> None:
    """Load a ppo checkpoint's ``actor_state`` (refinement head, log_std, mode residual) or ``critic_state`` (value
    head) into the make_actor / make_critic ``module``; the shared planner (``model.*``) is loaded on its own.  An
    actor_state saved before the mode residual existed loads with the residual at zero."""
    if key not in checkpoint:
        raise CheckpointError(f"{where} lacks {key!r}; it was not written by rl_veteranad.train.ppo")
    try:
        missing, unexpected = module.load_state_dict(checkpoint[key], strict=False)
    except RuntimeError as error:
        raise CheckpointError(f"{where}: its {key} does not fit the actor/critic ({str(error)[:300]}); use the "
                              "actor/critic config it was saved with") from error
    missing = [k for k in missing if not k.startswith("model.")]
    residual = [k for k in missing if k.startswith(MODE_RESIDUAL + ".")]
    if residual and len(residual) == sum(k.startswith(MODE_RESIDUAL + ".") for k in module.state_dict()):
        # saved before the mode residual existed: a zero residual is the policy it saved
        nn.init.zeros_(module.mode_residual.out.weight)
        nn.init.zeros_(module.mode_residual.out.bias)
        missing = [k for k in missing if k not in residual]
    if missing or unexpected:
        raise CheckpointError(f"{where}: its {key} does not fit the actor/critic (missing {missing}, unexpected "
                              f"{unexpected}); use the actor/critic config it was saved with")


def load_policy_state(actor: ProbabilisticActor, critic: ValueOperator, checkpoint: dict,
                      where: str = "the checkpoint") -> None:
    load_heads_state(actor_params(actor), checkpoint, "actor_state", where)
    load_heads_state(critic.module, checkpoint, "critic_state", where)
