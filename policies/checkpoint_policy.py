"""A trained planner checkpoint as a driving policy for rl_veteranad.eval.evaluate (``--checkpoint PATH``).

``CheckpointPolicy(path)`` reads a "pretrain" or "ppo" checkpoint (rl_veteranad.common.checkpoint, weights only),
rebuilds its planner (rl_veteranad/model/planners.py: VeteranAD, or AgentsMLP for a checkpoint whose ``planner``
says so) from the checkpoint's own model config and anchors, and wraps it in the PPO actor
(policies.veteranad_actor.actor.make_actor).  It drives deterministically: the argmax mode with the mean refinement,

    plan = P_f[k] + delta_max * tanh(mu_k),    k = argmax S_f.

A pretrain checkpoint has no refinement head: the actor's is zero-initialized, so its plan is P_f[argmax S_f].
A ppo checkpoint also restores the actor's refinement head and log_std (``actor_state``) with the actor config
it was trained with (the ``actor`` section of its saved ``config``); ``actor_config`` is the one the policy drives with.

After each ``act``, ``last_modes`` holds what the plan was chosen from (for the episode videos' pictures and the
oracles): the M modes P_f (M, T, 3), the index of the chosen one and every mode's mean refined plan;
``last_perception`` what a VeteranAD planner perceived in the same forward pass: its detected agent boxes
(validity above DETECTION_THRESHOLD) and the BEV cells it classed vehicle, on its model config's ``bev`` grid
(None for AgentsMLP, which perceives nothing).  Both are None before the first ``act`` of an episode.

VeteranAD takes one camera rig (model config ``cameras``); ``check_observation_space`` refuses an env whose
observation does not carry it (e.g. env config ``cameras: null``) with one message naming both rigs.  AgentsMLP
reads only ``agents`` and ``ego_status`` (the images of an env that renders them are ignored); an env without
them is refused likewise.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from envs.labels import BEV_CLASSES
from rl_veteranad.model.config import BEVConfig
from rl_veteranad.model.heads import DETECTION_THRESHOLD
from rl_veteranad.model.planners import checkpoint_planner, planner_from_checkpoint
from policies.veteranad_actor.actor import actor_params, make_actor
from policies.veteranad_actor.checkpoint_state import load_heads_state
from policies.veteranad_actor.config import ActorConfig, load_policy_config
from policies.veteranad_actor.keys import ACTION_KEY, PACKED_KEY
from rl_veteranad.common.checkpoint import CheckpointError, load_checkpoint

CHECKPOINT_KINDS = ("pretrain", "ppo")
VEHICLE_CLASS = BEV_CLASSES.index("vehicle")  # the channel of bev_logits


class PlannedModes(NamedTuple):
    plans: np.ndarray  # (M, T, 3) float32 ego-frame P_f, before the refinement
    chosen: int  # the mode the executed plan refines
    refined: np.ndarray  # (M, T, 3) float32 each mode with the actor's mean refinement, P_f + delta_max tanh(mu)


class Perception(NamedTuple):
    """What a VeteranAD planner perceived in the forward pass its plan came from."""

    boxes: np.ndarray  # (D, 8) float32 the detected rows of its agent_boxes, ego frame
    vehicle_cells: np.ndarray  # (X_label, Y_label) bool: the BEV cells whose most likely class is vehicle
    grid: BEVConfig  # the model's BEV grid: vehicle_cells' first axis spans x_min..x_max, the second y_min..y_max


class ObservationMismatchError(ValueError):
    """The env's observation does not carry the keys and shapes the checkpoint's planner reads."""


class RigMismatchError(ObservationMismatchError):
    """The env's observation does not carry the camera rig the checkpoint's model was built for."""


class ActorPolicy:
    """A make_actor actor as a veteranad evaluate policy: the argmax mode with the mean refinement, one frame at a
    time; ``last_modes`` after each ``act``, and ``last_perception`` if the actor keeps the planner's perception."""

    def __init__(self, actor):
        self.actor = actor
        params = actor_params(actor)
        self.keys = params.input_keys
        # the grid of the planner's BEV cells, if the actor keeps its perception
        self.perception_grid: BEVConfig | None = params.model.cfg.bev if params.perception_keys else None
        self.last_modes: PlannedModes | None = None
        self.last_perception: Perception | None = None

    def reset(self, env) -> None:
        self.last_modes = None
        self.last_perception = None

    @torch.no_grad()
    def act(self, observation: dict, env=None) -> np.ndarray:
        batch = TensorDict({k: torch.as_tensor(np.asarray(observation[k]))[None] for k in self.keys},
                           batch_size=[1])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.actor(batch)
        # the actor's own outputs, not a second forward: the modes are exactly those the plan came from
        every_mode = torch.arange(out["mode_logits"].shape[-1])[None]
        refined = self.actor.build_dist_from_params(out).mean_plan(every_mode)[0]
        self.last_modes = PlannedModes(out["mode_plans"][0].numpy().astype(np.float32), int(out[PACKED_KEY][0, 0]),
                                       refined.numpy().astype(np.float32))
        if self.perception_grid is not None:
            boxes = out["agent_boxes"][0].numpy().astype(np.float32)
            self.last_perception = Perception(boxes[boxes[:, 7] > DETECTION_THRESHOLD],
                                              (out["bev_logits"][0].argmax(0) == VEHICLE_CLASS).numpy(),
                                              self.perception_grid)
        return out[ACTION_KEY][0].numpy().astype(np.float32)


class CheckpointPolicy(ActorPolicy):
    """Drives a pretrain or ppo checkpoint's planner deterministically, one frame at a time, on the CPU."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        checkpoint = load_checkpoint(self.path)
        self.kind = checkpoint["kind"]
        if self.kind not in CHECKPOINT_KINDS:
            raise CheckpointError(f"checkpoint {self.path} is a '{self.kind}' checkpoint; a policy needs a "
                                  f"{' or '.join(repr(k) for k in CHECKPOINT_KINDS)} one")
        self.planner = checkpoint_planner(checkpoint)
        try:
            model = planner_from_checkpoint(checkpoint)
        except (ValueError, KeyError, RuntimeError, TypeError) as error:
            raise CheckpointError(f"checkpoint {self.path}: its model cannot be rebuilt from its model_config, "
                                  f"anchors and model_state ({type(error).__name__}: {str(error)[:300]})") from error
        # a pretrain checkpoint's actor takes the defaults (its refinement is zero: P_f[argmax S_f])
        self.actor_config = self._ppo_actor_config(checkpoint) if self.kind == "ppo" else ActorConfig()
        super().__init__(make_actor(model, self.actor_config, keep_perception=True))
        if self.kind == "ppo":
            load_heads_state(actor_params(self.actor), checkpoint, "actor_state", f"ppo checkpoint {self.path}")
        self.actor.eval()
        self.model = model.eval()
        cams = getattr(model.cfg, "cameras", None)
        self.rig = (cams.num, cams.height, cams.width) if cams else None
        self._checked: set[int] = set()

    # ----------------------------------------------------------------- loading
    def _ppo_actor_config(self, checkpoint: dict) -> ActorConfig:
        try:
            return load_policy_config(checkpoint.get("config") or {})[0]
        except (ValueError, TypeError) as error:
            raise CheckpointError(f"checkpoint {self.path}: its saved actor config is not usable ({error})") from error

    # ------------------------------------------------------------------ checks
    def rig_text(self) -> str:
        N, H, W = self.rig
        return f"{N} cameras of {W}x{H} (model config cameras: num={N}, width={W}, height={H})"

    def check_observation_space(self, observation_space, env_config: dict | None = None,
                                where: str = "the env") -> None:
        """Refuse an observation space without the planner's keys and shapes (for VeteranAD its camera rig), in
        one message."""
        expected = self.model.observation_shapes
        spaces = getattr(observation_space, "spaces", None) or {}
        missing = [k for k in expected if k not in spaces]
        wrong = {k: tuple(spaces[k].shape) for k, shape in expected.items()
                 if k in spaces and tuple(spaces[k].shape) != shape}
        if not missing and not wrong:
            return
        found = f"lacks {missing}" if missing else "has " + ", ".join(
            f"{k} {shape} (expected {expected[k]})" for k, shape in wrong.items())
        if self.rig is None:
            inputs = ", ".join(f"{k} {shape}" for k, shape in expected.items())
            raise ObservationMismatchError(
                f"observation mismatch: checkpoint {self.path} ({self.planner} planner) reads {inputs}, but the "
                f"observation of {where} {found}; drive it in an env that gives them (the env config's "
                f"agents_max must equal the model config's agents)")
        cameras = (env_config or {}).get("cameras", "?")
        raise RigMismatchError(
            f"camera rig mismatch: checkpoint {self.path} takes {self.rig_text()}, but the observation of "
            f"{where} (env config cameras: {cameras!r}) {found}; drive it with the rig it was trained on "
            f"(e.g. the env override cameras=tiny, the default) or use a checkpoint built for this rig")

    # ------------------------------------------------------------------ policy
    def reset(self, env) -> None:
        super().reset(env)
        if id(env) not in self._checked:
            self.check_observation_space(env.observation_space, getattr(env, "config", None))
            self._checked.add(id(env))
