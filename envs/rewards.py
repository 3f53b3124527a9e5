"""The step reward: the PDM sub-scores of the executed segment of one plan step, and the reward formed from them.

docs/design.md section 5 (its "Step reward"): the segment is scored with ``envs.pdms`` against the tracked
objects' logged states.  EP is normalized by a reference progress (``reward.progress_reference``): the route's
speed limit driven for the segment's duration, or what the PDM-Closed plan from the segment's start makes.
``reward.form`` is ``pdms`` (the segment's PDMS) or ``progress`` (CaRL-style: EP x NC x DAC x TTC and comfort
penalties); an at-fault collision or leaving the drivable area also costs ``reward.terminal_penalty``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from envs import pdms
from envs.road_map import RoadMap, Route


@dataclasses.dataclass(frozen=True)
class SegmentScores:
    nc: float
    dac: float
    ep: float
    ttc: float
    comfort: float  # of the comfort window, not of the segment alone
    pdms: float
    any_collision: bool  # the ego box touched another object's
    at_fault_collision: bool
    static_collision: bool  # at fault, against a static object only


def agent_tracks(objects: list, states: np.ndarray) -> pdms.AgentTracks:
    """The scorer's tracks of ``objects`` from their states (T+1, A, 4): x, y, heading, speed at each state."""
    steps = states.shape[0]
    return pdms.AgentTracks(
        xy=states[..., :2].reshape(steps, len(objects), 2),
        heading=states[..., 2].reshape(steps, len(objects)),
        speed=states[..., 3].reshape(steps, len(objects)),
        length=np.array([o.LENGTH for o in objects], dtype=np.float64),
        width=np.array([o.WIDTH for o in objects], dtype=np.float64),
        valid=np.ones((steps, len(objects)), dtype=bool),
        static=np.array([not isinstance(o, Vehicle) for o in objects], dtype=bool),
    )


def reference_progress(mode: str, route: Route, route_s: float, duration: float, reference_plan, dt: float
                       ) -> float:
    """Route progress [m] the reference makes over ``duration`` seconds from route position ``route_s``.

    ``reference_plan``: the PDM-Closed plan (``envs.pdm_closed.PlanResult``) from the segment's start, which the
    ``pdm_closed`` mode needs.
    """
    if mode == "speed_limit":
        return float(route.speed_limit_at(route_s)) * duration
    # pdm_closed (the env config's choices are checked when it is set)
    k = int(round(duration / dt))
    s, _ = route.project(reference_plan.rollouts[reference_plan.best, k, :2], near_s=route_s)
    # as NAVSIM, the reference's progress counts only if it is itself collision-free and on-road
    valid = reference_plan.scores.nc[reference_plan.best] * reference_plan.scores.dac[reference_plan.best]
    return max(float(s) - route_s, 0.0) * float(valid)


def segment_scores(segment: np.ndarray, agents: pdms.AgentTracks, comfort_window: np.ndarray, road_map: RoadMap,
                   route: Route, reference: float, config: pdms.PDMConfig) -> SegmentScores:
    """PDM sub-scores of the executed ``segment`` (1, T+1, 4) and its PDMS.

    Comfort is judged on ``comfort_window`` (1, N, 4), the last ego states (a 0.5 s segment is too short for
    Savitzky-Golay derivatives); the 5 m "nobody moved" EP threshold is for a 4 s horizon and is scaled to the
    segment's duration.
    """
    duration = (segment.shape[1] - 1) * config.dt
    segment_config = dataclasses.replace(config, progress_threshold=config.progress_threshold * duration / 4.0)
    result = pdms.pdm_score(segment, agents, road_map, route, reference, segment_config, comfort_states=comfort_window)
    nc, dac, ep, ttc, comfort = (float(x[0]) for x in (result.nc, result.dac, result.ep, result.ttc, result.comfort))
    at_fault = bool(result.collisions.at_fault[0])
    return SegmentScores(
        nc=nc, dac=dac, ep=ep, ttc=ttc, comfort=comfort, pdms=pdms.combine(nc, dac, ep, ttc, comfort, config),
        any_collision=bool(result.collisions.any_collision[0]), at_fault_collision=at_fault,
        static_collision=bool(at_fault and nc == config.static_collision_score),
    )


def step_reward(scores: SegmentScores, reward_config: dict) -> float:
    """The step reward of ``reward_config["form"]``, less the terminal penalty after an at-fault collision or
    leaving the drivable area."""
    if reward_config["form"] == "pdms":
        reward = scores.pdms
    else:  # progress (the env config's choices are checked when it is set)
        reward = (
            scores.ep * scores.nc * scores.dac
            * (1.0 - reward_config["ttc_penalty"] * (1.0 - scores.ttc))
            * (1.0 - reward_config["comfort_penalty"] * (1.0 - scores.comfort))
        )
    if scores.at_fault_collision or scores.dac == 0.0:
        reward -= reward_config["terminal_penalty"]
    return reward
