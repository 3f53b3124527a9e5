"""The driving environments as torchrl environments (GymWrapper + typed info reader)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import GymWrapper
from torchrl.envs.gym_like import default_info_dict_reader

from envs.driving_env import STEP_INFO_FIELDS
from envs.scenarios import env_id

_TORCH_DTYPES = {np.float32: torch.float32, np.float16: torch.float16, np.bool_: torch.bool, np.uint8: torch.uint8}


def make_torchrl_env(scenario: str, config: dict | None = None, info_keys: list[str] | None = None,
                     device: str = "cpu") -> GymWrapper:
    """A torchrl env for ``veteranad/<scenario>-v0``; ``info_keys`` (default: all step scores and labels)
    are read from ``info`` into the tensordict with exact specs."""
    env = gym.make(env_id(scenario), config=config or {})
    fields = {name: ((), dtype) for name, dtype in STEP_INFO_FIELDS.items()}
    fields.update(env.unwrapped.label_shapes())
    keys = list(fields) if info_keys is None else info_keys
    unknown = sorted(set(keys) - set(fields))
    if unknown:
        raise ValueError(f"unknown info keys {unknown}; the env reports {sorted(fields)}")
    spec = Composite(
        {k: Unbounded(shape=fields[k][0], dtype=_TORCH_DTYPES[fields[k][1]]) for k in keys}, shape=()
    )
    wrapped = GymWrapper(env, device=device)
    wrapped.set_info_dict_reader(_ZeroOnReset(keys, spec))
    return wrapped


class _ZeroOnReset(default_info_dict_reader):
    """Reset infos carry only labels; scores the reset lacks are written as zeros so every step has them."""

    def __call__(self, info_dict: dict, tensordict: TensorDictBase) -> TensorDictBase:
        full = dict(info_dict)
        for key, leaf in self.info_spec.items():
            if key not in full:
                full[key] = leaf.zero().numpy()
        return super().__call__(full, tensordict)
