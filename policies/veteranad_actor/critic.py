"""The critic: a ValueOperator on the scene feature or the env's privileged state, and the actor-critic pair."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import ProbabilisticActor, ValueOperator

from envs.driving_env import PRIVILEGED_STATE_FIELDS
from policies.veteranad_actor.actor import actor_params, make_actor, observation_keys, run_planner
from policies.veteranad_actor.config import CriticConfig, load_policy_config
from policies.veteranad_actor.keys import CRITIC_INPUTS, FEATURE_KEY, VALUE_KEY
from rl_veteranad.model.agents_mlp import AGENT_FEATURES, normalized_ego_status, pool_agents
from rl_veteranad.model.config import EGO_STATUS_FIELDS
from rl_veteranad.model.heads import MLP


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

def make_actor_critic(model: nn.Module, config: str | Path | dict | None = None
                      ) -> tuple[ProbabilisticActor, ValueOperator]:
    """Actor and critic sharing ``model``, from configs/ppo.yaml's actor/critic sections."""
    actor_cfg, critic_cfg = load_policy_config(config)
    return make_actor(model, actor_cfg), make_critic(model, critic_cfg)
