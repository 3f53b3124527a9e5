"""AgentsMLP: a planner on the PRIVILEGED ``agents`` table (+ ``ego_status``), the PPO-from-scratch baseline.

    e_i           = MLP_agent(agent row i, normalized)                 one embedding per agent row
    pooled        = max over the VALID rows of e_i (zeros if none)     order-free, blind to padded rows
    scene_feature = MLP_scene([pooled, ego_status normalized])         (B, C)
    features_m    = MLP_mode([scene_feature, anchor_m / scale])        (B, M, C), per anchored plan
    scores_m      = Linear(features_m)                                 (B, M)
    trajectories  = the anchors (B, M, T, 3)

It returns the subset of VeteranAD's forward contract the PPO actor (policies/veteranad_actor/) reads, so the
same distribution runs on it: mode k over the M anchors, and the actor's refinement head on ``features`` gives
the learned delta (the trajectories themselves are the fixed anchors).  It reads no camera: in an env that
renders them the images are simply not among its ``observation_shapes``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import ClassVar, Literal

import torch
from torch import nn

from rl_veteranad.common.config import ConfigError, load_config
from rl_veteranad.model.config import BOX_FIELDS, EGO_STATUS_FIELDS, PLAN_FIELDS
from rl_veteranad.model.heads import MLP
from rl_veteranad.model.veteranad import ModelInputError, check_anchors

VALID = BOX_FIELDS - 1  # the last field of an agents row: 1 for a real agent, 0 for padding
AGENT_FEATURES = BOX_FIELDS  # x, y, cos heading, sin heading, length, width, vx, vy (valid is the mask)


def pool_agents(encoder: nn.Module, agents: torch.Tensor, position_scale: float, speed_scale: float) -> torch.Tensor:
    """agents (..., Q, 8) -> max over the valid rows of encoder(normalized row) (..., H), zeros if none."""
    valid = agents[..., VALID] > 0.5
    p, s = position_scale, speed_scale
    heading = agents[..., 2]
    # sizes are O(1) in metres already; the valid flag is the mask, not an input
    rows = torch.stack([agents[..., 0] / p, agents[..., 1] / p, heading.cos(), heading.sin(), agents[..., 3],
                        agents[..., 4], agents[..., 5] / s, agents[..., 6] / s], dim=-1)
    # torch.where, not a product: a padded row holding NaN must not leak into the output either
    rows = torch.where(valid[..., None], rows, torch.zeros_like(rows))
    embedded = encoder(rows).masked_fill(~valid[..., None], float("-inf"))
    return torch.where(valid.any(-1, keepdim=True), embedded.amax(-2), torch.zeros_like(embedded[..., 0, :]))


def normalized_ego_status(ego_status: torch.Tensor, speed_scale: float) -> torch.Tensor:
    """ego_status (..., 6) at O(1): speed and acceleration in speed_scale units, yaw rate and command as they are."""
    return torch.cat([ego_status[..., :2] / speed_scale, ego_status[..., 2:]], dim=-1)


@dataclass(frozen=True)
class AgentsMLPConfig:
    planner: Literal["agents_mlp"]  # which planner class the config describes (rl_veteranad/model/planners.py)
    agents: int  # rows of the agents table (the env's agents_max)
    modes: int  # M anchored plans
    steps: int  # T poses per plan
    channels: int  # C of scene_feature and of the per-mode features
    hidden: int  # hidden width of every MLP
    layers: int  # hidden layers of every MLP
    position_scale: float  # [m] positions enter the MLPs divided by this, so they work at O(1)
    speed_scale: float  # [m/s] likewise speeds (and accelerations, per second)

    def __post_init__(self):
        for key in ("agents", "modes", "steps", "channels", "hidden", "layers", "position_scale", "speed_scale"):
            if getattr(self, key) <= 0:
                raise ConfigError(f"config key 'model.{key}' must be > 0, got {getattr(self, key)}")


def load_agents_mlp_config(config: str | Path | dict | AgentsMLPConfig) -> AgentsMLPConfig:
    """A name under configs/model ("agents_mlp"), a YAML path, a plain mapping or a config."""
    return load_config(AgentsMLPConfig, config, "model")


class AgentsMLP(nn.Module):
    planner: ClassVar[str] = "agents_mlp"
    perception_keys: ClassVar[tuple[str, ...]] = ()  # it perceives nothing: it reads the true agents

    def __init__(self, config: AgentsMLPConfig, anchors: torch.Tensor):
        super().__init__()
        self.cfg = config
        self.config = asdict(config)  # plain data, for checkpoints
        self.register_buffer("anchors", check_anchors(anchors, config.modes, config.steps,
                                                      " from the model config (modes, steps); set modes / steps "
                                                      "to the anchor file's"))
        C, H = config.channels, config.hidden
        hidden = [H] * config.layers
        self.agent_encoder = MLP(AGENT_FEATURES, *hidden, H, activation=nn.GELU)
        self.scene_encoder = MLP(H + EGO_STATUS_FIELDS, *hidden, C, activation=nn.GELU)
        self.mode_encoder = MLP(C + config.steps * PLAN_FIELDS, *hidden, C, activation=nn.GELU)
        self.score = nn.Linear(C, 1)

    @classmethod
    def from_config(cls, model_cfg: str | Path | dict | AgentsMLPConfig, anchors: torch.Tensor) -> AgentsMLP:
        return cls(load_agents_mlp_config(model_cfg), anchors)

    @staticmethod
    def resolved_config(model_cfg: dict) -> dict:
        """A checkpoint's plain model config with every field it lacks at its default: the config it loads with."""
        return asdict(load_agents_mlp_config(model_cfg))

    @property
    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        """The observation keys it reads and the shape of one observation of each."""
        return {"agents": (self.cfg.agents, BOX_FIELDS), "ego_status": (EGO_STATUS_FIELDS,)}

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """batch: agents (B, Q, 8) ego-frame rows (x, y, heading, length, width, vx, vy, valid), ego_status
        (B, 6).  Returns trajectories (B, M, T, 3) = the anchors, scores (B, M) logits, features (B, M, C),
        scene_feature (B, C)."""
        self.check_batch(batch)
        p, s = self.cfg.position_scale, self.cfg.speed_scale
        pooled = pool_agents(self.agent_encoder, batch["agents"].float(), p, s)
        scene = self.scene_encoder(torch.cat([pooled, normalized_ego_status(batch["ego_status"].float(), s)], dim=-1))
        B, M = scene.shape[0], self.cfg.modes
        # a copy, not a view of the buffer: torchrl's collector writes into the policy's outputs in place
        anchors = self.anchors.expand(B, -1, -1, -1).clone()
        plans = torch.cat([anchors[..., :2] / p, anchors[..., 2:]], dim=-1).flatten(-2)
        features = self.mode_encoder(torch.cat([scene[:, None].expand(B, M, -1), plans], dim=-1))
        return {"trajectories": anchors, "scores": self.score(features).squeeze(-1), "features": features,
                "scene_feature": scene}

    def check_batch(self, batch: dict[str, torch.Tensor]) -> None:
        missing = [k for k in self.observation_shapes if k not in batch]
        if missing:
            raise ModelInputError(f"batch lacks {missing}; AgentsMLP reads the privileged agents table and "
                                  "ego_status, each with a leading batch dimension")
        B = batch["ego_status"].shape[0] if batch["ego_status"].ndim == 2 else None
        for key, shape in self.observation_shapes.items():
            if B is None or tuple(batch[key].shape) != (B, *shape):
                raise ModelInputError(f"{key} has shape {tuple(batch[key].shape)}, expected (B, "
                                      f"{', '.join(map(str, shape))}); the "
                                      f"model is built for agents={self.cfg.agents} rows (env agents_max)")
        if not torch.isfinite(batch["ego_status"]).all():
            raise ModelInputError("ego_status holds NaN or infinite values; fix the observation or drop the sample")
