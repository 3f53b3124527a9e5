"""The actor: the heads on a planner's outputs (ActorParams) and its torchrl ProbabilisticActor."""

from __future__ import annotations

import math

import torch
from tensordict.nn import InteractionType, TensorDictModule
from torch import nn
from torchrl.modules import ProbabilisticActor

from policies.veteranad_actor.config import ActorConfig
from policies.veteranad_actor.distribution import AnchoredModeRefinement
from policies.veteranad_actor.keys import (
    ACTION_KEY,
    DIST_KEYS,
    EGO_STATUS_KEY,
    EGO_WINDOW_KEY,
    FEATURE_KEY,
    HEAD_AGENTS_KEY,
    LOG_PROB_KEY,
    PACKED_KEY,
    PLAN_STORED,
    TRUE_AGENTS_KEY,
)
from rl_veteranad.common.config import ConfigError
from rl_veteranad.model.heads import MLP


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

def ego_window(bev, window: list[float]) -> tuple[slice, slice]:
    """The (x, y) index slices on the F_BEV grid of the model config's ``bev`` (x_min, y_min, resolution) of
    ``window`` (actor.refinement_window: metres behind the ego, ahead of it, to either side), the ego at the
    frame's origin.  A window past the grid is refused."""
    behind, ahead, side = window
    if -behind < bev.x_min or ahead > bev.x_max or -side < bev.y_min or side > bev.y_max:
        raise ValueError(f"actor.refinement_window={list(window)} reaches past F_BEV's grid (x {bev.x_min} to "
                         f"{bev.x_max} m, y {bev.y_min} to {bev.y_max} m): choose a window inside it")
    cell = lambda metres, low: int(round((metres - low) / bev.resolution))  # noqa: E731
    return (slice(cell(-behind, bev.x_min), cell(ahead, bev.x_min)),
            slice(cell(-side, bev.y_min), cell(side, bev.y_min)))


class EgoBEV(nn.Module):
    """F_BEV's cells in ``window`` around the ego (``window``: (..., C, X, Y) -> (..., C, x, y)), flattened and
    embedded (..., width): what the refinement reads of where the ego is on its road, beside each mode's Q_traj."""

    def __init__(self, model_cfg, width: int, window: list[float]):
        super().__init__()
        self.rows, self.columns = ego_window(model_cfg.bev, window)
        cells = (self.rows.stop - self.rows.start) * (self.columns.stop - self.columns.start)
        inputs = model_cfg.channels * cells
        self.embed = nn.Sequential(nn.LayerNorm(inputs), nn.Linear(inputs, width), nn.GELU())

    def window(self, F_BEV: torch.Tensor) -> torch.Tensor:
        return F_BEV[..., self.rows, self.columns]

    def forward(self, window: torch.Tensor) -> torch.Tensor:
        return self.embed(window.flatten(-3))


# [m, m, -, -, m, m, m/s, m/s] an agent row's x, y, cos and sin of its heading, length, width, vx, vy, brought to
# about one
AGENT_SCALE = (10.0, 10.0, 1.0, 1.0, 5.0, 2.0, 10.0, 10.0)


class AgentSet(nn.Module):
    """Agent boxes (..., N, 8), rows as the env's agent_boxes (x, y, heading, length, width, vx, vy, validity in
    [0, 1]) -> (..., width): each row embedded, weighed by its validity and max-pooled over the rows (PointNet's
    symmetric function), so neither the rows' order nor the empty ones count; no agent at all gives 0.  What the
    refinement reads of the traffic it may have to yield to."""

    def __init__(self, width: int):
        super().__init__()
        self.register_buffer("scale", torch.tensor(AGENT_SCALE), persistent=False)
        self.embed = nn.Sequential(nn.Linear(len(AGENT_SCALE), width), nn.GELU(), nn.Linear(width, width), nn.ReLU())

    def forward(self, boxes: torch.Tensor) -> torch.Tensor:
        heading = boxes[..., 2:3]
        fields = torch.cat([boxes[..., :2], heading.cos(), heading.sin(), boxes[..., 3:7]], dim=-1) / self.scale
        return (self.embed(fields) * boxes[..., 7:8]).amax(dim=-2)


def status_embedding(model: nn.Module, width: int) -> nn.Module | None:
    """The observed ego status (speed, acceleration, yaw rate, command) -> (..., width); None for width 0."""
    return (nn.Sequential(nn.Linear(model.observation_shapes[EGO_STATUS_KEY][-1], width), nn.GELU()) if width
            else None)


def beside_every_mode(features: torch.Tensor, embedded: tuple[torch.Tensor, ...]) -> torch.Tensor:
    """Each mode's Q_traj (..., M, C) with the same scene-wide embeddings (..., W_i) beside it:
    (..., M, C + sum W_i)."""
    return torch.cat([features, *(e[..., None, :].expand(features.shape[:-1] + e.shape[-1:]) for e in embedded)],
                     dim=-1)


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
    True)``).  What the heads read of the planner is ``plan_stored``, so they also run on stored planner outputs."""

    def __init__(self, model: nn.Module, config: ActorConfig, perception_keys: tuple[str, ...] = ()):
        super().__init__()
        self.model = model
        self.perception_keys = perception_keys
        self.temperature = config.temperature
        self.compiled = config.compile
        steps = model.anchors.shape[-2]
        for name in ("refinement_bev", "mode_residual_bev"):
            if getattr(config, name) and not hasattr(model.cfg, "bev"):
                raise ConfigError(f"actor.{name}={getattr(config, name)} reads F_BEV, which this planner "
                                  f"({type(model).__name__}) does not make: set actor.{name}=0")
        self.agents_from = config.refinement_agents_from if config.refinement_agents else None
        if self.agents_from == "detected" and "agent_boxes" not in model.perception_keys:
            raise ConfigError(f"actor.refinement_agents={config.refinement_agents} with refinement_agents_from="
                              f"detected reads the planner's agent boxes, which {type(model).__name__} does not "
                              "detect: set actor.refinement_agents_from=privileged or actor.refinement_agents=0")
        self.refinement = ResidualHead(model.cfg.channels + config.refinement_bev + config.refinement_status
                                       + config.refinement_agents, config.refinement_hidden, (steps, 3))
        self.log_std = nn.Parameter(torch.full((steps, 3), math.log(config.init_sigma)))
        # registered last: its parameters come after those of checkpoints saved before it (MODE_RESIDUAL)
        self.mode_residual = ResidualHead(model.cfg.channels + config.mode_residual_bev + config.mode_residual_status,
                                          config.mode_residual_hidden, ())
        self.ego_bev = (EgoBEV(model.cfg, config.refinement_bev, config.refinement_window) if config.refinement_bev
                        else None)
        self.ego_status = status_embedding(model, config.refinement_status)
        self.mode_status = status_embedding(model, config.mode_residual_status)
        self.mode_bev = (EgoBEV(model.cfg, config.mode_residual_bev, config.refinement_window)
                         if config.mode_residual_bev else None)
        self.agent_set = AgentSet(config.refinement_agents) if config.refinement_agents else None

    @property
    def reads_bev(self) -> bool:
        """Whether distribution_params reads the planner's F_BEV beside PLAN_STORED (actor.refinement_bev,
        actor.mode_residual_bev: the same window)."""
        return self.ego_bev is not None or self.mode_bev is not None

    @property
    def reads_status(self) -> bool:
        """Whether distribution_params reads the ego status beside the planner's outputs (actor.refinement_status,
        actor.mode_residual_status)."""
        return self.ego_status is not None or self.mode_status is not None

    @property
    def plan_stored(self) -> tuple[str, ...]:
        """The planner outputs distribution_params reads, as stored planner outputs hold them (PLAN_KEY):
        PLAN_STORED, F_BEV's window around the ego (EGO_WINDOW_KEY) if ``reads_bev``, the ego status if
        ``reads_status``, the agent boxes the refinement reads (HEAD_AGENTS_KEY) if ``actor.refinement_agents``."""
        return (PLAN_STORED + ((EGO_WINDOW_KEY,) if self.reads_bev else ())
                + ((EGO_STATUS_KEY,) if self.reads_status else ()) + ((HEAD_AGENTS_KEY,) if self.agents_from else ()))

    @property
    def input_keys(self) -> list[str]:
        """The observation keys the actor reads: the planner's (``observation_keys``), then the true agents if the
        refinement reads them (``actor.refinement_agents_from: privileged``) and the planner does not."""
        keys = observation_keys(self.model)
        return keys + ([TRUE_AGENTS_KEY] if self.agents_from == "privileged" and TRUE_AGENTS_KEY not in keys else [])

    def with_head_inputs(self, out: dict[str, torch.Tensor], observed: dict[str, torch.Tensor] | None = None
                         ) -> dict[str, torch.Tensor]:
        """A planner's outputs with what the heads read beside them: F_BEV's window around the ego (EGO_WINDOW_KEY)
        if ``reads_bev``, the ``observed`` ego status if ``reads_status``, and the agent boxes the refinement reads
        (HEAD_AGENTS_KEY: the planner's detections, or the observed true agents) if ``actor.refinement_agents``."""
        out = out | {EGO_WINDOW_KEY: (self.ego_bev or self.mode_bev).window(out["F_BEV"])} if self.reads_bev else out
        out = out | {EGO_STATUS_KEY: observed[EGO_STATUS_KEY]} if self.reads_status else out
        if self.agents_from is None:
            return out
        agents = out["agent_boxes"].detach() if self.agents_from == "detected" else observed[TRUE_AGENTS_KEY]
        return out | {HEAD_AGENTS_KEY: agents}

    def planned(self, observations: tuple[torch.Tensor, ...], with_scene: bool) -> dict[str, torch.Tensor]:
        """The planner's outputs on ``observations`` (``input_keys`` order; ``run_planner``; ``with_scene``: the
        Scene's tensors too), with what the heads read beside them (``with_head_inputs``)."""
        planner_keys = observation_keys(self.model)
        out = run_planner(self.model, *observations[:len(planner_keys)], with_scene=with_scene,
                          compiled=self.compiled)
        return self.with_head_inputs(out, dict(zip(self.input_keys, observations)))

    def forward(self, *observations):
        return self.distribution_params(self.planned(observations, with_scene=self.reads_bev))

    @staticmethod
    def embedded(out: dict[str, torch.Tensor], bev: nn.Module | None, status: nn.Module | None
                 ) -> tuple[torch.Tensor, ...]:
        """A head's scene-wide inputs beside Q_traj: the window around the ego and the ego status, embedded by
        ``bev`` and ``status`` (either may be None: not read)."""
        return (((bev(out[EGO_WINDOW_KEY]),) if bev is not None else ())
                + ((status(out[EGO_STATUS_KEY]),) if status is not None else ()))

    def distribution_params(self, out: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        """The planner's outputs (``plan_stored`` at least) -> DIST_KEYS, the scene feature and the
        perception_keys outputs."""
        scale = self.log_std.exp().expand(out["scores"].shape[:-1] + self.log_std.shape)
        logits = out["scores"] / self.temperature + self.mode_residual(
            beside_every_mode(out["features"], self.embedded(out, self.mode_bev, self.mode_status)))
        refinement_inputs = self.embedded(out, self.ego_bev, self.ego_status) + (
            (self.agent_set(out[HEAD_AGENTS_KEY]),) if self.agent_set is not None else ())
        return (logits, out["trajectories"], self.refinement(beside_every_mode(out["features"], refinement_inputs)),
                scale, out["scene_feature"].detach(), *(out[k].detach() for k in self.perception_keys))

def make_actor(model: nn.Module, config: ActorConfig | None = None, keep_perception: bool = False
               ) -> ProbabilisticActor:
    """The ProbabilisticActor: the observation keys it reads (``ActorParams.input_keys``: the planner's, and the
    true agents for a refinement that reads them) -> ``packed_action`` (stored for PPO), ``action``
    (the executed plan, (…, 8, 3) ego frame) and ``sample_log_prob``.  Exploration
    (``set_exploration_type(RANDOM)``) samples; the default / DETERMINISTIC interaction takes the argmax mode with
    the mean refinement.

    ``keep_perception`` also writes the planner's ``perception_keys`` outputs (VeteranAD's agent_boxes and
    bev_logits) from the same forward, for a driving policy's pictures; PPO leaves them out, since they would
    fill every collected frame."""
    config = config or ActorConfig()
    perception_keys = tuple(model.perception_keys) if keep_perception else ()
    params = ActorParams(model, config, perception_keys)
    return probabilistic_actor(params, params.input_keys, perception_keys,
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

def actor_params(actor: ProbabilisticActor) -> ActorParams:
    """The ActorParams module inside a make_actor actor, or inside the wrappers of policies.veteranad_actor.
    stored_inputs (storing_actor, stored_input_actor), which hold it as ``params``: the heads, log_std, the
    planner."""
    module = actor.module[0].module
    return module if isinstance(module, ActorParams) else module.params
