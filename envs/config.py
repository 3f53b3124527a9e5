"""YAML configs with ``key.sub=value`` command-line overrides.

Every knob lives in ``configs/``; a run overrides it from the command line.  An
override that names a key the config does not have is refused (a typo must not
silently do nothing) — except inside a mapping that is empty in the file, which
is open by design (a section of overrides for another config) — and values are parsed as YAML so ``x=3``, ``x=0.5``,
``x=true`` and ``x=[1,2]`` have their natural types.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import yaml

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


class ConfigError(ValueError):
    """A config file or override is wrong; the message says how to fix it."""


def load_yaml(name: str | Path) -> dict[str, Any]:
    """Load ``configs/<name>`` (or an explicit path)."""
    path = Path(name)
    if not path.is_absolute() and not path.exists():
        path = CONFIG_DIR / path
    if not path.exists():
        known = sorted(p.stem for p in path.parent.glob("*.yaml"))
        raise ConfigError(f"config file {path} does not exist; known configs in {path.parent}: {known}")
    with open(path) as f:
        data = yaml.safe_load(f) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping at top level, got {type(data).__name__}")
    return data


def merge(base: dict[str, Any], update: dict[str, Any], *, strict: bool = True, where: str = "") -> dict[str, Any]:
    """Recursive update; with ``strict`` an unknown key raises ConfigError."""
    out = copy.deepcopy(base)
    for key, value in update.items():
        path = f"{where}{key}"
        if key not in out:
            if strict:
                raise ConfigError(f"unknown config key '{path}'; known keys here: {sorted(out)}")
            out[key] = copy.deepcopy(value)
        elif isinstance(out[key], dict) and isinstance(value, dict):
            # an empty mapping in the base is an open one (e.g. env overrides): any key may go in
            out[key] = merge(out[key], value, strict=strict and bool(out[key]), where=f"{path}.")
        else:
            out[key] = copy.deepcopy(value)
    return out


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` -> ``{"a": {"b": 1}, "c": "x"}``."""
    nested: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override '{item}' must look like key.sub=value")
        key, raw = item.split("=", 1)
        value = yaml.safe_load(raw) if raw != "" else ""
        node = nested
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return nested
