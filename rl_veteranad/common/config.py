"""The one config system: YAML files under ``configs/``, ``key.sub=value`` overrides, strict typed sections.

Every knob lives in ``configs/``; a run overrides it from the command line.  Three rules hold everywhere:

- an override or a file key that the defaults do not have is refused, naming the nearest known key (a typo must
  never silently do nothing), except inside a mapping that is empty in the defaults, which is open by design
  (``env: {}``: overrides for another config, validated by that config when it is built);
- override values are parsed as YAML, so ``x=3``, ``x=0.5``, ``x=true`` and ``x=[1,2]`` have their natural types;
- a typed section (a dataclass, ``from_dict``) refuses unknown, missing and ill-typed keys with one message.

A file with ``base: <name>`` is that config with the file's other keys merged over it, strictly, so an ablation
names only what it changes.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import re
import types
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import yaml

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
EXPONENT_NUMBER = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")

__all__ = ["ABSENT", "CONFIG_DIR", "ConfigError", "as_plain_data", "check_choices", "config_path", "differences", "from_dict",
           "load_config", "load_yaml", "merge", "merge_typed", "parse_overrides"]


class ConfigError(ValueError):
    """A config file or override is wrong; the message says how to fix it."""


def nearest(key: str, known) -> str:
    """`` (did you mean 'x'?)`` for the closest known key, or nothing when none is close."""
    close = difflib.get_close_matches(str(key), [str(k) for k in known], n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def at_least(minimum: float, **values: float) -> None:
    """Refuse any of ``values`` (named by their config keys) below ``minimum``."""
    for name, value in values.items():
        if value < minimum:
            raise ConfigError(f"{name} must be at least {minimum:g}, got {value}")


def unknown_key(path: str, key: str, known) -> ConfigError:
    """The error for a key ``path`` that the config does not have, naming the nearest known key."""
    return ConfigError(f"unknown config key '{path}'{nearest(key, known)}; known keys here: {sorted(known)}")


def check_choice(where: str, value: Any, allowed: tuple) -> None:
    """Refuse a value outside its choices, naming the nearest one."""
    if value not in allowed or isinstance(value, bool) != isinstance(allowed[0], bool):
        raise ConfigError(f"{where} must be one of {list(allowed)}, got {value!r}{nearest(value, allowed)}")


def config_path(name: str | Path, folder: str = "") -> Path:
    """``configs/<folder>/<name>.yaml`` for a bare name (``"tiny"``), else the path as given (relative paths that
    do not exist from the working directory are looked up under ``configs/``)."""
    path = Path(name)
    if path.suffix not in (".yaml", ".yml"):
        path = Path(folder) / f"{name}.yaml"
    if not path.is_absolute() and not path.exists():
        path = CONFIG_DIR / path
    return path


def load_yaml(name: str | Path, folder: str = "", _chain: tuple[str, ...] = ()) -> dict[str, Any]:
    """A config file as a mapping (see ``config_path``), with its ``base:`` chain resolved."""
    path = config_path(name, folder)
    if not path.exists():
        known = sorted(p.stem for p in path.parent.glob("*.yaml"))
        raise ConfigError(f"config file {path} does not exist; known configs in {path.parent}: {known}")
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping at top level, got {type(data).__name__}")
    if "base" not in data:
        return data
    if str(path) in _chain:
        raise ConfigError(f"config {path}: its base chain {' -> '.join(_chain)} -> {path} is a cycle; "
                          "point base at a config without base")
    overrides = {k: v for k, v in data.items() if k != "base"}
    base = load_yaml(data["base"], folder, (*_chain, str(path)))
    return merge(base, overrides, strict=True, where=f"{path}: ")


def _kind(value: Any) -> str | None:
    """What a value is, as far as an override must match its default: true/false, a number, a list, a mapping."""
    if isinstance(value, bool):
        return "true or false"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, (list, dict)):
        return "a list" if isinstance(value, list) else "a mapping"
    return None  # strings and null: a name may be replaced by an inline config (cameras), anything may be null


def merge(base: dict[str, Any], update: dict[str, Any], *, strict: bool = True, where: str = "") -> dict[str, Any]:
    """Recursive update; with ``strict`` an unknown key, or a value of another kind than the key's default (a
    string for a number, a number for a flag, ...), raises ConfigError."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        path = f"{where}{key}"
        if key not in out:
            if strict:
                raise unknown_key(path, key, out)
            out[key] = copy.deepcopy(value)
        elif isinstance(out[key], dict) and isinstance(value, dict):
            # an empty mapping in the base is an open one (e.g. env overrides): any key may go in
            out[key] = merge(out[key], value, strict=strict and bool(out[key]), where=f"{path}.")
        else:
            expected = _kind(out[key])
            if strict and expected and value is not None and _kind(value) != expected:
                raise ConfigError(f"config key '{path}' must be {expected} like its default {out[key]!r}, "
                                  f"got {value!r}")
            out[key] = copy.deepcopy(value)
    return out


class _Absent:
    def __repr__(self) -> str:
        return "<absent>"


ABSENT = _Absent()  # the side of a ``differences`` entry that lacks the key


def differences(old: Any, new: Any, path: str = "", *, whole: Callable[[dict, dict], bool] = lambda old, new: False
                ) -> list[tuple[str, Any, Any]]:
    """``(key path, old value, new value)`` for every setting where two nested configs differ, in key order.

    Mappings are compared key by key (a key only one side has gives ``ABSENT`` on the other), lists of mappings
    of the same length item by item (``path[i]``), anything else as one value; so are two mappings that
    ``whole(old, new)`` says differ as a whole.
    """
    if isinstance(old, dict) and isinstance(new, dict) and not whole(old, new):
        out = []
        for key in sorted(set(old) | set(new), key=str):
            out += differences(old.get(key, ABSENT), new.get(key, ABSENT), f"{path}.{key}" if path else str(key),
                               whole=whole)
        return out
    if (isinstance(old, list) and isinstance(new, list) and len(old) == len(new)
            and all(isinstance(x, dict) for x in old + new)):
        return [d for i, (a, b) in enumerate(zip(old, new)) for d in differences(a, b, f"{path}[{i}]", whole=whole)]
    return [] if old == new else [(path, old, new)]


def check_choices(config: dict[str, Any], choices: dict[str, tuple], where: str = "") -> None:
    """Refuse a value outside its choices, for the dotted keys of ``choices`` (``{"reward.form": ("pdms", ...)}``),
    so that a config that names an unknown choice fails when it is set, not when the key is first read."""
    for key, allowed in choices.items():
        value = config
        for part in key.split("."):
            value = value[part]
        check_choice(f"{where}{key}", value, allowed)


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` -> ``{"a": {"b": 1}, "c": "x"}``."""
    nested: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override '{item}' must look like key.sub=value")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw != "" else ""
        if isinstance(value, str) and EXPONENT_NUMBER.fullmatch(value):
            value = float(value)  # YAML 1.1 reads 1e-3 (no dot) as a string; on a command line it is a number
        node = nested
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return nested


def from_dict(cls: type, data: Any, where: str = ""):
    """Build dataclass ``cls`` from a plain mapping, refusing unknown, missing and ill-typed keys (``where``: the
    section's dotted name in messages, "" for a whole file)."""
    names = [f.name for f in dataclasses.fields(cls)]
    section = where or "the config"
    if not isinstance(data, dict):
        raise ConfigError(f"{section} must be a mapping with keys {names}, got {type(data).__name__}")
    prefix = f"{where}." if where else ""
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise unknown_key(f"{prefix}{unknown[0]}", unknown[0], names)
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    missing = [n for n in required if n not in data]
    if missing:
        raise ConfigError(f"missing config key '{prefix}{missing[0]}'; {section} needs every one of {required}")
    hints = typing.get_type_hints(cls)
    return cls(**{n: _typed(hints[n], data[n], f"{prefix}{n}") for n in names if n in data})


def merge_typed(cls: type, base: dict[str, Any], update: dict[str, Any], where: str = "") -> dict[str, Any]:
    """``update`` merged over ``base`` along the fields of dataclass ``cls``: an unknown key raises ConfigError
    naming the nearest known one; a field typed ``dict`` is an open mapping (e.g. env overrides, which the env
    validates against its own config), merged key by key."""
    hints = typing.get_type_hints(cls)
    out = copy.deepcopy(base)
    for key, value in update.items():
        path = f"{where}{key}"
        if key not in hints:
            raise unknown_key(path, key, hints)
        kind = hints[key]
        if dataclasses.is_dataclass(kind) and isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_typed(kind, out[key], value, f"{path}.")
        elif (kind is dict or typing.get_origin(kind) is dict) and isinstance(value, dict):
            out[key] = merge(out.get(key) or {}, value, strict=False)
        else:
            out[key] = copy.deepcopy(value)
    return out


def load_config(cls: type, config: Any, folder: str = "", overrides: list[str] | dict[str, Any] = ()):
    """The one config loader: a ``cls`` (a dataclass) from a name under configs/<folder>, a YAML path, a plain
    mapping, or a ``cls`` itself, with ``key.sub=value`` overrides; every key is checked before any work.
    Messages name keys under ``folder`` ("model.planning.decoding"), or bare for a whole file ("optim.lr")."""
    if isinstance(config, cls) and not overrides:
        return config
    if isinstance(config, (str, Path)):
        config = load_yaml(config, folder)
    elif isinstance(config, cls):
        config = as_plain_data(config)
    updates = overrides if isinstance(overrides, dict) else parse_overrides(list(overrides))
    return from_dict(cls, merge_typed(cls, config, updates, f"{folder}." if folder else "") if updates else config,
                     folder)


def as_plain_data(config: Any) -> Any:
    """A typed config as YAML / checkpoint data (dicts, lists, numbers, strings)."""
    return dataclasses.asdict(config) if dataclasses.is_dataclass(config) else copy.deepcopy(config)


def _typed(kind: Any, value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(kind):
        return from_dict(kind, value, where)
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for alternative in (a for a in args if a is not type(None)):
            try:
                return _typed(alternative, value, where)
            except ConfigError as error:
                errors.append(str(error).removeprefix(f"{where} must be "))
        raise ConfigError(f"{where} must be {' or '.join(errors)}")
    if origin is Literal:
        check_choice(where, value, args)
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        return origin(_typed(args[0], v, f"{where}[{k}]") for k, v in enumerate(value))
    if origin is dict or kind is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a mapping, got {value!r}")
        return copy.deepcopy(value)
    if kind is Any:
        return value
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
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    raise TypeError(f"{where}: config type {kind} is not supported by from_dict")
