"""The policy of python -m rl_veteranad.train.ppo and the roles it plays (docs/design.md 7).

Made from the --init checkpoint, from scratch, or from last.pt (``make_policy_*``: the planner, the actor and the
critic), saved as a ppo checkpoint (``ppo_checkpoint``), and held by the loop in the roles of ``Actors``: the
trained actor, the same policy as the learner reads it (on the stored inputs), the frozen reference (the initial
policy), and the collection actor the collectors and the val episodes run.  What the RL gradient reaches
(``freeze``, ``optim.train``, ``optim.frozen``) and what the learner reads in place of the observations
(``stored_inputs``) are decided here from the config.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import torch
from torch import nn

from policies.veteranad_actor.actor import actor_params
from policies.veteranad_actor.checkpoint_state import load_policy_state, policy_state
from policies.veteranad_actor.critic import make_actor_critic
from policies.veteranad_actor.keys import PLAN_KEY, SCENE_KEY
from policies.veteranad_actor.stored_inputs import STORED_SCENES_LACK_AGENTS, stored_input_actor, storing_actor
from rl_veteranad.common.checkpoint import CheckpointError, load_checkpoint
from rl_veteranad.common.config import ConfigError, as_plain_data
from rl_veteranad.data.anchors import AnchorsError, read_anchors
from rl_veteranad.model.planners import build_planner, check_planner_matches, planner_from_checkpoint
from rl_veteranad.train.config import PPOConfig


# ------------------------------------------------------------------ the policy, made and saved
def load_anchors_file(path: str | Path) -> torch.Tensor:
    """The run's ``anchors`` file (``rl_veteranad.data.anchors.read_anchors``: an anchors record, a checkpoint or a
    bare tensor); one it cannot use is a CheckpointError, which the PPO command reports like a bad --init."""
    try:
        return read_anchors(path)
    except AnchorsError as error:
        raise CheckpointError(f"{error} (anchors=null takes the --init checkpoint's)") from error


def make_policy_from_init(cfg: PPOConfig, init: str | Path):
    """The planner from the --init checkpoint (kind "pretrain" or "ppo"), refused if its planner, model config or
    anchors differ from the run's (``model``, ``anchors``); returns (model, actor, critic)."""
    checkpoint = load_checkpoint(init)
    if checkpoint["kind"] not in ("pretrain", "ppo"):
        raise CheckpointError(f"--init {init} is a '{checkpoint['kind']}' checkpoint; expected a pretrain or ppo one")
    anchors = checkpoint["anchors"] if cfg.anchors is None else load_anchors_file(cfg.anchors)
    model = build_planner(cfg.model, anchors)
    check_planner_matches(checkpoint, model, f"--init {init}")
    model.load_state_dict(checkpoint["model_state"])
    actor, critic = make_actor_critic(model, cfg)
    if checkpoint["kind"] == "ppo":  # a fine-tuned policy: its refinement head, log_std and value head too
        load_policy_state(actor, critic, checkpoint, f"--init {init}")
    return model, actor, critic


def make_policy_from_scratch(cfg: PPOConfig):
    """A randomly initialized planner of the ``model`` config (VeteranAD, or AgentsMLP for model=agents_mlp; no
    imitation) on the ``anchors`` file: PPO from scratch; returns (model, actor, critic).  The anchors are the only
    thing it takes from the demonstrations."""
    if cfg.anchors is None:
        raise CheckpointError("--init scratch needs the anchors to plan around: pass anchors=data/demos/anchors.pt "
                              "(K-means over the demonstrations, written by rl_veteranad.train.pretrain)")
    model = build_planner(cfg.model, load_anchors_file(cfg.anchors))
    actor, critic = make_actor_critic(model, cfg)
    return model, actor, critic


def make_policy_for_resume(cfg: PPOConfig, checkpoint: dict, where: str):
    """The planner, actor and critic of a ppo checkpoint (last.pt), refused if the run's model or anchors differ."""
    if "best_val" not in checkpoint:
        raise CheckpointError(f"{where} predates eval.best_by (it keeps only the best val PDMS, not its at-fault "
                              "rate), so --resume cannot go on ranking best.pt; start the run again from its --init")
    model = planner_from_checkpoint(checkpoint)
    actor, critic = make_actor_critic(model, cfg)
    load_policy_state(actor, critic, checkpoint)
    anchors = checkpoint["anchors"] if cfg.anchors is None else load_anchors_file(cfg.anchors)
    check_planner_matches(checkpoint, build_planner(cfg.model, anchors), where)
    return model, actor, critic


def reference_state(init: str, model: nn.Module, actor, critic) -> dict:
    """What the frozen reference policy is made of, kept in every checkpoint so a resumed run has it too.
    The weights are copies: ``state_dict()`` shares storage with the parameters the updates move in place."""
    return {"init": str(init), "model_state": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
            **policy_state(actor, critic)}


def ppo_checkpoint(cfg: PPOConfig, model, actor, critic, optimizer, scheduler, reference: dict, iteration: int,
                   frames: int, best: dict | None, val: dict | None = None) -> dict:
    """Everything ``--resume`` needs, and the policy for ``veteranad evaluate --checkpoint``; ``actor``: the trained
    actor; ``best``: what best.pt holds of its val (``ppo_val.best_scores``; None before the first val)."""
    return {"kind": "ppo", "planner": model.planner, "model_config": model.config,
            "model_state": {k: v.cpu() for k, v in model.state_dict().items()},
            "anchors": model.anchors.cpu().clone(), **policy_state(actor, critic),
            "optimizer_state": optimizer.state_dict(), "scheduler_state": scheduler.state_dict(),
            "iteration": iteration, "frames": frames, "best_val": best, "reference": reference,
            "config": as_plain_data(cfg), **({"val_metrics": val} if val is not None else {})}


# ------------------------------------------------------------- what the RL gradient reaches, what the learner reads
def check_aux(cfg: PPOConfig, model: nn.Module) -> None:
    if cfg.aux.coef > 0 and not hasattr(model, "perceive"):
        raise ConfigError(f"aux.coef={cfg.aux.coef} trains a perception on the rollouts' labels, but the "
                          f"{model.planner} planner perceives nothing: set aux.coef=0")


def check_stored_scenes(cfg: PPOConfig, model: nn.Module) -> None:
    """Refuse a refinement that reads agent boxes on a learner that reads stored scenes, which do not keep them."""
    if cfg.actor.refinement_agents and stored_inputs(cfg, model) == SCENE_KEY:
        raise ConfigError(STORED_SCENES_LACK_AGENTS)


def freeze(cfg: PPOConfig, model: nn.Module) -> None:
    """No gradients for the whole planner with ``optim.train: heads``, else for the named parts of VeteranAD
    (``optim.frozen``); a planner without them (AgentsMLP, which has no image encoder) trains whole."""
    parts = [model] if cfg.optim.train == "heads" else [getattr(model, name, None) for name in cfg.optim.frozen]
    for part in parts:
        if isinstance(part, nn.Module):
            for p in part.parameters():
                p.requires_grad_(False)


def stored_inputs(cfg: PPOConfig, model: nn.Module) -> str | None:
    """What the learner reads in place of the observations: the frozen planner's outputs (PLAN_KEY) with
    ``optim.train: heads``; with ``optim.cache_perception`` and a planner that perceives (VeteranAD), the scenes
    its frozen perception saw (SCENE_KEY), so that it perceives once per frame and batch instead of once per pass;
    else None (the observations themselves)."""
    if cfg.optim.train == "heads":
        return PLAN_KEY
    return SCENE_KEY if cfg.optim.cache_perception and hasattr(model, "perceive") else None


def collected_inputs(cfg: PPOConfig, model: nn.Module) -> str | None:
    """The ``stored_inputs`` the collectors send with each frame: the planner's outputs always (7 KB a frame),
    the scenes with ``collector.scenes`` (640 KB); None: the learner computes what it reads (``learner_perceives``)
    or reads the observations."""
    key = stored_inputs(cfg, model)
    return key if key == PLAN_KEY or key == SCENE_KEY and cfg.collector.scenes else None


def learner_perceives(cfg: PPOConfig, model: nn.Module) -> bool:
    """Whether the learner perceives the scenes it reads itself (``add_scenes``, once per frame and batch): it
    reads stored scenes (``stored_inputs``) that the collectors do not send (``collector.scenes: false``)."""
    return stored_inputs(cfg, model) == SCENE_KEY and not cfg.collector.scenes


# ------------------------------------------------------------------ the roles
def collects_with_a_copy(device: torch.device) -> bool:
    """Whether the collectors and the val episodes run a CPU copy of the trained actor: a learner off the CPU.  On
    the CPU they run the trained actor itself, whose parameters the local worker processes share."""
    return device.type != "cpu"


def collection_actor(trained, device: torch.device):
    """The actor the collectors and the val episodes run, on CPU as their envs: the trained actor itself when the
    learner is on the CPU, else a CPU copy of it that ``Actors.sync_collection`` refreshes."""
    return copy.deepcopy(trained).cpu() if collects_with_a_copy(device) else trained


def collector_policy(cfg: PPOConfig, collection):
    """The actor the collectors run: the collection actor, writing the ``collected_inputs`` beside its action."""
    key = collected_inputs(cfg, actor_params(collection).model)
    return collection if key is None else storing_actor(collection, key)


def learner_actor(cfg: PPOConfig, trained):
    """The actor the loss runs: the trained actor (its parameters) on the ``stored_inputs``, or on the
    observations where there are none."""
    key = stored_inputs(cfg, actor_params(trained).model)
    return trained if key is None else stored_input_actor(trained, key)


def frozen_copy(actor, reference: dict):
    """A deep copy of ``actor`` (its own planner) holding ``reference``'s weights (``reference_state``), no
    gradients."""
    frozen = copy.deepcopy(actor)
    for p in frozen.parameters():
        p.requires_grad_(False)
    params = actor_params(frozen)
    params.model.load_state_dict(reference["model_state"])
    params.load_state_dict(reference["actor_state"], strict=False)
    return frozen.eval()


def reference_actor(cfg: PPOConfig, trained, reference: dict):
    """The frozen reference policy, the initial one that the regularization pulls toward, reading what the
    learner reads (``learner_actor``)."""
    return learner_actor(cfg, frozen_copy(trained, reference))


@dataclasses.dataclass(frozen=True)
class Actors:
    """The one policy in each role the loop runs it in, each made for that role (``make_actors``).

    ``trained``: the actor whose parameters the optimizer moves, on the learner's device; checkpoints hold it.
    ``learner``: the same parameters reading what ``stored_inputs`` names (the stored scenes or planner outputs)
    in place of the observations: what the loss runs.
    ``reference``: the frozen initial policy (its own copy of the planner), on the learner's inputs too: the
    regularization's targets.
    ``collection``: what the collectors and the val episodes run, on the CPU: the trained actor itself, or (a
    learner off the CPU, ``collection_is_copy``) a copy that ``sync_collection`` refreshes after each update.
    ``collector_policy``: the collection actor writing the ``collected_inputs`` beside each action.
    ``learner_perceives``: the learner perceives the stored scenes it reads itself (``add_scenes``).
    """

    trained: nn.Module
    learner: nn.Module
    reference: nn.Module
    collection: nn.Module
    collector_policy: nn.Module
    collection_is_copy: bool
    learner_perceives: bool

    def sync_collection(self) -> None:
        """After an update: the trained actor's weights into the collection actor where it is a copy (the
        collector then takes them to its workers: ppo_faults.Collection.sync)."""
        if self.collection_is_copy:
            actor_params(self.collection).load_state_dict(actor_params(self.trained).state_dict())


def make_actors(cfg: PPOConfig, trained, reference: dict, device: torch.device) -> Actors:
    """The roles of ``trained`` (already on ``device``), and the frozen reference made of ``reference``."""
    collection = collection_actor(trained, device)
    return Actors(trained=trained, learner=learner_actor(cfg, trained),
                  reference=reference_actor(cfg, trained, reference), collection=collection,
                  collector_policy=collector_policy(cfg, collection), collection_is_copy=collects_with_a_copy(device),
                  learner_perceives=learner_perceives(cfg, actor_params(trained).model))
