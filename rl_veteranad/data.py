"""Expert demonstrations: parallel collection into memory-mapped TensorDict shards, and zero-copy reading.

    python -m rl_veteranad.data --split both          # the data section of configs/pretrain.yaml
    python -m rl_veteranad.data --train-seeds 2 --val-seeds 1 --scenarios merge duration=6

**Collection.** The expert (PDM-Closed by default, any built-in policy by name)
drives the first ``seeds_per_scenario`` seeds of a split of every scenario.
Episodes are grouped into shards of ``shard_size`` seeds; each shard is one task
of a spawn pool (one thread per worker, ``OMP_NUM_THREADS=1``), run in-process
when ``workers == 1``.  A worker keeps a shard's frames in memory (about 135 KB a
frame with the tiny rig) and writes them once.

**A frame** is the state at one plan step of an episode: the observation, the labels, the future the
expert drove (the imitation target), its plan, and what open-loop scoring needs; ``envs.recording`` records
it and lists every field.  A frame is kept only if the episode ran 8 more complete plan steps after it.

**Storage** (``FORMAT_VERSION``)::

    <data_dir>/manifest.json          index of the complete shards + the configs they were collected with
    <data_dir>/shards/<name>/         TensorDict(...).memmap(): meta.json + one <key>.memmap per tensor
    <data_dir>/shards/<name>/shard.json   completion marker: seeds, frames, per-episode outcome, file sizes, checksums

``<name>`` is ``<split>-<scenario>-<first seed>-<last seed>``.  A worker writes
its shard into ``<name>.tmp/``, writes the marker last, then renames the
directory to ``<name>`` (atomic); the main process then records it in the
manifest (atomic replace).  So an interruption (Ctrl-C, kill) leaves at worst a
``.tmp`` directory or a complete-but-unrecorded shard: on resume, ``.tmp``
directories are removed, a complete shard that the manifest misses is verified
and adopted, a recorded shard that fails verification (missing or cut file,
frame count that disagrees with the manifest, missing marker) is deleted and
redone, and only the seeds no complete shard holds are collected.  Reading
(``load_dataset``) verifies every shard the same way before opening it and
refuses a bad one (tensordict itself would silently load a cut memmap file,
zero-filling it, and skip a missing one).

**Config identity.** The manifest holds each scenario's resolved env config
(the camera rig's YAML inlined, display-only keys dropped), its hash
(``env_config_hash``), the rig's hash and the expert.  A run whose config differs
for any scenario, whose rig differs, or that asks for a scenario the dataset was
not created with is refused with the differing keys named: datasets are never
mixed.

**Reading** is zero-copy: ``DemonstrationDataset`` holds the shards' memmapped
TensorDicts; ``ds[i]`` is a TensorDict of memmap views (do not write into it),
``ds.get_batch(indices)`` gathers a batch (the only copy), and ``__getitems__``
lets ``torch.utils.data.DataLoader(ds, batch_size=..., collate_fn=lambda b: b)``
fetch whole batches at once.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import fcntl
import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

import envs  # registers the veteranad/* scenarios; code_hash reads its sources
import policies
from rl_veteranad.common.config import ConfigError, differences, load_yaml, merge, parse_overrides
from envs.recording import (FUTURE_AGENTS, FUTURE_HORIZON, ROUTE_AHEAD, ROUTE_BEHIND, ROUTE_POINTS, ROUTE_SPACING,
                             run_expert_episode)
from envs.rollout import ScenarioEnvs
from envs.scenarios import SCENARIOS, resolve_env_configs, scenario_seeds
from envs.tracker import PLAN_DT, PLAN_STEPS
from policies import make_policy
from rl_veteranad.common.files import write_atomic
from rl_veteranad.common.pools import spawn_pool

FORMAT_VERSION = 2  # 2: the open-loop scoring fields (ego_state, agent_*, route_*)
FORMAT_CHANGES = {2: "version 2 added the fields open-loop PDMS scoring needs (ego_state, agent_futures, agent_valid, "
                     "agent_size, agent_static, route_xy, route_speed_limit)"}
MANIFEST = "manifest.json"
MARKER = "shard.json"
SHARDS = "shards"
TMP_SUFFIX = ".tmp"
DEFAULT_EXPERT = "pdm-closed"
# keys of the env config that only affect highway-env's display, never a frame: left out of the hash
DISPLAY_KEYS = ("offscreen_rendering", "render_agent", "real_time_rendering", "manual_control", "screen_width",
                "screen_height", "centering_position", "scaling", "show_trajectories")


class DatasetError(ValueError):
    """Missing, incomplete, corrupt or mismatched demonstrations; the message names the problem and the fix."""


# ------------------------------------------------------------ config identity
def resolved_rig_config(cameras: Any) -> dict | None:
    """The camera rig a config's ``cameras`` entry names, as data: its name and its YAML (or the inline config)."""
    if cameras is None:
        return None
    if isinstance(cameras, (dict, list)):
        return {"name": None, "config": copy.deepcopy(cameras)}
    path = Path(cameras)
    if path.suffix not in (".yaml", ".yml"):
        path = Path("env/cameras") / f"{cameras}.yaml"
    return {"name": str(cameras), "config": load_yaml(path)}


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


def _hash(data: Any) -> str:
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"), default=_jsonable)
    return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def env_config_hash(config: dict) -> str:
    """Hash of a resolved env config (``env.unwrapped.config``) including its camera rig's content (canonical JSON)."""
    return _hash(resolved_env_config(config))


def code_hash() -> str:
    """Hash of the sources that make a frame (``envs/``, ``policies/``): recorded, and warned about when it changes."""
    digest = hashlib.sha256()
    for package in (envs, policies):
        for path in sorted(Path(package.__file__).parent.glob("*.py")):
            digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()[:16]


def rig_config_hash(config: dict) -> str:
    """Hash of the camera rig an env config uses (its YAML content, not only its name)."""
    return _hash(resolved_rig_config(config.get("cameras")))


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
        new_hash = _hash(resolved)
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


# ------------------------------------------------------------------ manifest
def _new_manifest(env_configs: dict[str, dict], expert: str, future_agents: int = FUTURE_AGENTS) -> dict:
    resolved = {s: resolved_env_config(c) for s, c in env_configs.items()}
    hashes = {s: _hash(c) for s, c in resolved.items()}
    rigs = {rig_config_hash(c) for c in env_configs.values()}
    if len(rigs) != 1:
        raise ConfigError(f"the scenarios of one dataset must share a camera rig; got rig hashes {sorted(rigs)}")
    return {
        "format_version": FORMAT_VERSION,
        "expert": expert,
        "env_config_hash": _hash(hashes),  # dataset-wide: over the per-scenario hashes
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
                           f"(python -m rl_veteranad.data --data {data_dir}, or python -m rl_veteranad.pretrain)")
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


def _write_manifest(data_dir: Path, manifest: dict) -> None:
    write_atomic(data_dir / MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))


@contextlib.contextmanager
def _exclusive(data_dir: Path):
    """One collection at a time per dataset directory."""
    data_dir.mkdir(parents=True, exist_ok=True)
    with open(data_dir / ".lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as error:
            raise DatasetError(f"another collection is writing to {data_dir}; wait for it or use another --data dir"
                               ) from error
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


# -------------------------------------------------------------------- shards
def shard_name(split: str, scenario: str, seeds: Sequence[int]) -> str:
    return f"{split}-{scenario}-{seeds[0]:07d}-{seeds[-1]:07d}"


def _files(shard_dir: Path) -> dict[str, int]:
    return {
        str(p.relative_to(shard_dir)): p.stat().st_size
        for p in sorted(shard_dir.rglob("*")) if p.is_file() and p.name != MARKER
    }


def _checksum(path: Path) -> str:
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def write_shard(shard_dir: str | Path, frames: dict[str, torch.Tensor], marker: dict) -> dict:
    """Write ``frames`` (key -> (N, ...) tensor) as a complete shard at ``shard_dir``; returns the marker.

    Written into ``<shard_dir>.tmp`` with the marker last, then renamed into place: ``shard_dir`` either
    does not exist or is complete.
    """
    shard_dir = Path(shard_dir)
    tmp = shard_dir.with_name(shard_dir.name + TMP_SUFFIX)
    shutil.rmtree(tmp, ignore_errors=True)
    count = {int(v.shape[0]) for v in frames.values()}
    if len(count) != 1:
        raise ValueError(f"all frame tensors need the same length, got {sorted(count)}")
    n = count.pop()
    TensorDict({k: torch.as_tensor(v) for k, v in frames.items()}, batch_size=[n]).memmap(tmp)
    files = _files(tmp)
    marker = {
        **marker,
        "format_version": FORMAT_VERSION,
        "frames": n,
        "keys": {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in frames.items()},
        "files": files,
        "checksums": {name: _checksum(tmp / name) for name in files},
    }
    (tmp / MARKER).write_text(json.dumps(marker, indent=1, sort_keys=True))
    if shard_dir.exists():
        shutil.rmtree(shard_dir)
    os.replace(tmp, shard_dir)
    return marker


def verify_shard(shard_dir: str | Path, record: dict | None = None, checksums: bool = False) -> dict:
    """The shard's marker if the shard is complete (and matches its manifest ``record``), else DatasetError.

    Checks: the directory and its marker exist and parse; every file the marker lists is there with its
    size (``checksums``: and its content hash); the frame count agrees with the manifest and tensordict's
    metadata.
    """
    shard_dir = Path(shard_dir)
    name = shard_dir.name
    if not shard_dir.is_dir():
        raise DatasetError(f"shard {name} is missing ({shard_dir} does not exist)")
    try:
        marker = json.loads((shard_dir / MARKER).read_text())
        files, frames = marker["files"], int(marker["frames"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise DatasetError(f"shard {name} is incomplete: its completion marker {MARKER} is missing or invalid "
                           f"({type(error).__name__}: {error})") from error
    present = _files(shard_dir)
    for rel, size in files.items():
        if rel not in present:
            raise DatasetError(f"shard {name} is truncated: file {rel} is missing")
        if present[rel] != size:
            raise DatasetError(f"shard {name} is truncated: file {rel} has {present[rel]} bytes, {size} were written")
    if record is not None:
        for key in ("frames", "seeds", "scenario", "split"):
            if record.get(key) != marker.get(key):
                raise DatasetError(f"shard {name}: the manifest says {key}={record.get(key)!r}, the shard's "
                                   f"marker says {marker.get(key)!r}")
    try:
        meta = json.loads((shard_dir / "meta.json").read_text())
        if meta["shape"][:1] != [frames]:
            raise DatasetError(f"shard {name}: tensordict metadata holds {meta['shape'][:1]} frames, the marker {frames}")
    except (OSError, ValueError, KeyError) as error:
        raise DatasetError(f"shard {name}: tensordict metadata unreadable ({error})") from error
    if checksums:
        for rel, digest in marker["checksums"].items():
            if _checksum(shard_dir / rel) != digest:
                raise DatasetError(f"shard {name} is corrupt: the content of {rel} changed since it was written")
    return marker


def load_shard(shard_dir: str | Path, record: dict | None = None, checksums: bool = False) -> TensorDict:
    """A verified shard's frames as a memory-mapped TensorDict (batch size = frames)."""
    verify_shard(shard_dir, record, checksums)
    return TensorDict.load_memmap(shard_dir)


# ---------------------------------------------------------------- episodes
@dataclass
class ShardTask:
    name: str
    split: str
    scenario: str
    seeds: tuple[int, ...]
    expert: str
    shard_dir: str
    env_config_hash: str = ""
    code_hash: str = ""
    future_agents: int = FUTURE_AGENTS


def collect_shard(task: ShardTask, scenario_envs: ScenarioEnvs) -> dict:
    """Drive a shard's episodes in its scenario's env and write it (complete or not at all); returns the marker."""
    env = scenario_envs[task.scenario]
    policy = make_policy(task.expert)
    parts, episodes = [], []
    for seed in task.seeds:
        try:
            frames, summary = run_expert_episode(env, policy, task.scenario, seed, task.future_agents)
        except Exception as error:  # name the episode; the shards already complete stay complete
            raise RuntimeError(f"collecting shard {task.name}: {task.scenario} seed {seed} failed with "
                               f"{type(error).__name__}: {error}") from error
        parts.append(frames)
        episodes.append(summary)
    frames = {k: torch.from_numpy(np.concatenate([p[k] for p in parts])) for k in parts[0]}
    marker = {"name": task.name, "split": task.split, "scenario": task.scenario, "seeds": list(task.seeds),
              "expert": task.expert, "env_config_hash": task.env_config_hash, "code_hash": task.code_hash,
              "future_agents": task.future_agents, "episodes": episodes}
    return write_shard(task.shard_dir, frames, marker)


_worker_envs: ScenarioEnvs | None = None  # one per worker process, made by the pool's initializer


def _start_worker(env_overrides: dict) -> None:
    global _worker_envs
    _worker_envs = ScenarioEnvs(env_overrides)


def _collect_in_worker(task: ShardTask) -> dict:
    return collect_shard(task, _worker_envs)


# ---------------------------------------------------------------- collection
def _record(marker: dict) -> dict:
    keys = ("split", "scenario", "seeds", "expert", "frames")
    return {**{k: marker[k] for k in keys}, "env_config_hash": marker.get("env_config_hash"),
            "code_hash": marker.get("code_hash"), "episodes": len(marker["episodes"]),
            "collisions": sum(e["collision"] for e in marker["episodes"]),
            "failures": sum(e["failure"] is not None for e in marker["episodes"])}


def _reconcile(data_dir: Path, manifest: dict) -> list[str]:
    """Drop recorded shards that fail verification, remove ``.tmp`` leftovers, adopt complete unrecorded shards.

    Returns what was done, one line each.
    """
    shards_dir = data_dir / SHARDS
    notes = []
    for name, record in list(manifest["shards"].items()):
        try:
            verify_shard(shards_dir / name, record)
        except DatasetError as error:
            notes.append(f"redoing {name}: {error}")
            del manifest["shards"][name]
            shutil.rmtree(shards_dir / name, ignore_errors=True)
    covered = {(r["split"], r["scenario"], s) for r in manifest["shards"].values() for s in r["seeds"]}
    for path in sorted(shards_dir.glob("*")) if shards_dir.exists() else []:
        if path.name in manifest["shards"]:
            continue
        if path.name.endswith(TMP_SUFFIX):
            notes.append(f"removing half-written shard {path.name}")
            shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink()
            continue
        try:
            marker = verify_shard(path)
            fits = (marker.get("scenario") in manifest["env_config_hashes"]
                    and marker.get("env_config_hash") == manifest["env_config_hashes"][marker["scenario"]]
                    and marker.get("expert") == manifest["expert"] and marker.get("name") == path.name
                    and marker.get("format_version") == FORMAT_VERSION
                    and marker.get("future_agents") == manifest.get("future_agents")
                    and not any((marker["split"], marker["scenario"], s) in covered for s in marker["seeds"]))
        except DatasetError:
            fits = False
        if fits:
            notes.append(f"adopting complete shard {path.name} (written before an interruption)")
            manifest["shards"][path.name] = _record(marker)
            covered |= {(marker["split"], marker["scenario"], s) for s in marker["seeds"]}
        else:
            notes.append(f"removing incomplete or foreign shard {path.name}")
            shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink()
    return notes


def _plan_tasks(data_dir: Path, manifest: dict, env_configs: dict[str, dict], split: str, seeds_per_scenario: int,
                shard_size: int, expert: str, future_agents: int = FUTURE_AGENTS) -> list[ShardTask]:
    """Shards for the seeds no complete shard holds, interleaved across scenarios."""
    per_scenario = []
    for scenario, config in env_configs.items():
        wanted = scenario_seeds(config, split, seeds_per_scenario)
        covered = {s for r in manifest["shards"].values() if (r["split"], r["scenario"]) == (split, scenario)
                   for s in r["seeds"]}
        remaining = [s for s in wanted if s not in covered]
        chunks = [tuple(remaining[i: i + shard_size]) for i in range(0, len(remaining), shard_size)]
        per_scenario.append([
            ShardTask(shard_name(split, scenario, c), split, scenario, c, expert,
                      str(data_dir / SHARDS / shard_name(split, scenario, c)), manifest["env_config_hashes"][scenario],
                      future_agents=future_agents)
            for c in chunks
        ])
    # round robin: long (highway) and short (roundabout) episodes share the workers evenly
    length = max((len(g) for g in per_scenario), default=0)
    tasks = [g[i] for i in range(length) for g in per_scenario if i < len(g)]
    return tasks


@dataclass
class CollectionSummary:
    data_dir: str
    split: str
    shards_skipped: int  # already complete
    shards_collected: int
    episodes_collected: int
    frames_collected: int
    frames_total: int  # of the split and scenarios asked for, after this run
    seconds: float
    notes: list[str] = field(default_factory=list)

    @property
    def frames_per_second(self) -> float:
        return self.frames_collected / self.seconds if self.seconds > 0 else 0.0


def collect(
    data_dir: str | Path,
    env_overrides: dict | None = None,
    scenarios: Sequence[str] = SCENARIOS,
    seeds_per_scenario: int = 4,
    split: str = "train",
    workers: int = 1,
    shard_size: int = 4,
    expert: str = DEFAULT_EXPERT,
    progress: bool = True,
    on_shard: Callable[[dict], None] | None = None,
    future_agents: int = FUTURE_AGENTS,
) -> CollectionSummary:
    """Collect (or finish collecting) the expert's demonstrations of ``split`` into ``data_dir``.

    Resumable: complete shards are skipped, half-written ones redone.  ``on_shard(record)`` is called after
    each shard is recorded in the manifest.  Refuses (DatasetError) a ``data_dir`` collected with another
    env config, rig, expert, scenario set or ``future_agents`` (objects whose logged futures each frame keeps).
    """
    start = time.perf_counter()
    data_dir = Path(data_dir)
    if seeds_per_scenario < 0 or shard_size < 1 or workers < 1 or future_agents < 1:
        raise ConfigError(f"need seeds_per_scenario >= 0, shard_size >= 1, workers >= 1 and future_agents >= 1; got "
                          f"{seeds_per_scenario}, {shard_size}, {workers}, {future_agents}")
    env_overrides = dict(env_overrides or {})
    scenarios = list(dict.fromkeys(scenarios))
    make_policy(expert)  # an unknown expert fails here, before any work
    env_configs = resolve_env_configs(scenarios, env_overrides)
    for config in env_configs.values():
        if not config["compute_labels"]:
            raise ConfigError("demonstrations store the BEV and box labels: do not override compute_labels=false")
        if abs(1.0 / config["policy_frequency"] - PLAN_DT) > 1e-9:
            raise ConfigError(f"future plans are poses {PLAN_DT} s apart, one per plan step: policy_frequency must "
                              f"be {1 / PLAN_DT:g}, got {config['policy_frequency']}")
        scenario_seeds(config, split, seeds_per_scenario)  # an unknown split or too many seeds fails here

    with _exclusive(data_dir):
        if (data_dir / MANIFEST).exists():
            manifest = read_manifest(data_dir)
            check_env_configs(data_dir, manifest, env_configs, expert)
            if manifest.get("future_agents") != future_agents:
                raise DatasetError(f"dataset at {data_dir} keeps the logged futures of {manifest.get('future_agents')} "
                                   f"agents a frame, this run asks for {future_agents}: use a new --data dir, or "
                                   f"rerun with future_agents={manifest.get('future_agents')}")
        else:
            manifest = _new_manifest(env_configs, expert, future_agents)
            _write_manifest(data_dir, manifest)
        notes = _reconcile(data_dir, manifest)
        current_code = code_hash()
        older = sorted({r.get("code_hash") for r in manifest["shards"].values()} - {current_code})
        if older:
            notes.append(f"the envs/ and policies/ sources changed since some shards were collected (code hash "
                         f"{', '.join(map(str, older))}, now {current_code}): new shards may not match them; "
                         f"use a new --data dir for a dataset from one code version")
        for note in notes:
            print(f"[data] {note}", file=sys.stderr)
        _write_manifest(data_dir, manifest)
        tasks = _plan_tasks(data_dir, manifest, env_configs, split, seeds_per_scenario, shard_size, expert,
                            future_agents)
        for task in tasks:
            task.code_hash = current_code
        skipped = sum(1 for r in manifest["shards"].values() if r["split"] == split and r["scenario"] in env_configs)
        collected = episodes = frames = 0
        if tasks:
            (data_dir / SHARDS).mkdir(exist_ok=True)
            bar = tqdm(total=sum(len(t.seeds) for t in tasks), desc=f"demonstrations ({split})", unit="episode",
                       disable=not progress)
            with contextlib.ExitStack() as stack:
                stack.enter_context(bar)
                if workers == 1:
                    scenario_envs = ScenarioEnvs(env_overrides)
                    stack.callback(scenario_envs.close)
                    markers = (collect_shard(task, scenario_envs) for task in tasks)
                else:
                    pool = stack.enter_context(spawn_pool(min(workers, len(tasks)), _start_worker, (env_overrides,)))
                    markers = pool.imap_unordered(_collect_in_worker, tasks)
                for marker in markers:
                    record = _record(marker)
                    verify_shard(data_dir / SHARDS / marker["name"], record)
                    manifest["shards"][marker["name"]] = record
                    _write_manifest(data_dir, manifest)
                    collected += 1
                    episodes += record["episodes"]
                    frames += record["frames"]
                    bar.update(record["episodes"])
                    bar.set_postfix(frames=frames)
                    if on_shard is not None:
                        on_shard(record)
        total = sum(r["frames"] for r in manifest["shards"].values()
                    if r["split"] == split and r["scenario"] in env_configs)
    return CollectionSummary(str(data_dir), split, skipped, collected, episodes, frames, total,
                             time.perf_counter() - start, notes)


def collect_from_config(data_config: dict, progress: bool = True) -> dict[str, CollectionSummary]:
    """Collect the train and val splits as configs/pretrain.yaml's ``data`` section says."""
    out = {}
    for split, count in (("train", data_config["train_seeds"]), ("val", data_config["val_seeds"])):
        out[split] = collect(
            data_config["root"], env_overrides=data_config.get("env") or {}, scenarios=data_config["scenarios"],
            seeds_per_scenario=count, split=split, workers=data_config["workers"],
            shard_size=data_config["shard_size"], expert=data_config.get("expert", DEFAULT_EXPERT), progress=progress,
            future_agents=data_config.get("future_agents", FUTURE_AGENTS),
        )
    return out


# ------------------------------------------------------------------- reading
class DemonstrationDataset(torch.utils.data.Dataset):
    """The complete shards of one split as one indexable dataset, without copying them into memory.

    Frames are ordered by scenario (``SCENARIOS`` order), then seed, then step, whatever order the shards
    were collected in.
    """

    def __init__(self, data_dir: str | Path, split: str, manifest: dict, names: list[str], shards: list[TensorDict]):
        self.data_dir = Path(data_dir)
        self.split = split
        self.manifest = manifest
        self.shard_names = names
        self.shards = shards
        lengths = torch.tensor([int(td.batch_size[0]) for td in shards], dtype=torch.long)
        self._ends = torch.cumsum(lengths, 0)
        self._starts = self._ends - lengths

    @property
    def env_config_hash(self) -> str:
        return self.manifest["env_config_hash"]

    @property
    def rig_config_hash(self) -> str:
        return self.manifest["rig_config_hash"]

    @property
    def scenarios(self) -> list[str]:
        return sorted({self.manifest["shards"][n]["scenario"] for n in self.shard_names}, key=SCENARIOS.index)

    def keys(self) -> list[str]:
        return sorted(self.shards[0].keys()) if self.shards else []

    def __len__(self) -> int:
        return int(self._ends[-1]) if len(self.shards) else 0

    def _locate(self, index: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        n = len(self)
        index = torch.where(index < 0, index + n, index)
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= n):
            raise IndexError(f"frame index out of range for a dataset of {n} frames")
        shard = torch.searchsorted(self._ends, index, right=True)
        return shard, index - self._starts[shard]

    def __getitem__(self, index: int) -> TensorDict:
        if isinstance(index, slice):
            return self.get_batch(range(len(self))[index])
        if not isinstance(index, (int, np.integer)) and not (torch.is_tensor(index) and index.ndim == 0):
            return self.get_batch(index)
        shard, local = self._locate(torch.tensor([int(index)]))
        return self.shards[int(shard)][int(local)]

    def get_batch(self, indices) -> TensorDict:
        """Frames at ``indices`` (any order, repeats allowed) as one TensorDict of batch size len(indices)."""
        index = torch.as_tensor(list(indices) if isinstance(indices, range) else indices, dtype=torch.long).reshape(-1)
        shard, local = self._locate(index)
        pieces, positions = [], []
        for s in torch.unique(shard).tolist():
            mask = shard == s
            pieces.append(self.shards[s][local[mask]])
            positions.append(torch.nonzero(mask).reshape(-1))
        if not pieces:
            return self.shards[0][:0].clone() if self.shards else TensorDict({}, batch_size=[0])
        batch = torch.cat(pieces) if len(pieces) > 1 else pieces[0]
        if len(pieces) == 1:
            return batch
        return batch[torch.argsort(torch.cat(positions))]

    def __getitems__(self, indices: list[int]) -> TensorDict:  # torch DataLoader's batched fetch
        return self.get_batch(indices)

    def column(self, key: str) -> torch.Tensor:
        """One field over the whole split, e.g. ``future_plan`` (N, 8, 3) for the anchors (a copy)."""
        if not self.shards:
            raise DatasetError(f"the '{self.split}' split at {self.data_dir} holds no frames")
        return torch.cat([td[key].as_subclass(torch.Tensor) for td in self.shards])


def load_dataset(data_dir: str | Path, split: str = "train", scenarios: Sequence[str] | None = None,
                 env_configs: dict[str, dict] | None = None, checksums: bool = False) -> DemonstrationDataset:
    """The complete shards of ``split`` (optionally only some scenarios), each verified before it is opened.

    ``env_configs`` (scenario -> resolved env config): refuse a dataset collected with another config.
    ``checksums``: also compare every file's content hash (reads every byte once).
    """
    data_dir = Path(data_dir)
    manifest = read_manifest(data_dir)
    if env_configs is not None:
        check_env_configs(data_dir, manifest, env_configs)
    wanted = set(scenarios) if scenarios is not None else None
    names = sorted(
        (n for n, r in manifest["shards"].items()
         if r["split"] == split and (wanted is None or r["scenario"] in wanted)),
        key=lambda n: (SCENARIOS.index(manifest["shards"][n]["scenario"]), manifest["shards"][n]["seeds"][0]),
    )
    if not names:
        raise DatasetError(f"no complete '{split}' shards at {data_dir}"
                           f"{'' if wanted is None else f' for scenarios {sorted(wanted)}'}: collect them first "
                           f"(python -m rl_veteranad.data --data {data_dir} --split {split})")
    shards, kept = [], []
    layout = None
    for name in names:
        record = manifest["shards"][name]
        try:
            marker = verify_shard(data_dir / SHARDS / name, record, checksums)
        except DatasetError as error:
            raise DatasetError(f"dataset at {data_dir}: {error}; rerun the collection with the same arguments to "
                               f"redo it") from error
        if layout is None:
            layout = marker["keys"]
        elif marker["keys"] != layout:
            raise DatasetError(f"dataset at {data_dir}: shard {name} stores {marker['keys']}, other shards {layout}")
        if record["frames"]:
            shards.append(TensorDict.load_memmap(data_dir / SHARDS / name))
            kept.append(name)
    return DemonstrationDataset(data_dir, split, manifest, kept, shards)


# ----------------------------------------------------------------------- CLI
def main(argv: list[str] | None = None) -> None:
    defaults = load_yaml("pretrain.yaml")["data"]
    parser = argparse.ArgumentParser(prog="python -m rl_veteranad.data",
                                     description="Collect expert demonstrations (resumable) into a dataset directory.")
    parser.add_argument("--data", default=defaults["root"], help="dataset directory (default: %(default)s)")
    parser.add_argument("--split", choices=("train", "val", "both"), default="both")
    parser.add_argument("--scenarios", nargs="+", choices=SCENARIOS, default=defaults["scenarios"])
    parser.add_argument("--train-seeds", type=int, default=defaults["train_seeds"], help="episodes per scenario")
    parser.add_argument("--val-seeds", type=int, default=defaults["val_seeds"], help="episodes per scenario")
    parser.add_argument("--shard-size", type=int, default=defaults["shard_size"], help="episodes per shard")
    parser.add_argument("--workers", type=int, default=defaults["workers"])
    parser.add_argument("--expert", default=defaults.get("expert", DEFAULT_EXPERT))
    parser.add_argument("--future-agents", type=int, default=defaults.get("future_agents", FUTURE_AGENTS),
                        help="objects per frame whose logged futures are kept, for open-loop scoring")
    parser.add_argument("overrides", nargs="*", metavar="key.sub=value", help="env-config overrides")
    args = parser.parse_intermixed_args(argv)
    config = {**defaults, "root": args.data, "scenarios": args.scenarios, "train_seeds": args.train_seeds,
              "val_seeds": args.val_seeds, "shard_size": args.shard_size, "workers": args.workers,
              "expert": args.expert, "future_agents": args.future_agents}
    try:
        config["env"] = merge(defaults.get("env") or {}, parse_overrides(args.overrides), strict=False)
        splits = ("train", "val") if args.split == "both" else (args.split,)
        for split in splits:
            summary = collect(config["root"], config["env"], config["scenarios"], config[f"{split}_seeds"], split,
                              config["workers"], config["shard_size"], config["expert"],
                              future_agents=config["future_agents"])
            print(f"{split}: {summary.frames_total} frames in {args.data} ({summary.shards_collected} shards "
                  f"collected, {summary.shards_skipped} already complete; {summary.frames_collected} frames in "
                  f"{summary.seconds:.1f} s = {summary.frames_per_second:.1f} frames/s)")
    except ValueError as error:  # ConfigError, DatasetError
        parser.error(str(error))
    except KeyboardInterrupt:
        print(f"\ninterrupted: the complete shards in {args.data} are kept; rerun the same command to resume",
              file=sys.stderr)
        raise SystemExit(130) from None


if __name__ == "__main__":
    main()
