"""Config identity: the resolved env config a dataset is collected with, its hashes, and the refusal of a run whose
configs differ (naming the differing keys)."""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

import envs  # code_hash reads its sources
import policies
from rl_veteranad.common.config import config_path, differences, load_yaml
from rl_veteranad.data.layout import MANIFEST, DatasetError

# keys of the env config that only affect highway-env's display, never a frame: left out of the hash
DISPLAY_KEYS = ("offscreen_rendering", "render_agent", "real_time_rendering", "manual_control", "screen_width",
                "screen_height", "centering_position", "scaling", "show_trajectories")


def resolved_rig_config(cameras: Any) -> dict | None:
    """The camera rig a config's ``cameras`` entry names, as data: its name and its YAML (or the inline config)."""
    if cameras is None:
        return None
    if isinstance(cameras, (dict, list)):
        return {"name": None, "config": copy.deepcopy(cameras)}
    return {"name": str(cameras), "config": load_yaml(config_path(cameras, "env/cameras"))}


def resolved_env_config(config: dict) -> dict:
    """A resolved env config as hashed: JSON types, the rig inlined, display-only keys dropped."""
    out = json.loads(json.dumps({k: v for k, v in config.items() if k not in DISPLAY_KEYS}, default=_jsonable))
    out["cameras"] = resolved_rig_config(config.get("cameras"))
    return out


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    return repr(value)


def config_hash(data: Any) -> str:
    """Hash of any JSON-able config data (canonical JSON: sorted keys, no spaces)."""
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"), default=_jsonable)
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def env_config_hash(config: dict) -> str:
    """Hash of a resolved env config (``env.unwrapped.config``) including its camera rig's content (canonical JSON)."""
    return config_hash(resolved_env_config(config))


def code_hash() -> str:
    """Hash of the sources that make a frame (``envs/``, ``policies/``): recorded, and warned about when it changes."""
    digest = hashlib.sha256()
    for package in (envs, policies):
        for path in sorted(Path(package.__file__).parent.glob("*.py")):
            digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def rig_config_hash(config: dict) -> str:
    """Hash of the camera rig an env config uses (its YAML content, not only its name)."""
    return config_hash(resolved_rig_config(config.get("cameras")))


def _short(value: Any) -> str:
    if isinstance(value, dict) and set(value) == {"name", "config"}:  # a resolved rig
        return f"rig {value['name'] or 'inline'}"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _other_rigs(old: dict, new: dict) -> bool:
    """Resolved rigs of different names differ as a whole (``rig tiny -> rig paper``); of one name, by content."""
    return {"name", "config"} <= set(old) | set(new) and old.get("name") != new.get("name")


def config_differences(old: dict, new: dict, limit: int = 8) -> list[str]:
    """``key: old -> new`` for each setting where two resolved env configs differ (``cameras`` first)."""
    diffs = [f"{path}: {_short(a)} -> {_short(b)}" for path, a, b in differences(old, new, whole=_other_rigs)]
    diffs.sort(key=lambda d: not d.startswith("cameras"))
    if len(diffs) > limit:
        diffs = diffs[:limit] + [f"... {len(diffs) - limit} more"]
    return diffs


def _describe(config: dict) -> str:
    rig = config.get("cameras")
    cameras = None if rig is None else rig.get("name") or "inline"
    bev = config.get("bev", {})
    return f"cameras={cameras}, bev.resolution={bev.get('resolution')}, duration={config.get('duration')}"


def check_env_configs(data_dir: str | Path, manifest: dict, env_configs: dict[str, dict], expert: str | None = None
                      ) -> None:
    """Refuse (DatasetError) a run whose scenarios, env configs, rig or expert differ from the dataset's."""
    data_dir = Path(data_dir)
    fix = (f"use a new --data dir, or rerun with the settings the dataset was collected with "
           f"(they are in {data_dir / MANIFEST})")
    unknown = sorted(set(env_configs) - set(manifest["env_configs"]))
    if unknown:
        raise DatasetError(f"dataset at {data_dir} was collected for scenarios {sorted(manifest['env_configs'])}, "
                           f"this run also asks for {unknown}: {fix}")
    if expert is not None and expert != manifest["expert"]:
        raise DatasetError(f"dataset at {data_dir} was collected with expert '{manifest['expert']}', "
                           f"this run uses '{expert}': {fix}")
    for scenario, config in env_configs.items():
        resolved = resolved_env_config(config)
        new_hash = config_hash(resolved)
        old_hash = manifest["env_config_hashes"][scenario]
        if new_hash != old_hash:
            old = manifest["env_configs"][scenario]
            raise DatasetError(
                f"dataset at {data_dir} was collected with env config hash {old_hash} ({_describe(old)}) for "
                f"scenario '{scenario}', this run uses {new_hash} ({_describe(resolved)}); differences: "
                f"{'; '.join(config_differences(old, resolved))}: {fix}"
            )
        if rig_config_hash(config) != manifest["rig_config_hash"]:  # covered by the env hash; kept as its own check
            raise DatasetError(f"dataset at {data_dir} was collected with rig config hash {manifest['rig_config_hash']}, "
                               f"this run uses {rig_config_hash(config)}: {fix}")
