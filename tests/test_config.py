"""The one config system (rl_veteranad.common.config, rl_veteranad.train.config): every file and override is typed
and checked before any work, with one message that names the key and the nearest known one."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

import gymnasium as gym
import pytest

from envs.scenarios import env_id
from rl_veteranad.common.config import (ConfigError, as_plain_data, check_choices, load_config, load_yaml, merge,
                                        merge_typed, parse_overrides)
from rl_veteranad.model.agents_mlp import AgentsMLPConfig
from rl_veteranad.model.config import VeteranADConfig
from rl_veteranad.eval.config import EvalConfig
from rl_veteranad.train.config import PPOConfig, PretrainConfig


@pytest.mark.parametrize("cls, name", [(PPOConfig, "ppo.yaml"), (PretrainConfig, "pretrain.yaml"),
                                       (EvalConfig, "eval.yaml")])
def test_every_shipped_file_loads_typed_and_round_trips(cls, name):
    config = load_config(cls, name)
    assert isinstance(config, cls)
    assert load_config(cls, as_plain_data(config)) == config  # what a checkpoint / config.yaml stores reloads


def defaulted_fields(cls: type, prefix: str = "") -> dict[str, Any]:
    """Dotted key -> default of every field of dataclass ``cls`` and of its sections that has one."""
    hints, defaults = typing.get_type_hints(cls), {}
    for field in dataclasses.fields(cls):
        key = f"{prefix}{field.name}"
        if dataclasses.is_dataclass(hints[field.name]):
            defaults |= defaulted_fields(hints[field.name], f"{key}.")
        elif field.default is not dataclasses.MISSING:
            defaults[key] = field.default
        elif field.default_factory is not dataclasses.MISSING:
            defaults[key] = field.default_factory()
    return defaults


@pytest.mark.parametrize("cls, name, folder, one_of_them", [
    (PPOConfig, "ppo.yaml", "", "critic.inputs"),  # ActorConfig and CriticConfig are its actor and critic sections
    (PretrainConfig, "pretrain.yaml", "", "training.warmup_steps"),
    (EvalConfig, "eval.yaml", "", "worker_timeout_s"),
    (VeteranADConfig, "tiny", "model", "lss.pooling"),
    (AgentsMLPConfig, "agents_mlp", "model", None),  # every field required: nothing to hold equal yet
])
def test_the_dataclass_defaults_are_the_shipped_files_values(cls, name, folder, one_of_them):
    """A default is the recommended value, the one the shipped file sets (a key left out of a user's file takes
    it); the file names every such key itself, so that a change to either side alone fails here."""
    defaults, data = defaulted_fields(cls), load_yaml(name, folder)
    assert one_of_them in defaults if one_of_them else not defaults
    for key, default in defaults.items():
        value = data
        for part in key.split("."):
            assert part in value, f"{name} leaves out '{key}', whose dataclass default is {default!r}"
            value = value[part]
        assert (list(default) if isinstance(default, tuple) else default) == value, key


def test_ppo_file_values_and_overrides():
    cfg = load_config(PPOConfig, "ppo.yaml", overrides=["iterations=3", "optim.lr=1e-3", "env.duration=20",
                                                        "actor.delta_max=0.5", "anchors=a.pt"])
    assert (cfg.iterations, cfg.optim.lr, cfg.anchors) == (3, 1e-3, "a.pt")
    assert cfg.actor.delta_max == [0.5, 0.5, 0.5]  # one bound for x, y and heading
    # the env section is open: a new key joins the file's own, which stay
    assert cfg.env == {"reward": {"form": "pdms"}, "plan": {"invalid": "clip"}, "compute_labels": False,
                       "duration": 20}
    assert isinstance(cfg.optim.lr, float) and cfg.regularization.kind == "kl"
    assert parse_overrides(["a=1e-3", "b=2E5", "c=1.5", "d=abc", "e=1e"]) == {"a": 1e-3, "b": 2e5, "c": 1.5,
                                                                               "d": "abc", "e": "1e"}


@pytest.mark.parametrize("override, message", [
    ("iterations=abc", "iterations must be an integer, got 'abc'"),
    ("regularization.kind=kll", "regularization.kind must be one of ['kl', 'bc', 'none'], got 'kll' "
                                "(did you mean 'kl'?)"),
    ("optim.lr_schedul=linear", "unknown config key 'optim.lr_schedul' (did you mean 'lr_schedule'?)"),
    ("iteration=3", "unknown config key 'iteration' (did you mean 'iterations'?)"),
    # (tests/test_custom_scenario.py registers one more scenario, listed after these four)
    ("scenarios=[highway,merg]", "scenarios[1] must be one of ['highway', 'merge', 'roundabout', 'intersection'"),
    ("scenarios=[highway,merg]", "got 'merg' (did you mean 'merge'?)"),
    ("collector.workers=0", "collector.workers must be at least 1, got 0"),
    ("scenarios=[]", "scenarios must be a non-empty list of distinct scenarios"),
    ("anchors=3", "anchors must be a string, got 3"),
    ("optim.frozen=[image_encoder,image_to_bev]",
     "optim.cache_perception reuses each frame's perception over the update, so the RL gradient does not reach it "
     "and nothing would train ['agent_decoder']: add them to optim.frozen, set aux.coef > 0"),
    ("aux.coef=1.0", "aux.coef > 0 trains the perception on the rollouts' labels, but optim.frozen freezes all of it"),
    ("aux.coef=-1", "aux.coef must be at least 0, got -1"),
    ("aux.frames=0", "aux.frames must be at least 1, got 0"),
    ("eval.perception_episodes=-1", "eval.perception_episodes must be at least 0, got -1"),
    ("optim.frozen=[image_encoder,lidar]", "optim.frozen[1] must be one of ['image_encoder', 'image_to_bev', "
                                           "'bev_head', 'agent_decoder', 'planning'], got 'lidar'"),
])
def test_a_bad_override_is_one_message_naming_the_key(override, message):
    with pytest.raises(ConfigError) as error:
        load_config(PPOConfig, "ppo.yaml", overrides=[override])
    assert message in str(error.value)


def test_a_missing_key_in_a_file_is_named(tmp_path):
    data = as_plain_data(load_config(PretrainConfig, "pretrain.yaml"))
    del data["training"]["grad_clip"]
    with pytest.raises(ConfigError, match="missing config key 'training.grad_clip'"):
        load_config(PretrainConfig, data)


def test_merge_refuses_a_value_of_another_kind_than_the_default():
    base = {"duration": 40, "compute_labels": True, "cameras": "tiny", "seed_splits": {"test": [0, 9]}}
    assert merge(base, {"duration": 20.5, "cameras": None})["duration"] == 20.5
    assert merge(base, {"cameras": {"name": "inline"}})["cameras"] == {"name": "inline"}  # a name -> inline rig
    with pytest.raises(ConfigError, match="config key 'duration' must be a number like its default 40, got 'abc'"):
        merge(base, {"duration": "abc"})
    with pytest.raises(ConfigError, match="'compute_labels' must be true or false like its default True, got 1"):
        merge(base, {"compute_labels": 1})
    with pytest.raises(ConfigError, match="'seed_splits.test' must be a list"):
        merge(base, {"seed_splits": {"test": 5}})
    assert merge(base, {"compute_labels": 1}, strict=False)["compute_labels"] == 1  # an open mapping takes anything


@dataclasses.dataclass
class Inner:
    x: int


@dataclasses.dataclass
class Outer:
    inner: Inner
    env: dict


def test_merge_typed_opens_dict_fields_only():
    base = {"inner": {"x": 1}, "env": {"a": 1}}
    assert merge_typed(Outer, base, parse_overrides(["inner.x=2", "env.b.c=3"])) == {
        "inner": {"x": 2}, "env": {"a": 1, "b": {"c": 3}}}
    with pytest.raises(ConfigError, match="unknown config key 'inner.y'"):
        merge_typed(Outer, base, {"inner": {"y": 1}})


def test_env_choices_are_checked_when_the_env_is_made():
    with pytest.raises(ConfigError, match=r"reward.form must be one of \['pdms', 'progress'\], got 'pdm' "
                                          r"\(did you mean 'pdms'\?\)"):
        gym.make(env_id("merge"), config={"reward": {"form": "pdm"}})
    with pytest.raises(ConfigError, match=r"plan.invalid must be one of \['raise', 'clip'\], got 'clipp'"):
        gym.make(env_id("merge"), config={"plan": {"invalid": "clipp"}})
    check_choices({"a": {"b": "x"}}, {"a.b": ("x", "y")})  # a valid choice passes

