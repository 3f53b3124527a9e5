"""Fixtures shared by the test files; helpers that take arguments are in tests/helpers.py.

The fixtures import what they need when they run, so that a test file which uses none of them (tests/test_frames.py,
tests/test_layers.py, ...) does not pay for importing torch and the envs.

The tests marked ``slow`` (registered in pyproject.toml) take several seconds or more each: ``pytest -m "not slow"``
is the quick loop, plain ``pytest`` (``make test``) runs everything.
"""

from __future__ import annotations

import pytest

@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A tiny random VeteranAD (helpers.make_model()) saved as a "pretrain" checkpoint; read it, never write it."""
    from helpers import save_tiny_checkpoint

    return save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


@pytest.fixture
def merge_env():
    """A merge env (3 s episodes, no labels) reset to the first test seed, and its first observation."""
    import gymnasium as gym
    from helpers import SHORT

    from envs.scenarios import env_id

    env = gym.make(env_id("merge"), config=SHORT)
    observation, _ = env.reset(seed=2000000)
    yield env, observation
    env.close()
