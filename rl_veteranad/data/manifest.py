"""The manifest (the index of a dataset's complete shards and the configs they were collected with) and the lock
that lets one collection at a time write a dataset directory."""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

from envs.recording import FUTURE_AGENTS, FUTURE_HORIZON, ROUTE_AHEAD, ROUTE_BEHIND, ROUTE_POINTS, ROUTE_SPACING
from envs.tracker import PLAN_DT, PLAN_STEPS
from rl_veteranad.common.config import ConfigError
from rl_veteranad.common.files import try_lock, write_atomic
from rl_veteranad.data.identity import code_hash, config_hash, resolved_env_config, rig_config_hash
from rl_veteranad.data.layout import FORMAT_CHANGES, FORMAT_VERSION, MANIFEST, DatasetError


def new_manifest(env_configs: dict[str, dict], expert: str, future_agents: int = FUTURE_AGENTS) -> dict:
    """The manifest of a new dataset of these scenarios' resolved env configs (one rig for all), without shards."""
    resolved = {s: resolved_env_config(c) for s, c in env_configs.items()}
    hashes = {s: config_hash(c) for s, c in resolved.items()}
    rigs = {rig_config_hash(c) for c in env_configs.values()}
    if len(rigs) != 1:
        raise ConfigError(f"the scenarios of one dataset must share a camera rig; got rig hashes {sorted(rigs)}")
    return {
        "format_version": FORMAT_VERSION,
        "expert": expert,
        "env_config_hash": config_hash(hashes),  # dataset-wide: over the per-scenario hashes
        "rig_config_hash": rigs.pop(),
        "env_config_hashes": hashes,
        "env_configs": resolved,
        "code_hash": code_hash(),  # of envs/ and policies/ when the dataset was created (not enforced)
        "plan_dt": PLAN_DT,
        "plan_steps": PLAN_STEPS,
        "future_agents": future_agents,
        "future_horizon": FUTURE_HORIZON,
        "route": {"behind": ROUTE_BEHIND, "ahead": ROUTE_AHEAD, "spacing": ROUTE_SPACING, "points": ROUTE_POINTS},
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "shards": {},
    }


def read_manifest(data_dir: str | Path) -> dict:
    """The dataset's manifest, or DatasetError saying why it cannot be read."""
    path = Path(data_dir) / MANIFEST
    if not path.exists():
        raise DatasetError(f"no demonstrations at {data_dir} ({MANIFEST} is missing): collect them first "
                           f"(python -m rl_veteranad.data --data {data_dir}, or python -m rl_veteranad.train.pretrain)")
    try:
        manifest = json.loads(path.read_text())
        if not isinstance(manifest, dict):
            raise ValueError("not a JSON object")  # noqa: TRY004 (reported as a corrupt manifest below)
        for key in ("format_version", "expert", "env_config_hashes", "env_configs", "rig_config_hash", "shards"):
            if key not in manifest:
                raise ValueError(f"key '{key}' is missing")
    except ValueError as error:
        raise DatasetError(f"manifest {path} is corrupt ({error}): delete {data_dir} and collect again") from error
    if manifest["format_version"] != FORMAT_VERSION:
        version = manifest["format_version"]
        changes = "; ".join(FORMAT_CHANGES[v] for v in sorted(FORMAT_CHANGES)
                            if isinstance(version, int) and version < v <= FORMAT_VERSION)
        raise DatasetError(f"dataset at {data_dir} has format version {version}, this code reads "
                           f"version {FORMAT_VERSION}{f' ({changes})' if changes else ''}: collect it again into a "
                           f"new --data dir")
    return manifest


def write_manifest(data_dir: Path, manifest: dict) -> None:
    """Replace the manifest atomically: an interruption leaves the old one or the new one."""
    write_atomic(data_dir / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))


@contextlib.contextmanager
def collection_lock(data_dir: Path):
    """One collection at a time per dataset directory."""
    data_dir.mkdir(parents=True, exist_ok=True)
    descriptor = try_lock(data_dir)
    if descriptor is None:
        raise DatasetError(f"another collection is writing to {data_dir}; wait for it or use another --data dir")
    try:
        yield
    finally:
        os.close(descriptor)
