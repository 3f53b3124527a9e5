"""The val of python -m rl_veteranad.train.ppo (docs/design.md 7): the deterministic actor on the val seeds of each
scenario in ``eval.workers`` processes (envs.metrics: PDMS, at-fault rate, DS), VeteranAD's perception on stored
expert drives of val seeds (BEV IoU, detection, depth), and the order in which vals rank for best.pt
(``eval.best_by``)."""

from __future__ import annotations

import copy
import functools
from pathlib import Path

from torch import nn

from envs.metrics import aggregate, mean_step_score
from envs.rollout import EpisodeTask, run_episodes
from envs.scenarios import resolve_env_configs, scenario_seeds
from policies.checkpoint_policy import ActorPolicy
from policies.veteranad_actor.actor import actor_params
from rl_veteranad.common.config import ConfigError
from rl_veteranad.data import DatasetError
from rl_veteranad.eval.open_loop_metrics import open_loop_test_set, perception_metrics
from rl_veteranad.train.config import PPOConfig
from rl_veteranad.train.ppo_collectors import eval_env_overrides

BEST_KEYS = ("pdms", "at_fault_collision_rate")  # of the overall val scores, what ranks a val (val_rank)


def best_scores(scores: dict | None) -> dict | None:
    """What a checkpoint keeps of the val best.pt holds."""
    return None if scores is None else {k: scores[k] for k in BEST_KEYS}


def val_rank(scores: dict | None, best_by: str) -> tuple[float, ...]:
    """Where a val evaluation's overall ``scores`` stand in the order ``eval.best_by`` (larger is better; None,
    nothing validated yet, stands below all): ``pdms`` by val PDMS; ``at_fault_then_pdms`` by fewer at-fault
    collisions first, then PDMS, because per-step PDMS barely charges a collision: the episode ends there."""
    length = 1 if best_by == "pdms" else 2
    if scores is None or scores["pdms"] is None:
        return (float("-inf"),) * length
    return (scores["pdms"],) if best_by == "pdms" else (-scores["at_fault_collision_rate"], scores["pdms"])


def val_perception_frames(cfg: PPOConfig, run_path: Path, model: nn.Module):
    """The stored expert drives of the first ``eval.perception_episodes`` val seeds per scenario, with their
    labels, made once into ``<run_path>/val_frames``; None when off or for a planner that perceives nothing."""
    if cfg.eval.perception_episodes == 0 or not hasattr(model, "perceive"):
        return None
    try:
        frames, _, _ = open_loop_test_set(run_path / "val_frames", eval_env_overrides(cfg), cfg.scenarios,
                                          cfg.eval.perception_episodes, split="val")
    except DatasetError as error:  # e.g. episodes too short to hold a frame with its logged 4 s future
        raise ConfigError(f"the val frames the perception is measured on: {error}; lengthen the episodes "
                          f"(eval.env.duration) or set eval.perception_episodes=0") from error
    return frames


VAL_PERCEPTION_BAND = "0-40m"  # the band docs/experiments.md reports the perception in
VAL_PERCEPTION_KEYS = ("iou_vehicle", "iou_drivable", "iou_lane_marking", "detection_precision",
                       "detection_recall", "box_position_error", "depth_abs_rel")


def evaluate_perception(model: nn.Module, frames) -> dict[str, float]:
    """VeteranAD's perception metrics (rl_veteranad.eval.open_loop_metrics) on the val frames, within 40 m of the ego
    and where a camera sees."""
    band = perception_metrics(model, frames)[VAL_PERCEPTION_BAND]
    return {k: band[k] for k in VAL_PERCEPTION_KEYS if k in band}


def _val_policy(actor, spec: str) -> ActorPolicy:
    """The val episodes plan eagerly (a copy of the actor, so the collection's stays as it is): their worker
    processes are new at every val, and each would compile the planning again (actor.compile: minutes cold) for a
    dozen episodes, inside the pool's worker timeout."""
    eager = copy.deepcopy(actor)
    actor_params(eager).compiled = False
    return ActorPolicy(eager)


def evaluate_closed_loop(cfg: PPOConfig, actor) -> dict:
    """Per-scenario and overall closed-loop metrics (envs.metrics) of the deterministic actor on val seeds, the
    episodes in ``eval.workers`` processes (each is sent the actor: its weights as they are now)."""
    overrides = eval_env_overrides(cfg)
    configs = resolve_env_configs(cfg.scenarios, overrides)  # the seed splits
    tasks = [EpisodeTask("ppo", scenario, seed) for scenario, config in configs.items()
             for seed in scenario_seeds(config, "val", cfg.eval.episodes)]
    records = run_episodes(tasks, overrides, functools.partial(_val_policy, actor), cfg.eval.workers)
    out = {scenario: aggregate([r for r in records if r.scenario == scenario]) for scenario in configs}
    out["overall"] = aggregate(records)
    out["overall"]["pdms"] = mean_step_score(records, "pdms")
    return out
