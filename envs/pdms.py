"""NAVSIM v1.1's PDM score (PDMS), re-implemented for highway-env.

    PDMS = NC x DAC x (5 EP + 5 TTC + 2 C) / 12

computed for each of P proposals over a trajectory of T+1 states, dt apart (41
states for the 4 s open-loop score, 6 for a 0.5 s reward segment; any T+1 >= 2
works).  Everything is numpy, vectorized over proposals, time steps and agents.

Inputs, all in highway-env world coordinates (``envs.frames``):

- ``ego``: float array (P, T+1, 4) of x [m], y [m], heading [rad], speed [m/s],
  the simulated states of each proposal.  The ego is a box of
  ``PDMConfig.ego_length`` x ``ego_width`` centred on (x, y), as highway-env's
  ``Vehicle`` is.
- ``agents``: :class:`AgentTracks`, the other road users at the same instants
  (index 0 = the ego's first state).  They may cover more states than the ego:
  NAVSIM keeps 5 s of agent futures for 4 s proposals, so that the TTC look-ahead
  from the last states still has agents to look at.  Look-ahead steps past the
  last agent state are skipped.
- ``road_map``: ``envs.road_map.RoadMap`` (drivable area, lane ids, junctions).
- ``route``: ``envs.road_map.Route``, the centerline progress is measured along.
- ``reference_progress``: the reference planner's (PDM-Closed's) progress [m]
  from the same state, masked by its own NC x DAC as NAVSIM masks every
  proposal's; ``None`` normalizes by the best proposal among the P themselves
  (what PDM-Closed needs to rank its own proposals).

NAVSIM facts kept (``navsim/.../scoring/pdm_scorer.py`` and nuPlan's metrics):

- NC: every ego box is tested against every present agent box.  Once a collision
  with an agent was judged not at fault, that agent is ignored from then on, and
  an at-fault one already set the score, so each agent's *first* collision
  decides.  Agents that overlap the ego at the first state count too.  The
  classification follows nuPlan's ``_get_collision_type``: stopped ego (<= 0.05
  m/s) not at fault; stopped (<= 5e-3 m/s) or static track at fault; track behind
  (relative angle > 150 deg) not at fault; ego front bumper on the track at
  fault; otherwise lateral, at fault only while the ego spans several lanes or
  has a corner off the drivable area.  At fault scores 0.5 against a static
  object and 0 against a vehicle; NC is the minimum.
- DAC: 0 if any ego corner is ever off the drivable area.
- EP: route progress of the box centre, first to last state, clipped at 0,
  masked by NC x DAC, divided by the best masked progress (own or reference).
  If that best does not exceed 5 m, EP is 1, except 0 where NC x DAC is 0.
- TTC: at every state the ego box is shifted along its heading by speed x h for
  h in (0, 0.3, 0.6, 0.9) s and tested against the agents h later.  Visits go
  in NAVSIM's order (time, then horizon); states with ego speed < 5e-3 m/s are
  skipped.  A hit is an infraction if the agent is ahead (relative angle < 20
  deg), or not behind while the ego spans several lanes, has a corner off-road,
  or is in a junction; any other hit makes that agent ignored from then on.
  Relative angles are measured from the *unshifted* ego pose to the agent at the
  later time, as in NAVSIM, so a follower closing fast enough to be past the
  ego's current position 0.9 s later counts as ahead.
- C: longitudinal and lateral acceleration, jerk, longitudinal jerk, yaw rate
  and yaw acceleration within nuPlan's bounds at every state, from
  Savitzky-Golay derivatives.  "Jerk" is the derivative of the acceleration's
  magnitude, as in NAVSIM.

Adaptations to highway-env:

- Relative angles are taken from the box centre: highway-env's state is the
  centre, NAVSIM's the rear axle.
- Map polygons become ``RoadMap`` rasters.  "Several lanes" means the four
  corners lie in >= 2 distinct lanes; NAVSIM also asks that no single lane
  polygon holds all four, which adjacent non-overlapping lanes imply.  The
  junction layer stands in for nuPlan's intersections.
- A track is "stopped" by its speed at the collision step (NAVSIM reads the
  speed stored with the track's object).
- The states carry no accelerations, so C differentiates speed and heading
  (lateral acceleration = speed x yaw rate) with one filter window for all
  signals; NAVSIM smooths its stored accelerations over the whole horizon and
  uses a 5-step window for yaw.
- No driving-direction compliance and no red lights: docs/design.md section 5's PDMS is the
  NAVSIM v1 formula above, and highway-env has no traffic lights.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter

from envs.frames import box_corners, boxes_intersect, world_to_ego
from envs.road_map import RoadMap, Route


@dataclass(frozen=True)
class PDMConfig:
    """NAVSIM's and nuPlan's constants, with highway-env's ego size and step."""

    dt: float = 0.1  # [s] between consecutive states
    ego_length: float = 5.0  # [m] highway-env Vehicle.LENGTH
    ego_width: float = 2.0  # [m] highway-env Vehicle.WIDTH
    weight_progress: float = 5.0  # [-] EP weight
    weight_ttc: float = 5.0  # [-] TTC weight
    weight_comfort: float = 2.0  # [-] C weight
    ego_stopped_speed: float = 0.05  # [m/s] at or below: a collision is a stopped-ego one
    agent_stopped_speed: float = 5e-3  # [m/s] at or below: the track counts as stopped
    behind_angle_deg: float = 150.0  # [deg] relative angle above which an agent is behind
    ahead_angle_deg: float = 20.0  # [deg] relative angle below which an agent is ahead (TTC)
    ttc_horizons: tuple[float, ...] = (0.0, 0.3, 0.6, 0.9)  # [s] constant-speed look-aheads
    ttc_stopped_speed: float = 5e-3  # [m/s] below: the state is not checked for TTC
    progress_threshold: float = 5.0  # [m] best progress at or below this gives EP = 1
    static_collision_score: float = 0.5  # [-] NC after an at-fault hit on a static object
    agent_collision_score: float = 0.0  # [-] NC after an at-fault hit on a vehicle
    min_lon_accel: float = -4.05  # [m/s^2]
    max_lon_accel: float = 2.40  # [m/s^2]
    max_abs_lat_accel: float = 4.89  # [m/s^2]
    max_abs_jerk: float = 8.37  # [m/s^3] derivative of the acceleration magnitude
    max_abs_lon_jerk: float = 4.13  # [m/s^3]
    max_abs_yaw_rate: float = 0.95  # [rad/s]
    max_abs_yaw_accel: float = 1.93  # [rad/s^2]
    savgol_window: int = 15  # [states] Savitzky-Golay window, shrunk to fit short trajectories
    savgol_polyorder: int = 2  # [-] Savitzky-Golay polynomial order


DEFAULT_CONFIG = PDMConfig()


@dataclass
class AgentTracks:
    """Other road users over N >= T+1 states: A agents, A may be 0.

    Entries where ``valid`` is False (agent not present) are ignored and may hold
    anything, NaN included.
    """

    xy: np.ndarray  # (N, A, 2) [m] box centres
    heading: np.ndarray  # (N, A) [rad]
    speed: np.ndarray  # (N, A) [m/s]
    length: np.ndarray  # (A,) [m]
    width: np.ndarray  # (A,) [m]
    valid: np.ndarray  # (N, A) bool
    static: np.ndarray  # (A,) bool: static obstacle rather than vehicle

    def __post_init__(self) -> None:
        xy = np.asarray(self.xy, dtype=np.float64)
        if xy.ndim != 3 or xy.shape[-1] != 2:
            raise ValueError(
                f"AgentTracks.xy must have shape (N, A, 2) = (states, agents, [x, y]), got {xy.shape}; "
                "use np.zeros((N, 0, 2)) for a scene without agents"
            )
        n_states, n_agents = xy.shape[:2]
        expected = {
            "heading": (n_states, n_agents),
            "speed": (n_states, n_agents),
            "valid": (n_states, n_agents),
            "length": (n_agents,),
            "width": (n_agents,),
            "static": (n_agents,),
        }
        for name, shape in expected.items():
            got = np.shape(getattr(self, name))
            if got != shape:
                raise ValueError(
                    f"AgentTracks.{name} must have shape {shape} to match xy {xy.shape} "
                    f"(N states, A agents), got {got}"
                )
        valid = np.asarray(self.valid, dtype=bool)
        heading = np.asarray(self.heading, dtype=np.float64)
        speed = np.asarray(self.speed, dtype=np.float64)
        length = np.asarray(self.length, dtype=np.float64)
        width = np.asarray(self.width, dtype=np.float64)
        present_finite = np.isfinite(xy).all(-1) & np.isfinite(heading) & np.isfinite(speed)
        if not present_finite[valid].all():
            t, a = np.argwhere(valid & ~present_finite)[0]
            raise ValueError(
                f"AgentTracks has non-finite xy/heading/speed for agent {a} at state {t} although valid is True "
                "there; mark missing states valid=False"
            )
        if not (np.isfinite(length).all() and np.isfinite(width).all() and (length > 0).all() and (width > 0).all()):
            raise ValueError(f"AgentTracks.length and width must be finite and positive, got {length} and {width}")
        # absent entries become zeros so that no NaN reaches the geometry; valid masks them out
        self.xy = np.where(valid[..., None], xy, 0.0)
        self.heading = np.where(valid, heading, 0.0)
        self.speed = np.where(valid, speed, 0.0)
        self.length, self.width, self.valid = length, width, valid
        self.static = np.asarray(self.static, dtype=bool)

    @classmethod
    def empty(cls, num_states: int) -> "AgentTracks":
        """A scene with no other road users."""
        return cls(
            xy=np.zeros((num_states, 0, 2)),
            heading=np.zeros((num_states, 0)),
            speed=np.zeros((num_states, 0)),
            length=np.zeros(0),
            width=np.zeros(0),
            valid=np.zeros((num_states, 0), dtype=bool),
            static=np.zeros(0, dtype=bool),
        )

    @property
    def num_states(self) -> int:
        return self.xy.shape[0]

    @property
    def num_agents(self) -> int:
        return self.xy.shape[1]


@dataclass
class CollisionReport:
    """What happened between the ego and the agents, per proposal (P,)."""

    nc: np.ndarray  # float in {0, 0.5, 1}: no-at-fault-collision score
    any_collision: np.ndarray  # bool: the ego box touched some agent box
    at_fault: np.ndarray  # bool: at least one of those collisions was the ego's fault
    first_at_fault_step: np.ndarray  # int: state index of the first at-fault collision, -1 if none


@dataclass
class PDMResult:
    """Sub-scores and PDMS per proposal, arrays (P,)."""

    nc: np.ndarray
    dac: np.ndarray
    ep: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray
    progress: np.ndarray  # [m] raw route progress, before masking and normalization
    score: np.ndarray
    collisions: CollisionReport


@dataclass
class _EgoGeometry:
    """Per-state quantities several sub-scores share, computed once per call."""

    center: np.ndarray  # (P, T+1, 2)
    heading: np.ndarray  # (P, T+1)
    speed: np.ndarray  # (P, T+1)
    corners: np.ndarray  # (P, T+1, 4, 2) front-left, front-right, rear-right, rear-left
    off_road: np.ndarray  # (P, T+1) some corner off the drivable area
    multiple_lanes: np.ndarray  # (P, T+1) corners in two or more lanes


# ----------------------------------------------------------------- validation
def _validated_ego(ego: np.ndarray) -> np.ndarray:
    ego = np.asarray(ego, dtype=np.float64)
    if ego.ndim != 3 or ego.shape[0] < 1 or ego.shape[1] < 2 or ego.shape[2] != 4:
        raise ValueError(
            "ego states must have shape (P, T+1, 4) = (proposals, states, [x, y, heading, speed]) "
            f"with P >= 1 and T+1 >= 2, got {ego.shape}; stack single trajectories with ego[None]"
        )
    finite = np.isfinite(ego).all(axis=(1, 2))
    if not finite.all():
        raise ValueError(
            f"ego states contain non-finite values (NaN or inf) in proposals {np.flatnonzero(~finite).tolist()}; "
            "fix the rollout that produced them before scoring"
        )
    return ego


def _check_agents(agents: AgentTracks, num_ego_states: int) -> None:
    if agents.num_states < num_ego_states:
        raise ValueError(
            f"agent tracks cover {agents.num_states} states but the ego trajectory has {num_ego_states}; "
            "pass at least as many agent states as ego states (index 0 = the ego's first state)"
        )


# ------------------------------------------------------------------ geometry
def _ego_geometry(ego: np.ndarray, road_map: RoadMap, config: PDMConfig) -> _EgoGeometry:
    center, heading, speed = ego[..., :2], ego[..., 2], ego[..., 3]
    corners = box_corners(center, heading, config.ego_length, config.ego_width)
    off_road = ~road_map.is_drivable(corners).all(axis=-1)
    lanes = np.sort(road_map.lane_at(corners), axis=-1)
    # sorted ids: each id >= 0 that differs from its predecessor is one more lane
    new_lane = np.concatenate([lanes[..., :1] >= 0, (lanes[..., 1:] != lanes[..., :-1]) & (lanes[..., 1:] >= 0)], -1)
    multiple_lanes = new_lane.sum(axis=-1) >= 2
    return _EgoGeometry(center, heading, speed, corners, off_road, multiple_lanes)


def _relative_angle(ego_xy: np.ndarray, ego_heading: np.ndarray, agent_xy: np.ndarray) -> np.ndarray:
    """nuPlan's get_agent_relative_angle [rad] in [0, pi], broadcast over leading dims.

    Where the centres coincide nuPlan divides by zero and gets NaN, which is
    neither ahead nor behind; NaN is kept here for the same outcome.
    """
    rel, _ = world_to_ego(agent_xy, None, ego_xy, ego_heading)
    angle = np.arctan2(np.abs(rel[..., 1]), rel[..., 0])
    return np.where(np.hypot(rel[..., 0], rel[..., 1]) > 0.0, angle, np.nan)


def _state_offset(horizon: float, config: PDMConfig) -> int:
    """States between now and a look-ahead of ``horizon`` seconds."""
    return int(round(horizon / config.dt))


def _bounds(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds (..., 2) of boxes (..., 4, 2); spelled out because numpy reduces tiny axes slowly."""
    c0, c1, c2, c3 = (corners[..., i, :] for i in range(4))
    return np.minimum(np.minimum(c0, c1), np.minimum(c2, c3)), np.maximum(np.maximum(c0, c1), np.maximum(c2, c3))


def _shifted_overlaps(
    geometry: _EgoGeometry,
    agents: AgentTracks,
    horizons: tuple[float, ...],
    checked: np.ndarray,
    config: PDMConfig,
) -> np.ndarray:
    """(P, T+1, H, A) bool: each state's ego box, moved along its heading by speed x h, overlaps an agent's box h later.

    Only ``checked`` (P, T+1) states and present agents count; look-aheads past
    the end of the agent tracks stay False.  Most pairs are metres apart, so the
    exact test (one batched ``boxes_intersect``) runs only where the boxes'
    axis-aligned bounds overlap, which keeps a planning step within budget.
    """
    n_proposals, n_states = geometry.speed.shape
    overlaps = np.zeros((n_proposals, n_states, len(horizons), agents.num_agents), dtype=bool)
    agent_corners = box_corners(agents.xy, agents.heading, agents.length[None, :], agents.width[None, :])
    agent_low, agent_high = _bounds(agent_corners)
    ego_low, ego_high = _bounds(geometry.corners)
    direction = np.stack([np.cos(geometry.heading), np.sin(geometry.heading)], axis=-1)
    candidates = []
    for k, horizon in enumerate(horizons):
        offset = _state_offset(horizon, config)
        n = min(n_states, agents.num_states - offset)
        if n <= 0:
            continue
        later = slice(offset, offset + n)
        shift = (geometry.speed[:, :n, None] * horizon) * direction[:, :n]
        low, high = (ego_low[:, :n] + shift)[:, :, None], (ego_high[:, :n] + shift)[:, :, None]
        other_low, other_high = agent_low[None, later], agent_high[None, later]
        bounds_meet = (
            (low[..., 0] <= other_high[..., 0])
            & (other_low[..., 0] <= high[..., 0])
            & (low[..., 1] <= other_high[..., 1])
            & (other_low[..., 1] <= high[..., 1])
        )
        p, t, a = np.nonzero(bounds_meet & agents.valid[None, later] & checked[:, :n, None])
        candidates.append((p, t, np.full_like(p, k), a, shift[p, t], t + offset))
    if candidates:
        p, t, k, a, shift, later = (np.concatenate(column) for column in zip(*candidates))
        if p.size:
            shifted_ego = geometry.corners[p, t] + shift[:, None, :]
            overlaps[p, t, k, a] = boxes_intersect(shifted_ego, agent_corners[later, a])
    return overlaps


# ------------------------------------------------------------------ NC
def _collision_report(geometry: _EgoGeometry, agents: AgentTracks, config: PDMConfig) -> CollisionReport:
    n_proposals, n_states = geometry.speed.shape
    every_state = np.ones((n_proposals, n_states), dtype=bool)
    overlap = _shifted_overlaps(geometry, agents, (0.0,), every_state, config)[:, :, 0]
    collided = overlap.any(axis=1)  # (P, A)
    # each agent's first collision decides; classify those (p, a) pairs only
    p, a = np.nonzero(collided)
    t = overlap.argmax(axis=1)[p, a]

    # speeds are signed in highway-env (reversing is negative); NAVSIM compares magnitudes
    ego_stopped = np.abs(geometry.speed[p, t]) <= config.ego_stopped_speed
    track_stopped = agents.static[a] | (np.abs(agents.speed[t, a]) <= config.agent_stopped_speed)
    angle = _relative_angle(geometry.center[p, t], geometry.heading[p, t], agents.xy[t, a])
    behind = angle > np.deg2rad(config.behind_angle_deg)
    # the bumper as a degenerate box: its zero-length second edge adds no separating axis
    bumper = geometry.corners[p, t][:, [0, 1, 1, 0]]
    agent_box = box_corners(agents.xy[t, a], agents.heading[t, a], agents.length[a], agents.width[a])
    front_hit = boxes_intersect(bumper, agent_box)
    lateral_at_fault = geometry.multiple_lanes[p, t] | geometry.off_road[p, t]
    at_fault = ~ego_stopped & (track_stopped | (~behind & (front_hit | lateral_at_fault)))

    hit_score = np.where(agents.static[a], config.static_collision_score, config.agent_collision_score)
    nc = np.ones(n_proposals)
    np.minimum.at(nc, p, np.where(at_fault, hit_score, 1.0))
    first_at_fault = np.full(n_proposals, n_states)
    np.minimum.at(first_at_fault, p[at_fault], t[at_fault])
    return CollisionReport(
        nc=nc,
        any_collision=collided.any(axis=1),
        at_fault=first_at_fault < n_states,
        first_at_fault_step=np.where(first_at_fault < n_states, first_at_fault, -1),
    )


def collision_report(
    ego: np.ndarray, agents: AgentTracks, road_map: RoadMap, config: PDMConfig = DEFAULT_CONFIG
) -> CollisionReport:
    """NC together with whether, when and by whose fault the ego collided."""
    ego = _validated_ego(ego)
    _check_agents(agents, ego.shape[1])
    return _collision_report(_ego_geometry(ego, road_map, config), agents, config)


def no_at_fault_collisions(
    ego: np.ndarray, agents: AgentTracks, road_map: RoadMap, config: PDMConfig = DEFAULT_CONFIG
) -> np.ndarray:
    """NC (P,) in {0, 0.5, 1}."""
    return collision_report(ego, agents, road_map, config).nc


# ------------------------------------------------------------------ DAC
def _drivable_area_compliance(geometry: _EgoGeometry) -> np.ndarray:
    return (~geometry.off_road.any(axis=1)).astype(np.float64)


def drivable_area_compliance(ego: np.ndarray, road_map: RoadMap, config: PDMConfig = DEFAULT_CONFIG) -> np.ndarray:
    """DAC (P,) in {0, 1}: 0 if any ego corner is ever off the drivable area."""
    return _drivable_area_compliance(_ego_geometry(_validated_ego(ego), road_map, config))


# ------------------------------------------------------------------ EP
def ego_progress(
    ego: np.ndarray,
    route: Route,
    reference_progress: float | None = None,
    multiplier: np.ndarray | None = None,
    config: PDMConfig = DEFAULT_CONFIG,
) -> tuple[np.ndarray, np.ndarray]:
    """EP (P,) in [0, 1] and the raw route progress (P,) [m].

    ``multiplier`` is each proposal's NC x DAC (ones if None); progress counts
    only as far as it does.
    """
    ego = _validated_ego(ego)
    n_proposals = len(ego)
    multiplier = np.ones(n_proposals) if multiplier is None else np.asarray(multiplier, dtype=np.float64)
    if multiplier.shape != (n_proposals,):
        raise ValueError(f"multiplier must hold one NC x DAC per proposal, shape ({n_proposals},), "
                         f"got {multiplier.shape}")
    if reference_progress is not None and not np.isfinite(reference_progress):
        raise ValueError(f"reference_progress must be a finite distance in metres or None, got {reference_progress}")
    s, _ = route.project(ego[:, [0, -1], :2])
    raw = np.clip(s[:, 1] - s[:, 0], 0.0, None)
    masked = raw * multiplier
    if reference_progress is None:
        best = np.full(n_proposals, masked.max())
    else:
        best = np.maximum(float(reference_progress), masked)
    too_short = best <= config.progress_threshold
    # the inner where keeps the division defined where its result is discarded
    ep = np.where(too_short, (multiplier != 0.0).astype(np.float64), masked / np.where(too_short, 1.0, best))
    return ep, raw


# ------------------------------------------------------------------ TTC
def _time_to_collision(
    geometry: _EgoGeometry, agents: AgentTracks, road_map: RoadMap, config: PDMConfig
) -> np.ndarray:
    checked = np.abs(geometry.speed) >= config.ttc_stopped_speed
    hits = _shifted_overlaps(geometry, agents, config.ttc_horizons, checked, config)
    p, t, k, a = np.nonzero(hits)
    offsets = np.array([_state_offset(horizon, config) for horizon in config.ttc_horizons], dtype=np.int64)
    angle = _relative_angle(geometry.center[p, t], geometry.heading[p, t], agents.xy[t + offsets[k], a])
    ahead = angle < np.deg2rad(config.ahead_angle_deg)
    not_behind = ~(angle > np.deg2rad(config.behind_angle_deg))
    lateral_risk = geometry.multiple_lanes | geometry.off_road | road_map.in_junction(geometry.center)
    infractions = np.zeros_like(hits)
    infractions[p, t, k, a] = ahead | (lateral_risk[p, t] & not_behind)

    # NAVSIM visits (state, horizon) in order and drops an agent after its first
    # harmless hit, so only each agent's first hit can be an infraction
    n_proposals, n_states, n_horizons, n_agents = hits.shape
    hits = hits.reshape(n_proposals, n_states * n_horizons, n_agents)
    infractions = infractions.reshape(hits.shape)
    first = hits.argmax(axis=1)[:, None, :]
    first_is_infraction = np.take_along_axis(infractions, first, axis=1)[:, 0, :]
    return np.where(first_is_infraction.any(axis=1), 0.0, 1.0)


def time_to_collision_within_bound(
    ego: np.ndarray, agents: AgentTracks, road_map: RoadMap, config: PDMConfig = DEFAULT_CONFIG
) -> np.ndarray:
    """TTC (P,) in {0, 1}."""
    ego = _validated_ego(ego)
    _check_agents(agents, ego.shape[1])
    return _time_to_collision(_ego_geometry(ego, road_map, config), agents, road_map, config)


# ------------------------------------------------------------------ C
def _time_derivative(values: np.ndarray, config: PDMConfig) -> np.ndarray:
    """d/dt along the last axis: Savitzky-Golay where the trajectory fits a window, else finite differences."""
    n = values.shape[-1]
    window = min(config.savgol_window, n if n % 2 else n - 1)
    if window < config.savgol_polyorder + 2:
        return np.gradient(values, config.dt, axis=-1)
    return values @ _savgol_derivative(n, window, config.savgol_polyorder, config.dt)


@lru_cache(maxsize=64)
def _savgol_derivative(n: int, window: int, polyorder: int, dt: float) -> np.ndarray:
    """scipy's Savitzky-Golay first derivative of an n-state signal (its edges fitted, mode interp) as the (n, n)
    matrix M with filter(values) = values @ M: the filter is linear, and a call of it cost a tenth of a step of
    the intersection's training env (two per PDM score, a score per proposal set and executed segment)."""
    matrix = savgol_filter(np.eye(n), window, polyorder, deriv=1, delta=dt, axis=-1)
    matrix.flags.writeable = False
    return matrix


def comfort(ego: np.ndarray, config: PDMConfig = DEFAULT_CONFIG) -> np.ndarray:
    """C (P,) in {0, 1}: 1 iff every comfort quantity stays within bounds at every state."""
    ego = _validated_ego(ego)
    speed = ego[..., 3]
    lon_accel, yaw_rate = _time_derivative(np.stack([speed, np.unwrap(ego[..., 2], axis=-1)]), config)
    lat_accel = speed * yaw_rate
    lon_jerk, yaw_accel, jerk = _time_derivative(
        np.stack([lon_accel, yaw_rate, np.hypot(lon_accel, lat_accel)]), config
    )
    within = (
        (lon_accel > config.min_lon_accel)
        & (lon_accel < config.max_lon_accel)
        & (np.abs(lat_accel) < config.max_abs_lat_accel)
        & (np.abs(jerk) < config.max_abs_jerk)
        & (np.abs(lon_jerk) < config.max_abs_lon_jerk)
        & (np.abs(yaw_rate) < config.max_abs_yaw_rate)
        & (np.abs(yaw_accel) < config.max_abs_yaw_accel)
    )
    return within.all(axis=-1).astype(np.float64)


# ------------------------------------------------------------------ PDMS
def pdm_score(
    ego: np.ndarray,
    agents: AgentTracks,
    road_map: RoadMap,
    route: Route,
    reference_progress: float | None = None,
    config: PDMConfig = DEFAULT_CONFIG,
    comfort_states: np.ndarray | None = None,
) -> PDMResult:
    """All sub-scores and PDMS (``combine``).  ``comfort_states`` (P, N, 4): the states C is judged on instead of
    ``ego`` (a closed-loop segment's recent history: its own few states are too short for the derivatives)."""
    ego = _validated_ego(ego)
    _check_agents(agents, ego.shape[1])
    geometry = _ego_geometry(ego, road_map, config)
    collisions = _collision_report(geometry, agents, config)
    dac = _drivable_area_compliance(geometry)
    multiplier = collisions.nc * dac
    ep, progress = ego_progress(ego, route, reference_progress, multiplier, config)
    ttc = _time_to_collision(geometry, agents, road_map, config)
    c = comfort(ego if comfort_states is None else comfort_states, config)
    return PDMResult(
        nc=collisions.nc,
        dac=dac,
        ep=ep,
        ttc=ttc,
        comfort=c,
        progress=progress,
        score=combine(collisions.nc, dac, ep, ttc, c, config),
        collisions=collisions,
    )


def combine(nc, dac, ep, ttc, c, config: PDMConfig = DEFAULT_CONFIG):
    """PDMS = NC x DAC x (w_EP EP + w_TTC TTC + w_C C) / (w_EP + w_TTC + w_C) from the sub-scores (floats, or
    arrays of any one shape)."""
    weights = config.weight_progress + config.weight_ttc + config.weight_comfort
    # NC x DAC (0, 0.5 or 1: zero or a power of two) scales exactly, so applying it before or after the division
    # gives the same bits
    return nc * dac * ((config.weight_progress * ep + config.weight_ttc * ttc + config.weight_comfort * c) / weights)
