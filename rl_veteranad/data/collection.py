"""Collection: the expert's episodes of every scenario, in shards, on a worker pool; resumable."""

from __future__ import annotations

import contextlib
import shutil
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from envs.recording import FUTURE_AGENTS, run_expert_episode
from envs.rollout import ScenarioEnvs
from envs.scenarios import SCENARIOS, resolve_env_configs, scenario_seeds
from envs.tracker import PLAN_DT
from policies import make_policy
from rl_veteranad.common.config import ConfigError
from rl_veteranad.common.pools import TIMEOUT_S, map_in_workers
from rl_veteranad.data.config import DataConfig
from rl_veteranad.data.identity import check_env_configs, code_hash
from rl_veteranad.data.layout import FORMAT_VERSION, MANIFEST, SHARDS, TMP_SUFFIX, DatasetError, shard_name
from rl_veteranad.data.manifest import collection_lock, new_manifest, read_manifest, write_manifest
from rl_veteranad.data.shards import verify_shard, write_shard

DEFAULT_EXPERT = "pdm-closed"


@dataclass
class ShardTask:
    """One pool task: a shard's seeds of one scenario, and what its marker records."""

    name: str
    split: str
    scenario: str
    seeds: tuple[int, ...]
    expert: str
    shard_dir: str
    env_config_hash: str = ""
    code_hash: str = ""
    future_agents: int = FUTURE_AGENTS
    plan_noise: float = 0.0


def collect_shard(task: ShardTask, scenario_envs: ScenarioEnvs) -> dict:
    """Drive a shard's episodes in its scenario's env and write it (complete or not at all); returns the marker."""
    env = scenario_envs[task.scenario]
    policy = make_policy(task.expert)
    parts, episodes = [], []
    for seed in task.seeds:
        try:
            frames, summary = run_expert_episode(env, policy, task.scenario, seed, task.future_agents,
                                                  task.plan_noise)
        except Exception as error:  # name the episode; the shards already complete stay complete
            raise RuntimeError(f"collecting shard {task.name}: {task.scenario} seed {seed} failed with "
                               f"{type(error).__name__}: {error}") from error
        parts.append(frames)
        episodes.append(summary)
    frames = {k: torch.from_numpy(np.concatenate([p[k] for p in parts])) for k in parts[0]}
    marker = {"name": task.name, "split": task.split, "scenario": task.scenario, "seeds": list(task.seeds),
              "expert": task.expert, "env_config_hash": task.env_config_hash, "code_hash": task.code_hash,
              "future_agents": task.future_agents, "plan_noise": task.plan_noise, "episodes": episodes}
    return write_shard(task.shard_dir, frames, marker)


_worker_envs: ScenarioEnvs | None = None  # one per worker process, made by the pool's initializer


def _start_worker(env_overrides: dict) -> None:
    global _worker_envs
    _worker_envs = ScenarioEnvs(env_overrides)


def _collect_in_worker(task: ShardTask) -> dict:
    return collect_shard(task, _worker_envs)


def _record(marker: dict) -> dict:
    keys = ("split", "scenario", "seeds", "expert", "frames")
    return {**{k: marker[k] for k in keys}, "env_config_hash": marker.get("env_config_hash"),
            "code_hash": marker.get("code_hash"), "plan_noise": marker.get("plan_noise", 0.0),
            "episodes": len(marker["episodes"]),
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


def _plan_tasks(data_dir: Path, manifest: dict, env_configs: dict[str, dict], split: str,
                seeds_per_scenario: dict[str, int], shard_size: int, expert: str, future_agents: int = FUTURE_AGENTS
                ) -> list[ShardTask]:
    """Shards for the seeds no complete shard holds, interleaved across scenarios."""
    per_scenario = []
    for scenario, config in env_configs.items():
        wanted = scenario_seeds(config, split, seeds_per_scenario[scenario])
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
    seeds_per_scenario: int | Mapping[str, int] = 4,
    split: str = "train",
    workers: int = 1,
    shard_size: int = 4,
    expert: str = DEFAULT_EXPERT,
    progress: bool = True,
    on_shard: Callable[[dict], None] | None = None,
    future_agents: int = FUTURE_AGENTS,
    plan_noise: float = 0.0,
    worker_timeout_s: float = TIMEOUT_S,
    stopped: Callable[[], bool] = lambda: False,
) -> CollectionSummary:
    """Collect (or finish collecting) the expert's demonstrations of ``split`` into ``data_dir``.

    ``plan_noise`` [rad]: the std of the rotation each executed expert plan is perturbed by
    (``envs.recording.run_expert_episode``); one split holds one noise level.  ``worker_timeout_s``: without a
    finished shard for that long, a worker is taken to have hung and its shards are collected again
    (``common.pools.map_in_workers``).  Once ``stopped()`` is true (Ctrl-C / SIGTERM) it returns after the
    shard in hand, the finished ones recorded.

    Resumable: complete shards are skipped, half-written ones redone.  ``on_shard(record)`` is called after
    each shard is recorded in the manifest.  Refuses (DatasetError) a ``data_dir`` collected with another
    env config, rig, expert, scenario set or ``future_agents`` (objects whose logged futures each frame keeps).
    """
    start = time.perf_counter()
    data_dir = Path(data_dir)
    scenarios = list(dict.fromkeys(scenarios))
    counts = (dict(seeds_per_scenario) if isinstance(seeds_per_scenario, Mapping)
              else dict.fromkeys(scenarios, seeds_per_scenario))
    if set(counts) != set(scenarios):
        raise ConfigError(f"seeds_per_scenario names {sorted(counts)}, the scenarios are {sorted(scenarios)}")
    if min(counts.values(), default=0) < 0 or shard_size < 1 or workers < 1 or future_agents < 1 or plan_noise < 0:
        raise ConfigError(f"need seeds_per_scenario >= 0, shard_size >= 1, workers >= 1, future_agents >= 1 and "
                          f"plan_noise >= 0; got {seeds_per_scenario}, {shard_size}, {workers}, {future_agents}, "
                          f"{plan_noise}")
    env_overrides = dict(env_overrides or {})
    make_policy(expert)  # an unknown expert fails here, before any work
    env_configs = resolve_env_configs(scenarios, env_overrides)
    for config in env_configs.values():
        if not config["compute_labels"]:
            raise ConfigError("demonstrations store the BEV and box labels: do not override compute_labels=false")
        if abs(1.0 / config["policy_frequency"] - PLAN_DT) > 1e-9:
            raise ConfigError(f"future plans are poses {PLAN_DT} s apart, one per plan step: policy_frequency must "
                              f"be {1 / PLAN_DT:g}, got {config['policy_frequency']}")
    for scenario, config in env_configs.items():
        scenario_seeds(config, split, counts[scenario])  # an unknown split or too many seeds fails here

    with collection_lock(data_dir):
        if (data_dir / MANIFEST).exists():
            manifest = read_manifest(data_dir)
            check_env_configs(data_dir, manifest, env_configs, expert)
            if manifest.get("future_agents") != future_agents:
                raise DatasetError(f"dataset at {data_dir} keeps the logged futures of {manifest.get('future_agents')} "
                                   f"agents a frame, this run asks for {future_agents}: use a new --data dir, or "
                                   f"rerun with future_agents={manifest.get('future_agents')}")
        else:
            manifest = new_manifest(env_configs, expert, future_agents)
            write_manifest(data_dir, manifest)
        notes = _reconcile(data_dir, manifest)
        noise_levels = {r["split"]: r.get("plan_noise", 0.0) for r in manifest["shards"].values()}
        if split in noise_levels and noise_levels[split] != plan_noise:
            raise DatasetError(f"the {split} split at {data_dir} was collected with plan_noise "
                               f"{noise_levels[split]}, this run asks for {plan_noise}: use a new data dir, or rerun "
                               f"with plan_noise {noise_levels[split]}")
        current_code = code_hash()
        older = sorted({r.get("code_hash") for r in manifest["shards"].values()} - {current_code})
        if older:
            notes.append(f"the envs/ and policies/ sources changed since some shards were collected (code hash "
                         f"{', '.join(map(str, older))}, now {current_code}): new shards may not match them; "
                         f"use a new --data dir for a dataset from one code version")
        for note in notes:
            print(f"[data] {note}", file=sys.stderr)
        write_manifest(data_dir, manifest)
        tasks = _plan_tasks(data_dir, manifest, env_configs, split, counts, shard_size, expert,
                            future_agents)
        for task in tasks:
            task.code_hash, task.plan_noise = current_code, plan_noise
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
                    markers = map_in_workers(_collect_in_worker, tasks, workers, _start_worker, (env_overrides,),
                                             ordered=False, timeout_s=worker_timeout_s, stopped=stopped)
                    stack.callback(markers.close)  # a stop ends the pool here
                for marker in markers:
                    record = _record(marker)
                    verify_shard(data_dir / SHARDS / marker["name"], record)
                    manifest["shards"][marker["name"]] = record
                    write_manifest(data_dir, manifest)
                    collected += 1
                    episodes += record["episodes"]
                    frames += record["frames"]
                    bar.update(record["episodes"])
                    bar.set_postfix(frames=frames)
                    if on_shard is not None:
                        on_shard(record)
                    if stopped():
                        break
        total = sum(r["frames"] for r in manifest["shards"].values()
                    if r["split"] == split and r["scenario"] in env_configs)
    return CollectionSummary(str(data_dir), split, skipped, collected, episodes, frames, total,
                             time.perf_counter() - start, notes)


def collect_from_config(data: DataConfig, progress: bool = True, stopped: Callable[[], bool] = lambda: False
                        ) -> dict[str, CollectionSummary]:
    """Collect the train and val splits as configs/pretrain.yaml's ``data`` section says (``stopped``: see
    ``collect``; the val split is not started once it is true)."""
    out = {}
    for split in ("train", "val"):
        if stopped():
            break
        out[split] = collect(data.root, env_overrides=data.env, scenarios=data.scenarios,
                             seeds_per_scenario=data.seeds_per_scenario(split),
                             split=split, workers=data.workers, shard_size=data.shard_size, expert=data.expert,
                             progress=progress, plan_noise=data.train_plan_noise if split == "train" else 0.0,
                             worker_timeout_s=data.worker_timeout_s, stopped=stopped)
    return out
