"""One episode of a driving policy recorded as demonstration frames: observations, labels, the future it drove,
and what open-loop scoring needs.

``run_expert_episode(env, policy, scenario, seed)`` drives one episode and returns its kept frames (key ->
stacked array) and a summary; ``rl_veteranad.data`` stores them in shards.  The traffic is logged through the
env's sub-step callback (``TrajectoryDrivingEnv.add_substep_callback``).

**A frame** is the state at one plan step ``t`` of an episode:

- observation: ``images`` (N_cam, 3, H, W) uint8, ``camera_intrinsics``
  (N_cam, 3, 3), ``camera_to_ego`` (N_cam, 4, 4), ``ego_status`` (6,), and the
  privileged ``agents`` (N_max, 8) (whatever the env observes; no camera keys
  with ``cameras=null``);
- labels: ``bev_semantics`` (H_bev, W_bev) uint8, ``agent_boxes`` (N_max, 8), and with cameras ``depth``
  (N_cam, H, W) float16: metres along each camera's optical axis, inf for the sky (``envs.labels``);
- ``future_plan`` (8, 3) float32: the poses the expert *actually drove*
  0.5, 1.0, ..., 4.0 s after the frame (the ego's world poses after plan steps
  t+1 .. t+8), in the frame's ego frame (``envs.frames.world_to_ego``): the
  imitation target;
- ``expert_plan`` (8, 3) float32: what the expert planned at the frame (with ``plan_noise``, what it planned,
  not the perturbed plan the env executed);
- ``ego_pose`` (3,) float64: the ego's world pose (x, y, heading, highway-env's
  frame) at the frame; ``scenario`` (index into ``envs.scenarios.SCENARIOS``),
  ``seed``, ``step`` (plan-step index in the episode) int64;
- what open-loop scoring needs (``envs.open_loop``, the navtest analogue; all
  world frame, float64):

  - ``ego_state`` (4,): x, y, heading, speed at the frame;
  - ``agent_futures`` (N_fut, A_fut, 4): x, y, heading, speed of the
    ``future_agents`` (A_fut, default 24) objects nearest the ego among those
    within ``perception_range`` at the frame (the set the env scores against),
    nearest first, at every simulation step from the frame to 4.9 s after it
    (4 s of plan + the 0.9 s TTC look-ahead: N_fut = 50 at 10 Hz), as the
    simulator logged them (the logged, non-reactive futures);
    ``agent_valid`` (N_fut, A_fut) bool: the object exists then (padding
    slots never; an object the scenario removes, e.g. cleared past the
    intersection, and states after the episode ended are invalid from then
    on; invalid entries hold zeros); ``agent_size`` (A_fut, 2): length, width
    (zeros for padding); ``agent_static`` (A_fut,) bool: an obstacle, not a
    vehicle;
  - ``route_xy`` (K, 2) and ``route_speed_limit`` (K,): the route centerline
    from ``ROUTE_BEHIND`` m behind the ego's route progress (or the route's
    start) on, ``ROUTE_SPACING`` m apart, ``ROUTE_AHEAD + ROUTE_BEHIND`` m
    long (K = 111), the last point repeated past the route's end.

A frame is kept only if the episode ran 8 more *complete* 0.5 s plan steps after
it, so the last 4 s of every episode are dropped, whether it ended by the time
limit, route completion or a collision (an episode of n steps gives n - 7
frames; a step cut short by a crash is not complete, so a collision drops one
more frame).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from envs.driving_env import InvalidPlanError, object_states
from envs.frames import world_to_ego
from envs.pdms import DEFAULT_CONFIG as PDM_DEFAULTS
from envs.scenarios import SCENARIOS
from envs.tracker import PLAN_DT, PLAN_STEPS

FUTURE_AGENTS = 24  # objects per frame whose logged futures are kept (nearest first)
# agent futures span the 4 s plan and the longest TTC look-ahead past its end, as NAVSIM's 5 s agent futures do
FUTURE_HORIZON = PLAN_STEPS * PLAN_DT + max(PDM_DEFAULTS.ttc_horizons)  # [s] 4.9
ROUTE_BEHIND = 20.0  # [m] of route kept behind the ego's progress
ROUTE_AHEAD = 200.0  # [m] ahead of it
ROUTE_SPACING = 2.0  # [m]
ROUTE_POINTS = int(round((ROUTE_BEHIND + ROUTE_AHEAD) / ROUTE_SPACING)) + 1  # K = 111


def _pose(env) -> np.ndarray:
    ego = env.vehicle
    return np.array([ego.position[0], ego.position[1], ego.heading], dtype=np.float64)


def future_plans(poses: np.ndarray, frames: Iterable[int]) -> np.ndarray:
    """(F, 8, 3) ego-frame poses after plan steps t+1..t+8, for each frame t, from the world poses (n+1, 3)."""
    out = []
    for t in frames:
        future = poses[t + 1: t + 1 + PLAN_STEPS]
        xy, heading = world_to_ego(future[:, :2], future[:, 2], poses[t, :2], poses[t, 2])
        out.append(np.concatenate([xy, heading[:, None]], axis=1))
    return np.array(out, dtype=np.float32).reshape(-1, PLAN_STEPS, 3)


def kept_frames(step_durations: Sequence[float]) -> list[int]:
    """Plan steps t whose next 8 plan steps all ran their full 0.5 s (a crash cuts its step short)."""
    complete = np.isclose(np.asarray(step_durations, dtype=np.float64), PLAN_DT, atol=1e-6)
    return [t for t in range(len(complete) - PLAN_STEPS + 1) if complete[t: t + PLAN_STEPS].all()]


class TrafficLog:
    """Every other object's world state (x, y, heading, speed) after each simulation step of one episode.

    ``record`` is meant as the env's sub-step callback (``TrajectoryDrivingEnv.add_substep_callback``): the
    env steps the road ``substeps`` times inside one ``step`` and the log sees every one of them.
    ``states[k]`` maps ``id(object)`` to its state after simulation step k (``states[0]``: when the log is
    made, at reset), exactly the ``env.steps`` count; ``objects`` holds every object seen, which keeps the ids
    unique for the episode.  ``refresh`` (at each plan step) adds what the scenario spawned after the road's
    last step (``_after_step``) to that step's snapshot; an object the scenario removed there stays in it, as
    it was at that instant.
    """

    def __init__(self, env):
        self.env = env
        self.objects: dict[int, Any] = {}
        self.states: list[dict[int, np.ndarray]] = []
        self.record()

    def _snapshot(self) -> dict[int, np.ndarray]:
        objects = self.env.nearby_objects(np.inf)  # everything but the ego and landmarks
        self.objects.update((id(o), o) for o in objects)
        return dict(zip(map(id, objects), object_states(objects)))

    def record(self) -> None:
        self.states.append(self._snapshot())

    def refresh(self) -> None:
        self.states[-1].update(self._snapshot())

    def futures(self, start: int, ids: Sequence[int], num_states: int) -> tuple[np.ndarray, np.ndarray]:
        """States (num_states, len(ids), 4) from simulation step ``start`` on, and whether each exists (bool).

        An object absent once stays invalid (it left the scene); steps past the episode's end are invalid.
        """
        states = np.zeros((num_states, len(ids), 4), dtype=np.float64)
        valid = np.zeros((num_states, len(ids)), dtype=bool)
        for k in range(min(num_states, len(self.states) - start)):
            snapshot = self.states[start + k]
            for a, key in enumerate(ids):
                if key in snapshot:
                    states[k, a] = snapshot[key]
                    valid[k, a] = True
        valid = np.logical_and.accumulate(valid, axis=0)
        states[~valid] = 0.0
        return states, valid


def nearest(base, objects: list, count: int) -> list:
    """The ``count`` of ``objects`` nearest the ego, nearest first (the frame's: those within perception range,
    which the env scores against)."""
    distance = [float(np.linalg.norm(o.position - base.vehicle.position)) for o in objects]
    return [objects[k] for k in np.argsort(distance, kind="stable")[:count]]


def route_window(route, route_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The route's centerline (ROUTE_POINTS, 2) from ROUTE_BEHIND m behind ``route_s`` (or its start), every
    ROUTE_SPACING m, the end point repeated past the route's end; and the speed limit there (ROUTE_POINTS,)."""
    s = np.minimum(max(route_s - ROUTE_BEHIND, 0.0) + ROUTE_SPACING * np.arange(ROUTE_POINTS), route.length)
    xy, _ = route.pose_at(s)
    return np.asarray(xy, dtype=np.float64), np.asarray(route.speed_limit_at(s), dtype=np.float64)


def perturbed(plan: np.ndarray, angle: float) -> np.ndarray:
    """The ego-frame plan (T, 3) rotated by ``angle`` [rad] about the ego: every pose turned as the ego would be
    by a heading error of ``angle``."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = plan[:, 0], plan[:, 1]
    return np.stack([c * x - s * y, s * x + c * y, plan[:, 2] + angle], axis=1).astype(plan.dtype)


def run_expert_episode(env: gym.Env, policy, scenario: str, seed: int, future_agents: int = FUTURE_AGENTS,
                       plan_noise: float = 0.0) -> tuple[dict[str, np.ndarray], dict]:
    """Drive ``seed``'s episode with ``policy`` (the expert: any object with ``reset(env)`` and
    ``act(observation, env)``) and record it; the kept frames (key -> stacked array) and the episode's summary.

    ``plan_noise`` [rad] > 0 executes each plan rotated by an angle ~ N(0, plan_noise) drawn from the seed, while
    ``expert_plan`` records what the expert planned: DART's noise injection (Laskey et al. 2017), so that the
    demonstrations hold the states just off the expert's path and the expert's way back from them."""
    base = env.unwrapped
    observation, info = env.reset(seed=seed)
    log = TrafficLog(base)
    base.add_substep_callback(log.record)
    noise = np.random.default_rng(seed) if plan_noise > 0 else None
    try:
        return _drive(env, base, log, observation, info, policy, scenario, seed, future_agents,
                      lambda plan: plan if noise is None else perturbed(plan, noise.normal(0.0, plan_noise)))
    finally:
        base.remove_substep_callback(log.record)


def _drive(env, base, log: TrafficLog, observation, info, policy, scenario: str, seed: int, future_agents: int,
           execute) -> tuple[dict[str, np.ndarray], dict]:
    label_keys = [k for k in base.label_shapes() if k not in ("expert_plan", "expert_plan_valid")]
    policy.reset(base)
    observations, labels, plans = [observation], [{k: info[k] for k in label_keys}], []
    poses, times = [_pose(base)], [base.time]
    # per plan step: (simulation step, ego state, agents, route xy, route speed limit, objects in range)
    scene = []

    def log_scene() -> None:
        log.refresh()
        in_range = base.nearby_objects()
        scene.append((base.steps, base.vehicle.state.astype(np.float64), nearest(base, in_range, future_agents),
                      *route_window(base.route, base.route_s), len(in_range)))

    log_scene()
    done, failure, info = False, None, {}
    while not done:
        plan = np.asarray(policy.act(observation, base), dtype=np.float32)
        try:
            observation, _, terminated, truncated, info = env.step(execute(plan))
        except InvalidPlanError as error:  # the env was left as it was; the episode ends here
            failure = f"step {len(plans)}: {error}"
            break
        plans.append(plan)
        observations.append(observation)
        labels.append({k: info[k] for k in label_keys})
        poses.append(_pose(base))
        times.append(base.time)
        log_scene()
        done = terminated or truncated
    steps = len(plans)
    keep = kept_frames(np.diff(times))
    poses = np.array(poses)
    frames = {k: np.stack([observations[t][k] for t in keep]) if keep else np.zeros((0, *v.shape), v.dtype)
              for k, v in observations[0].items()}
    for k in label_keys:
        frames[k] = np.stack([labels[t][k] for t in keep]) if keep else np.zeros((0, *labels[0][k].shape),
                                                                                  labels[0][k].dtype)
    frames["future_plan"] = future_plans(poses, keep)
    frames["expert_plan"] = np.array([plans[t] for t in keep], dtype=np.float32).reshape(-1, PLAN_STEPS, 3)
    frames["ego_pose"] = poses[keep].reshape(-1, 3)
    frames["scenario"] = np.full(len(keep), SCENARIOS.index(scenario), dtype=np.int64)
    frames["seed"] = np.full(len(keep), seed, dtype=np.int64)
    frames["step"] = np.array(keep, dtype=np.int64)
    kept = [scene[t] for t in keep]
    frames.update(_open_loop_fields(base, log, kept, future_agents))
    summary = {
        "seed": seed, "steps": steps, "frames": len(keep), "duration": float(base.time),
        "collision": bool(info.get("collision", False)), "off_road": bool(info.get("off_road", False)),
        "route_completed": bool(info.get("route_completed", False)), "failure": failure,
        # the most objects in perception range at one frame: more than future_agents means some were left out
        "max_agents_in_range": max((count for *_, count in kept), default=0),
    }
    return frames, summary


def future_states(dt: float) -> int:
    """Agent states per frame: from the frame to FUTURE_HORIZON after it, ``dt`` apart (50 at 10 Hz)."""
    return round(FUTURE_HORIZON / dt) + 1


def _open_loop_fields(base, log: TrafficLog, scenes: list, future_agents: int) -> dict[str, np.ndarray]:
    n, a, k = future_states(base.dt), future_agents, ROUTE_POINTS
    out = {
        "ego_state": np.zeros((len(scenes), 4)), "agent_futures": np.zeros((len(scenes), n, a, 4)),
        "agent_valid": np.zeros((len(scenes), n, a), dtype=bool), "agent_size": np.zeros((len(scenes), a, 2)),
        "agent_static": np.zeros((len(scenes), a), dtype=bool), "route_xy": np.zeros((len(scenes), k, 2)),
        "route_speed_limit": np.zeros((len(scenes), k)),
    }
    for f, (sim_step, ego_state, agents, route_xy, route_limit, _) in enumerate(scenes):
        out["ego_state"][f] = ego_state
        out["route_xy"][f] = route_xy
        out["route_speed_limit"][f] = route_limit
        if not agents:  # nobody in range: the padding says so
            continue
        count = len(agents)
        states, valid = log.futures(sim_step, [id(o) for o in agents], n)
        out["agent_futures"][f, :, :count] = states
        out["agent_valid"][f, :, :count] = valid
        out["agent_size"][f, :count] = [(o.LENGTH, o.WIDTH) for o in agents]
        out["agent_static"][f, :count] = [not isinstance(o, Vehicle) for o in agents]
    return out
