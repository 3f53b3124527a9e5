"""The same actor on stored inputs: a collector's actor that writes what its learner reads (the Scene the
frozen perception saw, or the frozen planner's outputs), and the learner's actor that reads them."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.modules import ProbabilisticActor

from policies.veteranad_actor.actor import ActorParams, actor_params, observation_keys, probabilistic_actor
from policies.veteranad_actor.keys import EGO_STATUS_KEY, SCENE_KEY
from rl_veteranad.common.config import ConfigError
from rl_veteranad.model.perception import SCENE_STORED, Scene

STORED_SCENES_LACK_AGENTS = (
    "actor.refinement_agents reads agent boxes that the stored scenes (optim.cache_perception) do not keep: set "
    "optim.train=heads (the planner's outputs are stored with the boxes), optim.cache_perception=false, or "
    "actor.refinement_agents=0")


class StoredScenePlanning(nn.Module):
    """ActorParams on stored scenes (SCENE_KEY): VeteranAD's planning alone, with the same parameters; for the
    learner when the perception is frozen, so that it perceives each frame once per batch, not once per pass."""

    def __init__(self, params: ActorParams):
        super().__init__()
        if params.agents_from is not None:
            raise ConfigError(STORED_SCENES_LACK_AGENTS)
        self.params = params

    def forward(self, ego_status: torch.Tensor, *stored: torch.Tensor):
        model = self.params.model
        lead = ego_status.shape[:-1]
        tensors = {name: x.reshape((-1,) + x.shape[len(lead):]) for name, x in zip(SCENE_STORED, stored)}
        cams = model.cfg.cameras
        scene = Scene.from_stored(tensors, (cams.height, cams.width))
        flat_status = ego_status.reshape(-1, ego_status.shape[-1])
        out = self.params.with_head_inputs(model.plan(scene, flat_status) | {"F_BEV": scene.F_BEV},
                                           {EGO_STATUS_KEY: flat_status})
        return self.params.distribution_params({k: v.reshape(lead + v.shape[1:]) for k, v in out.items()})

class StoredPlanHeads(nn.Module):
    """ActorParams on stored planner outputs (PLAN_KEY): the heads alone, with the same parameters; for the learner
    when the planner is frozen whole (``optim.train: heads``), so that an update runs small MLPs only."""

    def __init__(self, params: ActorParams):
        super().__init__()
        self.params = params

    def forward(self, *stored: torch.Tensor):
        return self.params.distribution_params(dict(zip(self.params.plan_stored, stored)))

class StoringParams(nn.Module):
    """ActorParams that also write what a learner on stored inputs reads (``stored_names``: the Scene the
    perception saw, or the planner's outputs), for a collector whose learner reads them: the learner then runs no
    frame through what is frozen again.  The same parameters; what is stored is what the action was sampled from."""

    def __init__(self, params: ActorParams, key: str):
        super().__init__()
        self.params, self.key = params, key

    def forward(self, *observations):
        out = self.params.planned(observations, with_scene=self.key == SCENE_KEY or self.params.reads_bev)
        return (*self.params.distribution_params(out),
                *(out[name].detach() for name in stored_names(self.params, self.key)))


def stored_names(params: ActorParams, key: str) -> tuple[str, ...]:
    """What is stored under ``key``: the Scene's tensors (SCENE_KEY), or the planner outputs the heads read
    (PLAN_KEY: ``ActorParams.plan_stored``, with F_BEV's window around the ego, the ego status and the agent boxes
    (N x 8 floats) for heads that read them)."""
    return SCENE_STORED if key == SCENE_KEY else params.plan_stored

def storing_actor(actor: ProbabilisticActor, key: str) -> ProbabilisticActor:
    """The same policy (the same parameters, inputs and samples) writing each frame's stored inputs under ``key``
    (SCENE_KEY: as ``add_scenes`` would, 640 KB a frame of the tiny model; PLAN_KEY: 7 KB, 27 KB with F_BEV's
    window)."""
    params = actor_params(actor)
    return probabilistic_actor(StoringParams(params, key), params.input_keys,
                               (*params.perception_keys, *((key, name) for name in stored_names(params, key))),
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
    stored = [(key, name) for name in stored_names(params, key)]
    if key == SCENE_KEY:
        module, in_keys = StoredScenePlanning(params), ["ego_status", *stored]
    else:
        module, in_keys = StoredPlanHeads(params), stored
    return probabilistic_actor(module, in_keys, params.perception_keys, actor.module[-1].distribution_kwargs)
