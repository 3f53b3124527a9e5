"""Open-loop PDMS of plans on logged frames: the navtest analogue (docs/design.md section 5, use 1).

A demonstration frame (``rl_veteranad.data``, format version 2) logs what
NAVSIM's non-reactive simulation needs: the ego's world state, the logged
futures of the objects around it (4.9 s at 10 Hz: the 4 s horizon plus the
0.9 s TTC look-ahead), the route near it and the scenario, whose road network
is highway-env's own.  Each plan is

1. turned from the frame's ego frame into the world (``envs.frames.ego_to_world``),
2. tracked from the logged ego state for 4 s at the simulation rate
   (``envs.tracker.rollout``: the controller and bicycle the live env uses),
3. scored with ``envs.pdms.pdm_score`` against the *logged* futures of the
   other objects (non-reactive: they do what they did when the expert drove),
   EP normalized by the frame's reference plan (PDM-Closed's ``expert_plan``,
   tracked and scored the same way, its progress masked by its own NC x DAC as
   NAVSIM does), or by the best of the scored plans when there is none.

    scene = OpenLoopScene.from_frame(dataset[i])
    result = score_plans(scene, plans_ego, reference_plan_ego=dataset[i]["expert_plan"])  # pdms.PDMResult
    report = score_dataset(dataset, plans_ego)  # per-frame NC, DAC, TTC, C, EP, PDMS, L2; .means()

``score_dataset`` gives the paper's Table 1 columns (NC, DAC, TTC, C, EP, PDMS:
frame means) and Table 2's L2 at 1, 2, 3, 4 s against the logged future
(``future_plan``) and their average.

The expert's own logged future (``future_plan``) scores PDMS above 0.9 (NAVSIM's human log scores 0.94;
``tests/test_evaluate_open_loop.py`` asserts it): on the test set there (roundabout + intersection, first test
seed, 10 s) 0.937 (NC = DAC = TTC = 1, C 0.81, EP 0.93), on train seed 0 (tests/test_open_loop.py) 0.949
(TTC 1, C 0.89).
It did not (0.59: DAC 0.81, TTC 0.69, C 0.50) while PDM-Closed braked at 8 m/s^2, started some plans from a path
whose start lay ahead of the car (the tracker then saturated at +5 m/s^2 and the car swerved towards the road
edge at roundabout exits) and its full-stop proposal braked at 8 m/s^2, failed comfort and so tied with
driving on into a TTC infraction at the intersection instead of yielding, and crept into the junction at
2 m/s towards crossing traffic with right of way (now a virtual stop line at the junction entry); the fixes are in the planner
(``envs.pdm_closed``), not in the scorer, whose thresholds are nuPlan's and whose window stays
``PDMConfig.savgol_window``.  What C still fails on: the roundabout's entry and exit kinks, where highway-env
joins lanes at an angle and the tracked speed dips by about 1 m/s (lon_jerk above 4.13 m/s^3), and braking
onsets from the IDM's first-order acceleration steps (a jerk limit fixes the latter open loop but cost closed-loop
success at the roundabout; see ``envs.pdm_closed``).

The road map of a scenario comes from one env of that scenario built (and
reset once) per process and env config; the raster is shared with every other
env of the process through ``envs.driving_env._road_map_for``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from envs import pdms
from envs.frames import ego_to_world
from envs.road_map import RoadMap, Route
from envs.scenarios import SCENARIOS, env_id
from envs.tracker import PLAN_DT, PLAN_STEPS, TrackerConfig, rollout

L2_HORIZONS = {"1s": 1, "2s": 3, "3s": 5, "4s": 7}  # plan pose index at 0.5 s spacing
FRAME_KEYS = ("scenario", "ego_state", "agent_futures", "agent_valid", "agent_size", "agent_static", "route_xy",
              "route_speed_limit")
# the scene env only provides the road network: skip rendering, labels and reference planning at its reset
_SCENE_ENV_SETTINGS = {"cameras": None, "compute_labels": False, "expert_plan_label": False,
                       "reward": {"progress_reference": "speed_limit"}}


@dataclass(frozen=True)
class ScenarioWorld:
    """What a scenario's env contributes to scoring: its road map and the scorer's and tracker's settings."""

    road_map: RoadMap
    pdm_config: pdms.PDMConfig
    tracker_config: TrackerConfig


_WORLDS: dict[tuple[str, str], ScenarioWorld] = {}


def scenario_world(scenario: str, env_config: Mapping[str, Any] | None = None) -> ScenarioWorld:
    """The road map (highway-env's road network, rasterized) and configs of a scenario, built once per process.

    ``env_config``: env-config overrides the frames were collected with (only what shapes the road matters,
    e.g. the highway's ``lanes_count``); see :func:`env_configs_of`.
    """
    overrides = dict(env_config or {})
    key = (scenario, json.dumps(overrides, sort_keys=True, default=repr))
    if key not in _WORLDS:
        config = {**overrides, **{k: v for k, v in _SCENE_ENV_SETTINGS.items() if k != "reward"}}
        config["reward"] = {**overrides.get("reward", {}), **_SCENE_ENV_SETTINGS["reward"]}
        env = gym.make(env_id(scenario), config=config)
        try:
            env.reset(seed=0)  # the road network is fixed per scenario and config; any seed builds it
            base = env.unwrapped
            _WORLDS[key] = ScenarioWorld(base.road_map, base.pdm_config, base.tracker_config)
        finally:
            env.close()
    return _WORLDS[key]


def env_configs_of(manifest: Mapping[str, Any]) -> dict[str, dict]:
    """scenario -> env-config overrides that rebuild the road of a dataset's frames (from its manifest)."""
    out = {}
    for scenario, resolved in manifest["env_configs"].items():
        out[scenario] = {k: v for k, v in resolved.items() if k != "cameras"}
    return out


def _array(value: Any) -> np.ndarray:
    if torch.is_tensor(value):
        value = value.as_subclass(torch.Tensor).detach().cpu().numpy()
    return np.asarray(value)


def _field(frame: Any, key: str) -> np.ndarray:
    try:
        value = frame[key]
    except KeyError:
        value = None
    if value is None:
        raise ValueError(f"the frame has no '{key}': open-loop scoring needs the fields of demonstration format "
                         f"version 2 ({', '.join(FRAME_KEYS)}); collect the dataset again with the current "
                         f"rl_veteranad.data")
    return _array(value)


@dataclass
class OpenLoopScene:
    """One logged frame, ready for non-reactive scoring: road, route, logged agent futures, ego state."""

    scenario: str
    road_map: RoadMap
    route: Route
    agents: pdms.AgentTracks  # (N >= steps + 1) logged states, index 0 = the frame
    ego_state: np.ndarray  # (4,) world x, y, heading, speed
    pdm_config: pdms.PDMConfig
    tracker_config: TrackerConfig

    @property
    def steps(self) -> int:
        """Simulation steps of the 4 s horizon (40 at 10 Hz)."""
        return round(PLAN_STEPS * PLAN_DT / self.tracker_config.dt)

    @classmethod
    def from_frame(cls, frame: Any, env_config: Mapping[str, Any] | None = None) -> OpenLoopScene:
        """A scene from one frame (a dataset item, or any mapping of the frame keys to arrays or tensors).

        ``env_config``: the overrides the frame was collected with, for its scenario (default: none).
        """
        scenario = SCENARIOS[int(_field(frame, "scenario"))]
        world = scenario_world(scenario, env_config)
        futures = _field(frame, "agent_futures").astype(np.float64)
        valid = _field(frame, "agent_valid").astype(bool)
        size = _field(frame, "agent_size").astype(np.float64)
        present = valid.any(axis=0)  # padding slots are never valid
        agents = pdms.AgentTracks(
            xy=futures[:, present, :2], heading=futures[:, present, 2], speed=futures[:, present, 3],
            length=size[present, 0], width=size[present, 1], valid=valid[:, present],
            static=_field(frame, "agent_static").astype(bool)[present],
        )
        route = Route(_field(frame, "route_xy").astype(np.float64), _field(frame, "route_speed_limit"))
        return cls(scenario, world.road_map, route, agents, _field(frame, "ego_state").astype(np.float64),
                   world.pdm_config, world.tracker_config)

    def rollout(self, plans_ego: np.ndarray) -> np.ndarray:
        """Ego-frame plans (P, 8, 2 or 3) tracked from the logged ego state: world states (P, steps + 1, 4)."""
        plans = _plans(plans_ego)
        state = self.ego_state
        world_xy, _ = ego_to_world(plans[..., :2], None, state[:2], state[2])
        return rollout(np.repeat(state[None], len(plans), axis=0), world_xy, self.steps, self.tracker_config)

    def score(self, states: np.ndarray, reference_progress: float | None) -> pdms.PDMResult:
        return pdms.pdm_score(states, self.agents, self.road_map, self.route, reference_progress, self.pdm_config)


def _plans(plans_ego: Any) -> np.ndarray:
    plans = _array(plans_ego).astype(np.float64)
    if plans.ndim == 2:
        plans = plans[None]
    if plans.ndim != 3 or plans.shape[1] != PLAN_STEPS or plans.shape[2] not in (2, 3) or not len(plans):
        raise ValueError(f"plans must be ego-frame poses of shape (P, {PLAN_STEPS}, 3) (x, y, heading at "
                         f"{PLAN_DT} s spacing), P >= 1; got shape {plans.shape}")
    if not np.isfinite(plans).all():
        bad = sorted({int(p) for p in np.argwhere(~np.isfinite(plans))[:, 0]})
        raise ValueError(f"plans {bad} hold non-finite values (NaN/inf)")
    return plans


def reference_progress(scene: OpenLoopScene, reference_plan_ego: Any) -> float:
    """Route progress [m] of the reference plan, tracked and scored as a proposal, masked by its NC x DAC."""
    result = scene.score(scene.rollout(reference_plan_ego), None)
    return float(result.progress[0] * result.nc[0] * result.dac[0])


def score_plans(scene: OpenLoopScene, plans_ego: Any, reference_plan_ego: Any | None = None) -> pdms.PDMResult:
    """Open-loop PDMS of ego-frame plans (P, 8, 3) on a logged scene (arrays (P,)).

    EP is normalized by ``reference_plan_ego``'s progress (the frame's ``expert_plan``: PDM-Closed's plan),
    or by the best of the plans themselves when it is None.
    """
    reference = None if reference_plan_ego is None else reference_progress(scene, reference_plan_ego)
    return scene.score(scene.rollout(plans_ego), reference)


@dataclass
class OpenLoopReport:
    """Per-frame open-loop scores (F,) and L2 (F, 4) at 1, 2, 3, 4 s against the logged future."""

    scenario: np.ndarray  # (F,) index into SCENARIOS
    nc: np.ndarray
    dac: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray
    ep: np.ndarray
    pdms: np.ndarray
    progress: np.ndarray  # [m] raw route progress
    l2: np.ndarray  # (F, 4) [m], NaN where a frame has no future_plan

    def means(self, mask: np.ndarray | None = None) -> dict[str, float]:
        """The paper's Table 1 columns (NC, DAC, TTC, C, EP, PDMS) and Table 2's L2 (1s .. 4s, avg), frame means."""
        keep = np.ones(len(self.pdms), dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        out = {name: float(np.mean(getattr(self, attr)[keep])) if keep.any() else float("nan")
               for name, attr in (("NC", "nc"), ("DAC", "dac"), ("TTC", "ttc"), ("C", "comfort"), ("EP", "ep"),
                                  ("PDMS", "pdms"))}
        l2 = self.l2[keep].mean(axis=0) if keep.any() else np.full(len(L2_HORIZONS), np.nan)
        out.update({f"L2_{name}": float(v) for name, v in zip(L2_HORIZONS, l2)})
        out["L2_avg"] = float(np.mean(l2))
        out["frames"] = int(keep.sum())
        return out

    def by_scenario(self) -> dict[str, dict[str, float]]:
        return {SCENARIOS[s]: self.means(self.scenario == s) for s in np.unique(self.scenario)}


def l2_errors(plans_ego: Any, future_plans: Any) -> np.ndarray:
    """(F, 4) displacement [m] between plans and the logged futures at 1, 2, 3, 4 s (ego frame).

    In numpy float64, as the scorer beside it; ``rl_veteranad.eval.open_loop_metrics.l2_at_horizons`` is the torch
    twin for validation during training (the two norms round differently, so neither can replace the other
    without changing the numbers).
    """
    error = np.linalg.norm(_array(plans_ego)[..., :2].astype(np.float64)
                           - _array(future_plans)[..., :2].astype(np.float64), axis=-1)
    return error[..., list(L2_HORIZONS.values())]


def score_dataset(frames: Any, plans_ego: Any, reference: str | Any | None = "expert_plan",
                  env_configs: Mapping[str, Mapping[str, Any]] | None = None) -> OpenLoopReport:
    """Open-loop PDMS of one plan per frame, ``plans_ego`` (F, 8, 3), on logged frames.

    ``frames``: a ``DemonstrationDataset`` (its manifest supplies the env configs), a batch TensorDict, or a
    sequence of frame mappings.  ``reference``: ``"expert_plan"`` (the frame's PDM-Closed plan, NAVSIM's
    normalization), an (F, 8, 3) array of reference plans, or None (each plan is its own best, so EP is 1
    wherever NC x DAC > 0: a diagnostic, not the benchmark).
    ``env_configs``: scenario -> overrides the frames were collected with (default: the dataset's manifest,
    else none).
    """
    plans = _array(plans_ego).astype(np.float64)
    count = len(frames)
    if plans.shape != (count, PLAN_STEPS, plans.shape[-1]) or plans.shape[-1] not in (2, 3):
        raise ValueError(f"need one plan (8, 3) per frame: shape ({count}, {PLAN_STEPS}, 3), got {plans.shape}")
    if env_configs is None:
        manifest = getattr(frames, "manifest", None)
        env_configs = env_configs_of(manifest) if manifest is not None else {}
    references = None if reference is None or isinstance(reference, str) else _array(reference)
    if isinstance(reference, str) and reference != "expert_plan":
        raise ValueError(f"reference must be 'expert_plan', an (F, 8, 3) array or None; got '{reference}'")
    if references is not None and len(references) != count:
        raise ValueError(f"need one reference plan per frame ({count}), got {len(references)}")
    columns = {name: np.zeros(count) for name in ("nc", "dac", "ttc", "comfort", "ep", "pdms", "progress")}
    scenario = np.zeros(count, dtype=np.int64)
    l2 = np.full((count, len(L2_HORIZONS)), np.nan)
    for i in range(count):
        frame = frames[i]
        scenario[i] = int(_field(frame, "scenario"))
        scene = OpenLoopScene.from_frame(frame, env_configs.get(SCENARIOS[scenario[i]]))
        ref = _field(frame, "expert_plan") if reference == "expert_plan" else (
            None if references is None else references[i])
        result = score_plans(scene, plans[i], ref)
        for name, value in (("nc", result.nc), ("dac", result.dac), ("ttc", result.ttc), ("comfort", result.comfort),
                            ("ep", result.ep), ("pdms", result.score), ("progress", result.progress)):
            columns[name][i] = value[0]
        try:
            future = frame["future_plan"]
        except KeyError:
            future = None
        if future is not None:
            l2[i] = l2_errors(plans[i], future)
    return OpenLoopReport(scenario=scenario, l2=l2, **columns)
