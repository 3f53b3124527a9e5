"""Strict config loading: YAML files under ``configs/`` into typed dataclasses.

Every knob lives in YAML; a dataclass says which knobs exist and what type
each one has.  A key the dataclass does not know, a missing key or a value of
the wrong type is refused with one message naming the key and the fix, because
a typo in a config must never silently do nothing.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any, Literal

from envs import config as envs_config
from envs.config import ConfigError

__all__ = ["ConfigError", "from_dict", "load_config", "load_yaml"]


def load_yaml(name: str | Path, folder: str, _chain: tuple[str, ...] = ()) -> dict[str, Any]:
    """``configs/<folder>/<name>.yaml`` for a bare name (``"tiny"``), else the path as given.

    A file with ``base: <name>`` is that config (a name under the same folder, or a path) with the file's other
    keys merged over it, strictly: an ablation names only what it changes, and a misspelt key is refused.
    """
    path = Path(name)
    if path.suffix not in (".yaml", ".yml"):
        path = Path(folder) / f"{name}.yaml"
    data = envs_config.load_yaml(path)
    if not isinstance(data, dict) or "base" not in data:
        return data
    if str(path) in _chain:
        raise ConfigError(f"config {path}: its base chain {' -> '.join(_chain)} -> {path} is a cycle; "
                          "point base at a config without base")
    overrides = {k: v for k, v in data.items() if k != "base"}
    base = load_yaml(data["base"], folder, (*_chain, str(path)))
    return envs_config.merge(base, overrides, strict=True, where=f"{path}: ")


def load_config(cls: type, config: Any, folder: str):
    """A ``cls`` config from a name under configs/<folder>, a YAML path, a plain mapping, or a ``cls`` itself."""
    if isinstance(config, cls):
        return config
    if isinstance(config, (str, Path)):
        config = load_yaml(config, folder)
    return from_dict(cls, config, folder)


def from_dict(cls: type, data: Any, where: str = "config"):
    """Build dataclass ``cls`` from a plain mapping, refusing unknown, missing and ill-typed keys."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a mapping with keys {[f.name for f in dataclasses.fields(cls)]}, "
                          f"got {type(data).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ConfigError(f"unknown config key(s) {[f'{where}.{k}' for k in unknown]}; "
                          f"known keys of {where}: {names} (check the spelling, or remove the key)")
    missing = [n for n in names if n not in data]
    if missing:
        raise ConfigError(f"missing config key '{where}.{missing[0]}'; {where} needs every one of {names}")
    hints = typing.get_type_hints(cls)
    return cls(**{n: _typed(hints[n], data[n], f"{where}.{n}") for n in names})


def _typed(kind: Any, value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(kind):
        return from_dict(kind, value, where)
    if typing.get_origin(kind) is Literal:
        choices = typing.get_args(kind)
        if value not in choices or isinstance(value, bool) != isinstance(choices[0], bool):
            raise ConfigError(f"{where} must be one of {list(choices)}, got {value!r}")
        return value
    if typing.get_origin(kind) is tuple:
        item = typing.get_args(kind)[0]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        return tuple(_typed(item, v, f"{where}[{k}]") for k, v in enumerate(value))
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    raise TypeError(f"{where}: config type {kind} is not supported by from_dict")
