"""PDM-Closed-style privileged planner: the demonstrator and the EP reference.

As in nuPlan's PDM-Closed (Dauner et al., 2023): IDM proposals along the
centerlines of the current and adjacent lanes (each followed along the route),
at several target speeds, each tracked with the same controller the ego uses and
scored by the PDM scorer against forecasts of the other vehicles; the best score
wins.  Adaptations to highway-env, each chosen for closed-loop safety:

- forecasts follow each vehicle's own lane/route at constant speed
  (highway-env's ``predict_trajectory_constant_speed``) instead of a straight
  constant-velocity line, which is wrong on roundabout arcs;
- a proposal leaving its lane for an adjacent one blends the lateral offset out
  over ``lateral_blend_time`` instead of jumping onto the target centerline, so
  lane changes stay within the comfort bounds;
- a full-stop proposal (speed fraction 0) is offered, braking at nuPlan's
  ``decel_max``, so yielding is always possible at intersections; one more full
  stop on the current lane brakes at the tracker's limit (8 m/s^2), the
  counterpart of PDM-Closed's emergency brake: it fails comfort, so it wins only
  when every comfortable proposal collides or fails TTC;
- a lane that ends (the merge ramp) puts a stopped virtual leader at its end;
- gap acceptance at junctions: a target speed whose profile (continued past the 4 s horizon at its final
  speed, over the forecasts' 4.9 s) would have the ego's front in the next junction when a vehicle with right
  of way (a higher highway-env lane priority, which the simulator's own traffic yields by) crosses, merges
  into or comes against the path's junction stretch near where the ego then is, stops at the junction's entry
  behind a stopped virtual leader, as PDM-Closed's IDM stops at a red light's stop line.  Without it, once
  nuPlan's IDM limits made the comfortable choices slower, the 0.2 speed fraction crept into the intersection
  at 2 m/s (too slow for TTC's 0.9 s look-ahead to reach anyone within 4 s, so it outscored stopping) and was
  then caught inside by the crossing traffic it could not see yet: the logged future failed TTC on 6 of 13
  intersection frames of train seed 0 (``tests/test_open_loop.py``: TTC 0.77 over both scenarios; now 1.0,
  PDMS 0.95; 0.94 on the set of ``tests/test_evaluate_open_loop.py``).  Vehicles on the lane beside the path
  count (a turning ego's TTC look-ahead reaches into it).  Checks that waited for a gap over the whole
  stretch, or also for vehicles passing beside the entry, left 1 to 3 of the 10 closed-loop intersection
  test episodes incomplete in dense traffic; this one completes all (intersection PDMS 0.787 against 0.801:
  it waits more, EP 0.52 against 0.56).  Where priorities tie (roundabout, merge) nothing changes.

Kept from nuPlan (tuplan_garage ``BatchIDMPolicy``): IDM accel_max 1.5 m/s^2 and
decel_max 3.0 m/s^2, the acceleration clipped to [-decel_max, accel_max], well
inside nuPlan's comfort bounds.  Plans are continuous with the car's state: a
path always reaches back behind the ego (a lane entered less than 10 m ago is
extended backwards), so the ego's projection never clamps to a path start ahead
of it, which made the plan start metres ahead and sideways of the car.  Without
these the logged drive braked at 8 m/s^2, jumped by +5 m/s^2 and swerved after
replans (open-loop PDMS of its own future 0.59 on the test set of
``tests/test_evaluate_open_loop.py``).  Limiting the IDM's jerk from the car's
current acceleration (3 m/s^3) lifted that to 0.94 but delayed braking enough
that 3 of 10 roundabout test episodes ended in (not-at-fault) side collisions
with merging traffic, so it is not done.

It lives in ``envs`` (not ``policies``) because the environment needs it to
normalize ego progress; ``policies.experts`` exposes it as a driving policy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from highway_env.vehicle.kinematics import Vehicle

from envs import pdms
from envs.frames import world_to_ego
from envs.road_map import Route, lane_path
from envs.tracker import PLAN_DT, PLAN_STEPS, TrackerConfig, rollout


@dataclass(frozen=True)
class PDMClosedConfig:
    speed_fractions: tuple[float, ...] = (1.0, 0.8, 0.6, 0.4, 0.2, 0.0)  # of the lane's speed limit
    adjacent_lanes: bool = True  # also propose the lanes left and right of the current one
    path_length: float = 200.0  # [m] of centerline per proposal
    path_step: float = 2.0  # [m] centerline sampling
    path_smoothing: float = 2.0  # [m] Gaussian smoothing of the centerline
    lateral_blend_time: float = 1.5  # [s] to remove the offset from a proposal's centerline
    # nuPlan PDM-Closed's BatchIDMPolicy (tuplan_garage): accel_max 1.5, decel_max 3.0, and the IDM's acceleration
    # is clipped to [-decel_max, accel_max], well inside nuPlan's comfort bounds (lon accel [-4.05, 2.40] m/s^2)
    idm_max_acceleration: float = 1.5  # [m/s^2] nuPlan PDM-Closed IDM accel_max
    idm_comfortable_deceleration: float = 3.0  # [m/s^2] nuPlan decel_max: in the IDM's braking term
    idm_max_deceleration: float = 3.0  # [m/s^2] nuPlan decel_max: the IDM's braking limit
    stop_deceleration: float = 3.0  # [m/s^2] the full-stop proposals brake at this (nuPlan decel_max)
    # one more full stop on the current lane at the tracker's braking limit: PDM-Closed's emergency brake, chosen
    # only when every comfortable proposal collides or fails TTC (its comfort fails, C weighs 2 of 12)
    emergency_deceleration: float = 8.0  # [m/s^2] TrackerConfig.min_acceleration
    idm_min_gap: float = 2.0  # [m] bumper to bumper at standstill
    idm_headway: float = 1.5  # [s]
    idm_exponent: float = 4.0
    max_lateral_acceleration: float = 3.0  # [m/s^2] curves cap the target speed (highway-env's limits ignore curvature)
    curve_deceleration: float = 2.0  # [m/s^2] braking assumed when slowing ahead of a curve
    corridor_margin: float = 0.5  # [m] beyond the half widths: an agent this close to the path is in the way
    forecast_range: float = 80.0  # [m]
    # gap acceptance at junctions (_junction_stop_lines): a target speed that would be in the junction when traffic
    # with right of way passes near it there stops at the junction's entry instead
    junction_clearance: float = 5.0  # [m] vehicle centre to path: on the path's lane or the one beside it (4 m)
    junction_conflict_angle: float = 30.0  # [deg] heading off the path's by more: crossing, merging or oncoming
    junction_moving_speed: float = 0.1  # [m/s] a vehicle slower than this is a standing obstacle, not traffic
    junction_buffer: float = 2.0  # [m] beyond the two half lengths: a vehicle this close along the path meets the ego
    junction_gap_bridge: float = 6.0  # [m] junction points this close along the path are one junction


@dataclass
class PlanResult:
    plan: np.ndarray  # (8, 3) ego frame, the chosen proposal
    proposals: np.ndarray  # (P, 8, 3) ego frame
    scores: pdms.PDMResult
    best: int
    rollouts: np.ndarray  # (P, T+1, 4) world-frame tracked states


class PDMClosedPlanner:
    def __init__(self, config: PDMClosedConfig | None = None):
        self.config = config or PDMClosedConfig()

    # ------------------------------------------------------------------ plan
    def plan(self, env) -> PlanResult:
        ego = env.vehicle
        cfg = self.config
        dt = env.dt
        steps = int(round(PLAN_STEPS * PLAN_DT / dt))
        times = np.arange(steps + 1) * dt
        # forecasts run past the horizon by the longest TTC look-ahead, as NAVSIM's do
        beyond = int(np.ceil(max(env.pdm_config.ttc_horizons) / dt))
        agents = self.forecast(env, np.arange(steps + beyond + 1) * dt)
        paths = self._candidate_paths(env)
        proposals_world, headings = [], []
        blend = 1.0 - _smoothstep(times / cfg.lateral_blend_time)
        for k, (path, dead_end) in enumerate(paths):
            s, offset0 = _project(path, ego.position)
            s_t = self._idm_profiles(ego.speed, s, path, dead_end, agents, times, env.pdm_config, emergency=k == 0,
                                     road_map=env.road_map)
            for s_profile in s_t:
                xy, heading = _along(path, s_profile, offset0 * blend)
                proposals_world.append(xy)
                headings.append(heading)
        proposals_world = np.array(proposals_world)  # (P, T+1, 2)
        headings = np.array(headings)
        every = int(round(PLAN_DT / dt))
        plan_xy = proposals_world[:, every::every][:, :PLAN_STEPS]
        tracker = TrackerConfig(dt=dt, vehicle_length=ego.LENGTH)
        start = np.repeat(ego.state[None], len(plan_xy), axis=0)
        rolled = rollout(start, plan_xy, steps, tracker)
        scores = pdms.pdm_score(rolled, agents, env.road_map, env.route, None, env.pdm_config)
        best = int(np.argmax(scores.score))
        xy_ego, h_ego = world_to_ego(plan_xy, headings[:, every::every][:, :PLAN_STEPS], ego.position, ego.heading)
        proposals = np.concatenate([xy_ego, h_ego[..., None]], axis=-1).astype(np.float32)
        return PlanResult(proposals[best], proposals, scores, best, rolled)

    # ------------------------------------------------------------- forecasts
    def forecast(self, env, times: np.ndarray) -> pdms.AgentTracks:
        """Constant-speed forecasts along each vehicle's (target) lane and route."""
        ego = env.vehicle
        network = env.road.network
        objects = [
            o for o in env.nearby_objects() if np.linalg.norm(o.position - ego.position) < self.config.forecast_range
        ]
        xy = np.zeros((len(times), len(objects), 2))
        heading = np.zeros((len(times), len(objects)))
        speed = np.zeros((len(times), len(objects)))
        blend = 1.0 - _smoothstep(times / self.config.lateral_blend_time)
        for k, o in enumerate(objects):
            moving = isinstance(o, Vehicle) and not o.crashed and o.speed > 0.1
            speed[:, k] = o.speed if moving else 0.0
            if not moving:
                xy[:, k], heading[:, k] = o.position, o.heading
                continue
            lane_index = getattr(o, "target_lane_index", None) or o.lane_index
            lane = network.get_lane(lane_index)
            s0, _ = lane.local_coordinates(o.position)
            path_xy, _, _ = lane_path(network, lane_index, s0 - 5.0, o.speed * times[-1] + 10.0, getattr(o, "route", None))
            path = Route(path_xy, np.zeros(len(path_xy)))
            s, offset = _project(path, o.position)
            xy[:, k], heading[:, k] = _along(path, s + o.speed * times, offset * blend)
        return pdms.AgentTracks(
            xy=xy, heading=heading, speed=speed,
            length=np.array([o.LENGTH for o in objects], dtype=np.float64),
            width=np.array([o.WIDTH for o in objects], dtype=np.float64),
            valid=np.ones((len(times), len(objects)), dtype=bool),
            static=np.array([not isinstance(o, Vehicle) for o in objects], dtype=bool),
        )

    # ----------------------------------------------------------------- paths
    def _candidate_paths(self, env) -> list[tuple[Route, bool]]:
        """(centerline with the lane's speed limit, dead end) per candidate lane."""
        network = env.road.network
        current = self._route_lane(env)
        lanes = [current]
        if self.config.adjacent_lanes:
            lanes += [
                side for side in network.side_lanes(current)
                if not network.get_lane(side).forbidden and network.get_lane(side).is_reachable_from(env.vehicle.position)
            ]
        return [self._path_from(env, lane_index) for lane_index in lanes]

    @staticmethod
    def _route_lane(env):
        """The ego's lane if it lies on the route's roads, else the route lane it is closest to."""
        ego_lane = env.vehicle.lane_index
        route_edges = [lane[:2] for lane in env.route_lanes]
        if ego_lane[:2] in route_edges:
            return ego_lane
        network = env.road.network
        return min(env.route_lanes, key=lambda lane: network.get_lane(lane).distance(env.vehicle.position))

    def _path_from(self, env, lane_index) -> tuple[Route, bool]:
        """Centerline from 10 m behind the ego along the lane and the route, its speed limit, and whether it
        ends before the route does (a lane that merges away)."""
        network = env.road.network
        route_edges = [lane[:2] for lane in env.route_lanes]
        start = network.get_lane(lane_index).local_coordinates(env.vehicle.position)[0] - 10.0
        later = route_edges[route_edges.index(lane_index[:2]) + 1:] if lane_index[:2] in route_edges else []
        route = [lane_index] + [(a, b, None) for a, b in later]
        xy, heading, ran_out = lane_path(network, lane_index, start, self.config.path_length, route,
                                         self.config.path_step)
        if start < 0.0:
            # the ego is within 10 m of the lane's start (just past a roundabout entry or exit): lane_path starts
            # at the lane's start, possibly ahead of the ego, where the projection would clamp and the plan would
            # jump metres ahead and sideways (the tracker then saturates at its +5 m/s^2).  Extend the path
            # straight back along its first heading, so that the ego always projects inside it.
            back = np.arange(int(np.ceil(-start / self.config.path_step)), 0, -1) * self.config.path_step
            xy = np.concatenate([xy[0] - back[:, None] * np.array([np.cos(heading[0]), np.sin(heading[0])]), xy])
            heading = np.concatenate([np.full(len(back), heading[0]), heading])
        if ran_out and network.get_closest_lane_index(xy[-1])[:2] == route_edges[-1]:
            # the road ends where the route does: drive on through the end instead of stopping at it
            extra = np.arange(1, int(self.config.path_length / self.config.path_step) + 1) * self.config.path_step
            xy = np.concatenate([xy, xy[-1] + extra[:, None] * np.array([np.cos(heading[-1]), np.sin(heading[-1])])])
            ran_out = False
        # highway-env joins lanes with heading kinks (roundabout entries); a tracked car overshoots a kink
        xy = ndimage.gaussian_filter1d(xy, self.config.path_smoothing / self.config.path_step, axis=0, mode="nearest")
        limit = network.get_lane(lane_index).speed_limit or 30.0
        return Route(xy, np.full(len(xy), float(limit))), ran_out

    # ------------------------------------------------------------------- IDM
    def _idm_profiles(self, speed0, s0, path: Route, dead_end, agents: pdms.AgentTracks, times,
                      pdm_config: pdms.PDMConfig, emergency: bool = False, road_map=None) -> np.ndarray:
        """Arc length along the path (V, T+1) for each target speed, IDM behind the forecast leaders; with
        ``emergency`` one more full stop at ``emergency_deceleration`` (the last row).  With ``road_map``, a
        target speed that would be in the next junction when traffic with right of way passes near it there
        (``_junction_stop_lines``) stops at the junction's entry instead."""
        cfg = self.config
        targets = np.array(cfg.speed_fractions) * path.speed_limit[0]
        stop_deceleration = np.where(targets <= 1e-3, cfg.stop_deceleration, cfg.idm_max_deceleration)
        if emergency:
            targets = np.append(targets, 0.0)
            stop_deceleration = np.append(stop_deceleration, cfg.emergency_deceleration)
        if agents.xy.shape[1]:
            agent_s, agent_d = path.project(agents.xy)  # (N, A)
        else:
            agent_s = agent_d = np.zeros((agents.num_states, 0))
        no_line = np.full(len(targets), np.inf)
        out = self._integrate(speed0, s0, path, dead_end, agents, agent_s, agent_d, times, pdm_config, targets,
                              stop_deceleration, no_line)
        if road_map is not None:
            stop_line = self._junction_stop_lines(out, s0, path, agents, agent_s, agent_d, times, pdm_config,
                                                  road_map)
            stop_line = np.where(targets > 1e-3, stop_line, np.inf)  # the full stops stop anyway
            if np.isfinite(stop_line).any():
                out = self._integrate(speed0, s0, path, dead_end, agents, agent_s, agent_d, times, pdm_config,
                                      targets, stop_deceleration, stop_line)
        return out

    def _junction_stop_lines(self, profiles, s0, path: Route, agents: pdms.AgentTracks, agent_s, agent_d, times,
                             pdm_config: pdms.PDMConfig, road_map) -> np.ndarray:
        """Per profile (V,), the arc length of a virtual stop line at the next junction's entry, inf for none.

        Gap acceptance at a junction: a profile that would have its front inside the junction when a vehicle with
        right of way crosses, merges into or comes against the path's junction stretch near where the ego then
        is, stops at the entry instead, as PDM-Closed's IDM stops at a red light's stop line.  Past the 4 s
        horizon the profile goes on at its final speed, over the forecasts' 4.9 s: a slow crawl scores well over
        4 s (it is too slow for TTC's 0.9 s look-ahead to reach anyone) but is still in the junction when the
        traffic arrives.  Only while the ego is still before the junction: inside it, stopping is no better than
        getting out, and the scorer decides."""
        cfg = self.config
        none = np.full(len(profiles), np.inf)
        half = pdm_config.ego_length / 2
        front0 = s0 + half
        junction = road_map.in_junction(path.xy)
        if junction[np.searchsorted(path.s, front0).clip(0, len(path.s) - 1)] or not agents.num_agents:
            return none  # already inside, or nobody to yield to
        ahead = np.flatnonzero(junction & (path.s > front0))
        if not len(ahead):
            return none
        # the junction's stretch of the path: its first run of junction points, short gaps (the raster marks only
        # where lanes overlap) bridged
        gaps = np.flatnonzero(np.diff(path.s[ahead]) > cfg.junction_gap_bridge)
        last = ahead[gaps[0]] if len(gaps) else ahead[-1]
        entry, exit_ = float(path.s[ahead[0]]), float(path.s[last])
        # traffic with right of way: moving vehicles on, or on a lane beside, the junction's stretch, not driving
        # along the path there (a leader is the IDM's), on a lane of higher priority than the path's through the
        # junction, as highway-env's RegulatedRoad gives right of way (its traffic yields by lane priority, so the
        # others yield to the ego; where priorities tie, roundabout and merge, the scorer alone decides, as before)
        _, path_heading = path.pose_at(agent_s)
        misaligned = np.abs((agents.heading - path_heading + np.pi) % (2 * np.pi) - np.pi) > np.deg2rad(
            cfg.junction_conflict_angle)
        moving = (~agents.static & (agents.speed[0] > cfg.junction_moving_speed))[None]
        # the path's own priority: the median over its stretch (where lanes cross, a point may lie on another lane)
        own_priority = np.median(_lane_priority(road_map, path.xy[ahead[0]:last + 1]))
        near = ((agent_s >= entry) & (agent_s <= exit_) & (agent_d < cfg.junction_clearance) & misaligned & moving
                & agents.valid & (_lane_priority(road_map, agents.xy) > own_priority))  # (N, A)
        if not near.any():
            return none
        # where each profile is when they are there: past the horizon, on at its final speed
        dt = times[1] - times[0]
        agent_times = np.arange(agents.num_states) * dt
        end_speed = (profiles[:, -1] - profiles[:, -2]) / dt
        ego_s = np.where(agent_times[None] <= times[-1],
                         np.array([np.interp(agent_times, times, row) for row in profiles]),
                         profiles[:, -1:] + end_speed[:, None] * (agent_times[None] - times[-1]))  # (V, N)
        reach = half + agents.length[None, None] / 2 + cfg.junction_buffer  # (1, 1, A)
        # only while the ego's front is in the junction: before it, a vehicle beside the entry passes harmlessly
        meets = near[None] & (np.abs(agent_s[None] - ego_s[:, :, None]) < reach) & (ego_s + half > entry)[:, :, None]
        return np.where(meets.any(axis=(1, 2)), entry, np.inf)

    def _integrate(self, speed0, s0, path: Route, dead_end, agents: pdms.AgentTracks, agent_s, agent_d, times,
                   pdm_config: pdms.PDMConfig, targets, stop_deceleration, stop_line) -> np.ndarray:
        """The IDM rollouts (V, T+1); ``stop_line`` (V,) puts a stopped virtual leader there (inf: none)."""
        cfg = self.config
        dt = times[1] - times[0]
        path_s = path.s
        curve_speed = self._curve_speed(path.xy, path_s)
        ego_length, ego_width = pdm_config.ego_length, pdm_config.ego_width
        in_way = agent_d < (ego_width + agents.width[None]) / 2 + cfg.corridor_margin
        rear_of_agent = agent_s - agents.length[None] / 2
        s = np.full(len(targets), s0)
        v = np.full(len(targets), speed0)
        out = np.empty((len(targets), len(times)))
        out[:, 0] = s
        for k in range(1, len(times)):
            front = s + ego_length / 2
            gaps = rear_of_agent[k - 1][None, :] - front[:, None]  # (V, A)
            candidate = in_way[k - 1][None, :] & (rear_of_agent[k - 1][None, :] > s[:, None] - ego_length / 2)
            gaps = np.where(candidate, gaps, np.inf)
            leader_speed = np.zeros_like(gaps)
            if gaps.shape[1]:
                leader_speed = np.broadcast_to(agents.speed[k - 1][None, :], gaps.shape)
            if dead_end:
                gaps = np.concatenate([gaps, (path_s[-1] - front)[:, None]], axis=1)
                leader_speed = np.concatenate([leader_speed, np.zeros((len(s), 1))], axis=1)
            if np.isfinite(stop_line).any():
                gaps = np.concatenate([gaps, (stop_line - front)[:, None]], axis=1)
                leader_speed = np.concatenate([leader_speed, np.zeros((len(s), 1))], axis=1)
            if gaps.shape[1]:
                lead = np.argmin(gaps, axis=1)
                gap = np.maximum(gaps[np.arange(len(s)), lead], 0.05)
                dv = v - leader_speed[np.arange(len(s)), lead]
            else:
                gap = np.full(len(s), np.inf)
                dv = np.zeros(len(s))
            target = np.minimum(targets, np.interp(s, path_s, curve_speed))
            acceleration = self._idm(v, target, gap, dv, stop_deceleration, dt)
            v_next = np.maximum(v + acceleration * dt, 0.0)
            s = s + 0.5 * (v + v_next) * dt
            v = v_next
            out[:, k] = s
        return out

    def _curve_speed(self, path_xy: np.ndarray, path_s: np.ndarray) -> np.ndarray:
        """Highest speed at each path point that keeps lateral acceleration bounded here and, braking at
        ``curve_deceleration``, at every curve ahead."""
        cfg = self.config
        heading = np.unwrap(np.arctan2(*np.diff(path_xy, axis=0).T[::-1]))
        curvature = np.abs(np.gradient(heading, path_s[:-1])) if len(heading) > 1 else np.zeros(1)
        curvature = np.append(curvature, curvature[-1])
        local_squared = cfg.max_lateral_acceleration / np.maximum(curvature, 1e-6)
        # v(s_i)^2 = min_{j >= i} v_j^2 + 2 b (s_j - s_i): a reversed running minimum
        budget = local_squared + 2.0 * cfg.curve_deceleration * path_s
        ahead_min = np.minimum.accumulate(budget[::-1])[::-1]
        return np.sqrt(np.maximum(ahead_min - 2.0 * cfg.curve_deceleration * path_s, 0.0))

    def _idm(self, v, target, gap, dv, max_deceleration, dt) -> np.ndarray:
        """IDM acceleration, clipped to [-max_deceleration, idm_max_acceleration] per row; a stop row (target 0)
        brakes at its limit until it stands still (stopping exactly within the step, no reversing)."""
        cfg = self.config
        free = 1.0 - np.power(np.clip(v / np.maximum(target, 1e-3), 0.0, None), cfg.idm_exponent)
        desired = cfg.idm_min_gap + np.maximum(
            0.0, v * cfg.idm_headway + v * dv / (2.0 * np.sqrt(cfg.idm_max_acceleration * cfg.idm_comfortable_deceleration))
        )
        interaction = np.where(np.isfinite(gap), (desired / gap) ** 2, 0.0)
        acceleration = np.clip(cfg.idm_max_acceleration * (free - interaction), -max_deceleration,
                               cfg.idm_max_acceleration)
        return np.where(target <= 1e-3, -np.minimum(max_deceleration, v / dt), acceleration)


def _lane_priority(road_map, xy: np.ndarray) -> np.ndarray:
    """highway-env's right-of-way level (``AbstractLane.priority``) of the lane under each point, -1 off-road."""
    table = np.array([lane.priority for lane in road_map.lanes] + [-1])
    return table[road_map.lane_at(xy)]


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10 - 15 * x + 6 * x * x)


def _project(path: Route, point: np.ndarray) -> tuple[float, float]:
    """Arc length of the foot of ``point`` on the path and its signed offset (highway-env lateral)."""
    s, _ = path.project(point)
    xy, heading = path.pose_at(s)
    normal = np.array([-np.sin(heading), np.cos(heading)])
    return float(s), float(np.dot(point - xy, normal))


def _along(path: Route, s, lateral) -> tuple[np.ndarray, np.ndarray]:
    """Positions and headings at arc lengths ``s`` with a lateral offset (highway-env's lateral axis)."""
    xy, heading = path.pose_at(s)
    normal = np.stack([-np.sin(heading), np.cos(heading)], axis=-1)
    return xy + np.asarray(lateral)[..., None] * normal, heading
