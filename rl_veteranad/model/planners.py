"""The planner networks the PPO actor runs on, by name: VeteranAD (cameras) and AgentsMLP (privileged agents).

A model config names its planner with the key ``planner`` (configs/model/agents_mlp.yaml); a config without it
is VeteranAD's (configs/model/tiny.yaml, paper.yaml).  A checkpoint records its planner under the top-level
key ``planner``; one without it (written before AgentsMLP existed, or by rl_veteranad.train.pretrain) holds VeteranAD.

Every planner has ``planner`` (its name), ``config`` (plain data), ``cfg.channels`` (C of its features),
``anchors`` (M, T, 3), ``observation_shapes`` (observation key -> shape of one observation), a forward
returning ``scores``, ``trajectories``, ``features`` and ``scene_feature`` (policies/veteranad_actor/), and
``perception_keys``, the further outputs of that forward that show what it perceived (VeteranAD's agent_boxes
and bev_logits; none for AgentsMLP).
"""

from __future__ import annotations

from pathlib import Path

import torch

from rl_veteranad.model.agents_mlp import AgentsMLP
from rl_veteranad.common.checkpoint import CheckpointError, check_matches, load_checkpoint
from rl_veteranad.common.config import ConfigError, load_yaml
from rl_veteranad.model.veteranad import VeteranAD

PLANNERS = {cls.planner: cls for cls in (VeteranAD, AgentsMLP)}
DEFAULT_PLANNER = VeteranAD.planner


def planner_class(name: str):
    if name not in PLANNERS:
        raise ConfigError(f"unknown planner {name!r} (model config key 'planner'); known planners: "
                          f"{sorted(PLANNERS)}")
    return PLANNERS[name]


def build_planner(model_cfg: str | Path | dict, anchors: torch.Tensor):
    """A fresh planner from a model config: a name under configs/model ("tiny", "agents_mlp"), a YAML path, or a
    plain mapping; its ``planner`` key picks the class."""
    data = load_yaml(model_cfg, "model") if isinstance(model_cfg, (str, Path)) else model_cfg
    return planner_class(data.get("planner", DEFAULT_PLANNER)).from_config(data, anchors)


def checkpoint_planner(checkpoint: dict) -> str:
    return checkpoint.get("planner", DEFAULT_PLANNER)


def planner_from_checkpoint(checkpoint: dict):
    """The checkpoint's planner: its class, model config (``resolved_config``: a field it lacks at the value it
    predates, not at today's default), anchors and weights."""
    cls = planner_class(checkpoint_planner(checkpoint))
    model = cls.from_config(cls.resolved_config(checkpoint["model_config"]), checkpoint["anchors"])
    model.load_state_dict(checkpoint["model_state"])
    return model


def check_planner_matches(checkpoint: dict, model, where: str) -> None:
    """Refuse a checkpoint of another planner, model config or anchors than the run's ``model``; a field the
    checkpoint's config lacks (it predates the field) counts at the value it was built with, as the checkpoint
    loads (``resolved_config``)."""
    saved = checkpoint_planner(checkpoint)
    if saved != model.planner:
        raise CheckpointError(f"{where} holds a {saved!r} planner, but the run's model config builds "
                              f"{model.planner!r}; pass model=<the model config it was trained with>")
    resolved = planner_class(saved).resolved_config(checkpoint["model_config"])
    check_matches({**checkpoint, "model_config": resolved}, model.config, model.anchors, where)


def model_from_checkpoint(path: str | Path, kind: str | None = "pretrain"):
    """The planner of a checkpoint file (rl_veteranad.common.checkpoint): its class, config, anchors and weights."""
    return planner_from_checkpoint(load_checkpoint(path, kind=kind))
