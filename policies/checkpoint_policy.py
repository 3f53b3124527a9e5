"""A trained VeteranAD checkpoint as a driving policy for envs.evaluate (``--checkpoint PATH``).

``CheckpointPolicy(path)`` reads a "pretrain" or "ppo" checkpoint (rl_veteranad.checkpoint, weights only),
rebuilds VeteranAD from the checkpoint's own model config and anchors, and wraps it in the PPO actor
(policies.veteranad_actor.make_actor).  It drives deterministically: the argmax mode with the mean refinement,

    plan = P_f[k] + delta_max * tanh(mu_k),    k = argmax S_f.

A pretrain checkpoint has no refinement head: the actor's is zero-initialized, so its plan is P_f[argmax S_f].
A ppo checkpoint also restores the actor's refinement head and log_std (``actor_state``) with the actor config
it was trained with (the ``actor`` section of its saved ``config``).

After each ``act``, ``last_modes`` holds what the plan was chosen from (for envs.video's pictures): the M modes
P_f (M, T, 3) and the index of the chosen one; it is None before the first ``act`` of an episode.

The model takes one camera rig (model config ``cameras``); ``check_observation_space`` refuses an env whose
observation does not carry it (e.g. env config ``cameras: null``) with one message naming both rigs.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from policies.veteranad_actor import (
    ACTION_KEY,
    OBSERVATION_KEYS,
    PACKED_KEY,
    ActorConfig,
    actor_params,
    load_policy_config,
    make_actor,
)
from rl_veteranad.checkpoint import CheckpointError, load_checkpoint
from rl_veteranad.model.veteranad import VeteranAD

CHECKPOINT_KINDS = ("pretrain", "ppo")


class PlannedModes(NamedTuple):
    plans: np.ndarray  # (M, T, 3) float32 ego-frame P_f, before the refinement
    chosen: int  # the mode the executed plan refines


class RigMismatchError(ValueError):
    """The env's observation does not carry the camera rig the checkpoint's model was built for."""


class ActorPolicy:
    """A make_actor actor as an envs.evaluate policy: the argmax mode with the mean refinement, one frame at a
    time; ``last_modes`` after each ``act``."""

    def __init__(self, actor):
        self.actor = actor
        self.last_modes: PlannedModes | None = None

    def reset(self, env) -> None:
        self.last_modes = None

    @torch.no_grad()
    def act(self, observation: dict, env=None) -> np.ndarray:
        batch = TensorDict({k: torch.as_tensor(np.asarray(observation[k]))[None] for k in OBSERVATION_KEYS},
                           batch_size=[1])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.actor(batch)
        # the actor's own outputs, not a second forward: the modes are exactly those the plan came from
        self.last_modes = PlannedModes(out["mode_plans"][0].numpy().astype(np.float32), int(out[PACKED_KEY][0, 0]))
        return out[ACTION_KEY][0].numpy().astype(np.float32)


class CheckpointPolicy(ActorPolicy):
    """Drives a pretrain or ppo checkpoint's VeteranAD deterministically, one frame at a time, on the CPU."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        checkpoint = load_checkpoint(self.path)
        self.kind = checkpoint["kind"]
        if self.kind not in CHECKPOINT_KINDS:
            raise CheckpointError(f"checkpoint {self.path} is a '{self.kind}' checkpoint; a policy needs a "
                                  f"{' or '.join(repr(k) for k in CHECKPOINT_KINDS)} one")
        try:
            model = VeteranAD.from_config(checkpoint["model_config"], checkpoint["anchors"])
            model.load_state_dict(checkpoint["model_state"])
        except (ValueError, KeyError, RuntimeError, TypeError) as error:
            raise CheckpointError(f"checkpoint {self.path}: its model cannot be rebuilt from its model_config, "
                                  f"anchors and model_state ({type(error).__name__}: {str(error)[:300]})") from error
        if self.kind == "ppo":
            super().__init__(make_actor(model, self._ppo_actor_config(checkpoint)))
            self._load_actor_state(checkpoint)
        else:
            super().__init__(make_actor(model, ActorConfig()))  # zero refinement: P_f[argmax S_f]
        self.actor.eval()
        self.model = model.eval()
        cams = model.cfg.cameras
        self.rig = (cams.num, cams.height, cams.width)
        self._checked: set[int] = set()

    # ----------------------------------------------------------------- loading
    def _ppo_actor_config(self, checkpoint: dict) -> ActorConfig:
        try:
            return load_policy_config(checkpoint.get("config") or {})[0]
        except (ValueError, TypeError) as error:
            raise CheckpointError(f"checkpoint {self.path}: its saved actor config is not usable ({error})") from error

    def _load_actor_state(self, checkpoint: dict) -> None:
        if "actor_state" not in checkpoint:
            raise CheckpointError(f"ppo checkpoint {self.path} lacks 'actor_state' (the refinement head and "
                                  "log_std); it was not written by rl_veteranad.ppo")
        try:
            missing, unexpected = actor_params(self.actor).load_state_dict(checkpoint["actor_state"], strict=False)
        except RuntimeError as error:
            raise CheckpointError(f"ppo checkpoint {self.path}: actor_state does not fit the actor config it was "
                                  f"saved with ({str(error)[:300]})") from error
        missing = [k for k in missing if not k.startswith("model.")]
        if missing or unexpected:
            raise CheckpointError(f"ppo checkpoint {self.path}: actor_state does not fit the actor "
                                  f"(missing {missing}, unexpected {unexpected})")

    # ------------------------------------------------------------------ checks
    def rig_text(self) -> str:
        N, H, W = self.rig
        return f"{N} cameras of {W}x{H} (model config cameras: num={N}, width={W}, height={H})"

    def check_observation_space(self, observation_space, env_config: dict | None = None,
                                where: str = "the env") -> None:
        """Refuse an observation space without the model's camera keys and image shape (one message)."""
        N, H, W = self.rig
        expected = {"images": (N, 3, H, W), "camera_intrinsics": (N, 3, 3), "camera_to_ego": (N, 4, 4)}
        spaces = getattr(observation_space, "spaces", None) or {}
        missing = [k for k in OBSERVATION_KEYS if k not in spaces]
        wrong = {k: tuple(spaces[k].shape) for k, shape in expected.items()
                 if k in spaces and tuple(spaces[k].shape) != shape}
        if not missing and not wrong:
            return
        cameras = (env_config or {}).get("cameras", "?")
        found = f"lacks {missing}" if missing else "has " + ", ".join(
            f"{k} {shape} (expected {expected[k]})" for k, shape in wrong.items())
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
