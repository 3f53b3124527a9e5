"""The road the traffic drives on: highway-env's ``Road`` with its neighbour search memoized within one ``act()``.

In ``Road.act()`` every IDM / MOBIL vehicle asks ``neighbour_vehicles`` for its leader and follower on its lane,
its target lane and each side lane, and each ask projects every other vehicle onto that lane.  No vehicle moves
during ``act()``, so with ~20 vehicles asking about a handful of lanes most projections are repeats: they were
half of ``Road.act()`` and 30 % of an env step (py-spy, a sampling actor's rollout of two envs).
``MemoRoad`` projects each (lane, vehicle) pair once per ``act()``, and lists the vehicles on each asked lane (with
its connected lanes) once per ``act()``; the search over that list is highway-env 1.12.1's own, in its order, so the
traffic drives exactly as on the road it replaces (tests/test_traffic.py).  Outside ``act()`` (an expert's shadow
vehicle between two sub-steps) it projects afresh.
The intersection's ``RegulatedRoad`` checks every pair of vehicles for a conflict once per step, predicting both
paths each time; ``MemoRegulatedRoad`` predicts each vehicle once per check.  Every vehicle looks for its lane after
each sub-step among all lanes of the network; ``NearestLaneNetwork`` measures only those near it.  ``with_memos``
gives a scenario's road (``Road``, or the intersection's ``RegulatedRoad``) its memos and its network the nearest
lane search.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane, CircularLane, SineLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

ON_LANE_MARGIN = 1.0  # [m] highway-env's neighbour search counts a vehicle on a lane up to this far outside it


class MemoRoad(Road):
    """highway-env's Road whose ``neighbour_vehicles`` reuses each (lane, vehicle) projection within one ``act()``."""

    MEMOS: tuple[str, ...] = ("_projections", "_lane_vehicles")  # its memos: None outside the calls that fill them
    _projections: dict[tuple[int, int], tuple[float, bool]] | None = None
    _lane_vehicles: dict[LaneIndex, list] | None = None

    @contextlib.contextmanager
    def _memo(self, name: str) -> Iterator[None]:
        """The memo ``name`` keeps what is computed while the block runs, and is emptied after it."""
        setattr(self, name, {})
        try:
            yield
        finally:
            setattr(self, name, None)

    def _memoized(self, name: str, key: tuple, compute: Callable[[], Any]) -> Any:
        """``compute()``, taken from the memo ``name`` when it is filling and holds ``key``."""
        memo = getattr(self, name)
        if memo is None:
            return compute()
        if key not in memo:
            memo[key] = compute()
        return memo[key]

    def act(self) -> None:
        with self._memo("_projections"), self._memo("_lane_vehicles"):
            super().act()

    def _projection(self, lane: AbstractLane, thing) -> tuple[float, bool]:
        """The longitudinal coordinate of ``thing`` on ``lane`` and whether it is on the lane (within the margin)."""
        def project() -> tuple[float, bool]:
            s, lateral = lane.local_coordinates(thing.position)
            return s, lane.on_lane(thing.position, s, lateral, margin=ON_LANE_MARGIN)

        return self._memoized("_projections", (id(lane), id(thing)), project)

    def neighbour_vehicles(self, vehicle: Vehicle, lane_index: LaneIndex = None
                           ) -> tuple[Vehicle | None, Vehicle | None]:
        """``Road.neighbour_vehicles``: the preceding and following vehicle of ``vehicle`` on ``lane_index`` (its
        own lane by default), the connected lanes searched too when ``neighbour_vehicles_connected_lanes``."""
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        s = self._projection(lane, vehicle)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        # the order of highway-env's loop: the last of equal fronts wins (<=), the first of equal rears (>)
        for v, s_v in self._on_lanes(lane_index, lane):
            if v is vehicle:
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front = s_v
                v_front = v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear = s_v
                v_rear = v
        return v_front, v_rear

    def _on_lanes(self, lane_index: LaneIndex, lane: AbstractLane) -> list[tuple[Any, float]]:
        """Every vehicle and object (not Landmarks) on the lane ``lane_index`` or, with
        ``neighbour_vehicles_connected_lanes``, on a lane connected to it, with its longitudinal coordinate in the
        lane's frame (highway-env's search: the first of the lanes it is on counts), in the road's order.  It
        depends on the lane alone, so one ``act()`` computes it once per lane, for every vehicle that asks."""
        def compute() -> list[tuple[Any, float]]:
            lanes_offsets = self._search_lanes(lane_index, lane)
            found = []
            for v in self.vehicles + self.objects:
                if isinstance(v, Landmark):
                    continue
                for search_lane, offset in lanes_offsets:
                    s_v, on_lane = self._projection(search_lane, v)
                    if on_lane:
                        found.append((v, s_v + offset))
                        break  # matched on this lane, no need to check others
            return found

        return self._memoized("_lane_vehicles", lane_index, compute)

    def _search_lanes(self, lane_index: LaneIndex, lane: AbstractLane) -> list[tuple[AbstractLane, float]]:
        """The lanes searched for neighbours on ``lane_index``, each with the offset of its coordinate in the lane's."""
        lanes_offsets: list[tuple[AbstractLane, float]] = [(lane, 0)]
        if self.neighbour_vehicles_connected_lanes:
            _from, _to, _id = lane_index
            for next_lanes in self.network.graph.get(_to, {}).values():
                if _id < len(next_lanes):
                    lanes_offsets.append((next_lanes[_id], lane.length))
                elif next_lanes:
                    lanes_offsets.append((next_lanes[0], lane.length))
            for to_dict in self.network.graph.values():
                if _from in to_dict:
                    prev_lanes = to_dict[_from]
                    if _id < len(prev_lanes):
                        prev_lane = prev_lanes[_id]
                    elif prev_lanes:
                        prev_lane = prev_lanes[0]
                    else:
                        continue
                    lanes_offsets.append((prev_lane, -prev_lane.length))
        return lanes_offsets


class MemoRegulatedRoad(MemoRoad, RegulatedRoad):
    """The intersection's RegulatedRoad with MemoRoad's neighbour search, and its yielding rules predicting each
    vehicle's path once per enforcement: ``RegulatedRoad.is_conflict_possible`` predicts both vehicles of every
    pair, and predicting the ego deep-copies it (highway-env's ``Vehicle.predict_trajectory_constant_speed``),
    which made the pair checks 60 % of an intersection step (py-spy).  The rules change who yields and their
    target speeds, which no prediction reads."""

    MEMOS = (*MemoRoad.MEMOS, "_predictions")
    _predictions: dict[tuple[int, int, float], tuple] | None = None

    def enforce_road_rules(self) -> None:
        with self._memo("_predictions"):
            super().enforce_road_rules()

    def _predicted(self, vehicle: Vehicle, horizon: int, step: float) -> tuple:
        return self._memoized("_predictions", (id(vehicle), horizon, step),
                              lambda: vehicle.predict_trajectory_constant_speed(np.arange(step, horizon, step)))

    def is_conflict_possible(self, v1: Vehicle, v2: Vehicle, horizon: int = 3, step: float = 0.25) -> bool:
        """``RegulatedRoad.is_conflict_possible`` (highway-env 1.12.1, line for line) on the memoized predictions:
        whether the two vehicles' constant-speed paths overlap within ``horizon`` seconds."""
        positions_1, headings_1 = self._predicted(v1, horizon, step)
        positions_2, headings_2 = self._predicted(v2, horizon, step)
        for position_1, heading_1, position_2, heading_2 in zip(positions_1, headings_1, positions_2, headings_2,
                                                                strict=False):
            if np.linalg.norm(position_2 - position_1) > v1.LENGTH:  # the library's fast spherical pre-check
                continue
            if utils.rotated_rectangles_intersect(
                (position_1, 1.5 * v1.LENGTH, 0.9 * v1.WIDTH, heading_1),
                (position_2, 1.5 * v2.LENGTH, 0.9 * v2.WIDTH, heading_2),
            ):
                return True
        return False


ARC_SAMPLES = 64  # chords per circular lane in its bounding box


def lane_box(lane: AbstractLane) -> tuple[float, float, float, float]:
    """(x_min, y_min, x_max, y_max) holding the centre curve of a straight, sine or circular lane (for a sine lane,
    every point its local coordinates refer to); no box (all infinite) for another kind."""
    if isinstance(lane, StraightLane):
        ends = np.array([lane.start, lane.end], dtype=float)
        pad = abs(lane.amplitude) if isinstance(lane, SineLane) else 0.0
    elif isinstance(lane, CircularLane):
        angles = np.linspace(lane.start_phase, lane.end_phase, ARC_SAMPLES + 1)
        ends = lane.center + lane.radius * np.stack([np.cos(angles), np.sin(angles)], -1)
        # the arc between two samples stays within its sagitta of their chord
        pad = lane.radius * (1 - np.cos(abs(lane.end_phase - lane.start_phase) / ARC_SAMPLES / 2))
    else:
        return -np.inf, -np.inf, np.inf, np.inf
    pad += 1e-6  # [m] rounding
    return (*(ends.min(0) - pad), *(ends.max(0) + pad))


class NearestLaneNetwork(RoadNetwork):
    """highway-env's RoadNetwork whose ``get_closest_lane_index`` computes the distance to the lanes near the
    position only.  Every vehicle asks it after each of its 10 Hz sub-steps, and highway-env measures the distance
    to every lane of the network: 45 % of a roundabout step (cProfile, constant velocity).  A lane's distance
    (``distance_with_heading``: |lateral| + the longitudinal overshoot + the heading error) is at least the
    Euclidean distance of the position to the lane's centre curve, so at least its distance to the curve's
    bounding box (``lane_box``); lanes are measured nearest box first, and those whose box lies farther than the
    best distance so far cannot win.  Of equal distances the first lane in the network's order wins, as
    highway-env's argmin has it, so the answer is highway-env's (tests/test_traffic.py).  The boxes are made at
    the first call: the network is complete before a vehicle moves."""

    _boxes: tuple[list[LaneIndex], list[AbstractLane], np.ndarray] | None = None

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        if self._boxes is None:
            indexes = [(_from, _to, _id) for _from, to_dict in self.graph.items() for _to, lanes in to_dict.items()
                       for _id in range(len(lanes))]
            lanes = [self.graph[_from][_to][_id] for _from, _to, _id in indexes]
            self._boxes = indexes, lanes, np.array([lane_box(lane) for lane in lanes])
        indexes, lanes, boxes = self._boxes
        outside = np.maximum(np.maximum(boxes[:, :2] - position, position - boxes[:, 2:]), 0.0)
        bounds = np.hypot(outside[:, 0], outside[:, 1])
        best, best_order = np.inf, -1
        for order in np.argsort(bounds, kind="stable"):
            if bounds[order] > best:
                break
            distance = lanes[order].distance_with_heading(position, heading)
            if distance < best or distance == best and order < best_order:
                best, best_order = distance, order
        return indexes[best_order]


MEMO_ROADS: dict[type[Road], type[Road]] = {Road: MemoRoad, RegulatedRoad: MemoRegulatedRoad}


def with_memos(road: Road) -> Road:
    """The same road (all its state: network, vehicles, objects, random state, a RegulatedRoad's step count) with
    its memos, and what it holds pointing at it; a road of another class (a scenario's own) is returned as it is."""
    memo_class = MEMO_ROADS.get(type(road))
    if memo_class is None:
        return road
    memo = memo_class.__new__(memo_class)
    memo.__dict__.update(vars(road))
    memo.__dict__.update(dict.fromkeys(memo_class.MEMOS))  # its attributes stay the same set from here on
    if type(memo.network) is RoadNetwork:
        memo.network.__class__ = NearestLaneNetwork
    for thing in memo.vehicles + memo.objects:
        thing.road = memo
    return memo
