"""Static map layers of a highway-env road network, rasterized once per road.

The PDM scorer asks, for thousands of points per planning step, "is this on the
drivable area?", "which lane is this in?", "is this inside a junction?".  Asking
highway-env lane by lane is Python-speed; a raster lookup is one numpy gather.
The same rasters give the BEV semantic labels, so labels and scores agree.

All coordinates here are highway-env world coordinates (see ``envs.frames``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType
from highway_env.road.road import RoadNetwork
from scipy import ndimage

LaneIndex = tuple[str, str, int]

STRIPE_PERIOD = 4.33  # [m] highway-env's LaneGraphics.STRIPE_SPACING
STRIPE_LENGTH = 3.0  # [m] highway-env's LaneGraphics.STRIPE_LENGTH
MARKING_WIDTH = 0.3  # [m] highway-env's LaneGraphics.STRIPE_WIDTH


def lane_centerline(lane: AbstractLane, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) and headings (N,) along a lane centerline, vectorized."""
    s = np.asarray(s, dtype=np.float64)
    if isinstance(lane, CircularLane):
        phi = lane.direction * s / lane.radius + lane.start_phase
        xy = lane.center + lane.radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        return xy, phi + np.pi / 2 * lane.direction
    try:  # StraightLane and SineLane broadcast over a column of longitudinals
        xy = np.asarray(lane.position(s[:, None], 0.0), dtype=np.float64).reshape(len(s), 2)
        heading = np.broadcast_to(np.asarray(lane.heading_at(s[:, None]), dtype=np.float64).reshape(-1), s.shape)
        return xy, heading.copy()
    except (ValueError, TypeError):
        xy = np.array([lane.position(v, 0.0) for v in s])
        return xy, np.array([lane.heading_at(v) for v in s])


def _lane_normal(heading: np.ndarray) -> np.ndarray:
    """Unit vector of increasing highway-env lateral coordinate, for straight and circular lanes alike."""
    return np.stack([-np.sin(heading), np.cos(heading)], axis=-1)


def _consecutive(edge_a: tuple[str, str], edge_b: tuple[str, str]) -> bool:
    """Same road, or one road leads into the other."""
    return edge_a == edge_b or edge_a[1] == edge_b[0] or edge_b[1] == edge_a[0]


@dataclass
class Raster:
    """Grid geometry: cell (i, j) covers x in [x0 + i r, x0 + (i+1) r), y likewise."""

    x0: float
    y0: float
    resolution: float
    shape: tuple[int, int]

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Integer cell indices of world points and whether they fall inside the grid."""
        i = np.floor((xy[..., 0] - self.x0) / self.resolution).astype(np.int64)
        j = np.floor((xy[..., 1] - self.y0) / self.resolution).astype(np.int64)
        inside = (i >= 0) & (i < self.shape[0]) & (j >= 0) & (j < self.shape[1])
        return np.clip(i, 0, self.shape[0] - 1), np.clip(j, 0, self.shape[1] - 1), inside


class RoadMap:
    """Drivable area, lane ids, junction cells and lane markings of a road network."""

    def __init__(self, network: RoadNetwork, resolution: float = 0.2, margin: float = 10.0, gap_fill: float = 1.0,
                 apron: float = 1.0, shoulder: float = 0.4):
        """``gap_fill`` [m]: notches narrower than twice this between lanes (where a ramp meets its
        road at an angle) count as drivable, as the paved junction they are.  ``apron`` [m]: how much
        wider than the lanes a jump between lanes is paved (see ``_jumps``).  ``shoulder`` [m]: paved
        margin beyond the outer lane edges (a box corner may cross the edge line by this much)."""
        self.network = network
        self.lane_indices: list[LaneIndex] = [
            (a, b, i) for a, tos in network.graph.items() for b, lanes in tos.items() for i in range(len(lanes))
        ]
        self.lanes = [network.get_lane(index) for index in self.lane_indices]
        step = resolution / 2
        samples = [self._sample_lane(lane, step) for lane in self.lanes]
        all_xy = np.concatenate([xy.reshape(-1, 2) for xy, _ in samples])
        lo = all_xy.min(0) - margin
        hi = all_xy.max(0) + margin
        shape = tuple(np.ceil((hi - lo) / resolution).astype(int))
        self.grid = Raster(float(lo[0]), float(lo[1]), resolution, (int(shape[0]), int(shape[1])))

        self.drivable = np.zeros(self.grid.shape, dtype=bool)
        self.lane_id = np.full(self.grid.shape, -1, dtype=np.int16)
        self.junction = np.zeros(self.grid.shape, dtype=bool)
        marking = np.zeros(self.grid.shape, dtype=bool)
        best_lateral = np.full(self.grid.shape, np.inf)
        edge_of_cell = np.full(self.grid.shape, -1, dtype=np.int32)
        edges = sorted({index[:2] for index in self.lane_indices})
        edge_id = {edge: k for k, edge in enumerate(edges)}

        for lane_number, (index, (xy, lateral)) in enumerate(zip(self.lane_indices, samples)):
            i, j, inside = self.grid.cells(xy)
            i, j, lat = i[inside], j[inside], np.abs(lateral)[inside]
            self.drivable[i, j] = True
            # nearest-centerline lane wins a cell covered by several lanes
            lane_best = np.full(self.grid.shape, np.inf)
            np.minimum.at(lane_best, (i, j), lat)
            better = lane_best < best_lateral
            best_lateral[better] = lane_best[better]
            self.lane_id[better] = lane_number
            # a cell already claimed by a road that neither leads to nor follows
            # this one is where roads cross, fork or merge: a junction
            claimed = edge_of_cell[i, j]
            unrelated = [c for c in np.unique(claimed) if c >= 0 and not _consecutive(edges[c], index[:2])]
            crossing = np.isin(claimed, unrelated)
            self.junction[i[crossing], j[crossing]] = True
            unclaimed = claimed < 0
            edge_of_cell[i[unclaimed], j[unclaimed]] = edge_id[index[:2]]
            marking |= self._rasterize_markings(self.lanes[lane_number], step)
        self.marking = marking
        radius = int(round(gap_fill / resolution))
        if radius > 0:
            disk = np.hypot(*np.mgrid[-radius:radius + 1, -radius:radius + 1]) <= radius
            self.drivable = ndimage.binary_closing(self.drivable, structure=disk)
        for end, start, half_width in self._jumps():
            self._pave(end, start, half_width + apron)
        shoulder_cells = int(round(shoulder / resolution))
        if shoulder_cells > 0:
            self.drivable = ndimage.binary_dilation(self.drivable, iterations=shoulder_cells)

    def _jumps(self):
        """Joints where highway-env's next lane starts metres away from, and at an angle to, the end of
        the lane before it (every roundabout entry and exit): a car following the route there swings its
        corners past both lanes, where a real road is paved.  Only the nearest lane of each road is
        joined; U-turns and plain lane shifts (the merge ramp's end) are not joints."""
        best: dict = {}
        for index, lane in zip(self.lane_indices, self.lanes):
            end_xy, end_h = lane_centerline(lane, np.array([lane.length]))
            for next_to in self.network.graph.get(index[1], {}):
                next_id, _ = self.network.next_lane_given_next_road(*index, next_to, None, end_xy[0])
                following = self.network.get_lane((index[1], next_to, next_id))
                start_xy, start_h = lane_centerline(following, np.array([0.0]))
                gap = float(np.linalg.norm(start_xy[0] - end_xy[0]))
                kink = abs((start_h[0] - end_h[0] + np.pi) % (2 * np.pi) - np.pi)
                key = (index[:2], next_to)
                if gap > 0.5 and np.radians(5) < kink < np.radians(90) and gap < best.get(key, (np.inf,))[0]:
                    best[key] = (gap, (end_xy[0], end_h[0]), (start_xy[0], start_h[0]), lane.width_at(lane.length) / 2)
        return [(end, start, half) for _, end, start, half in best.values()]

    def _pave(self, end: tuple, start: tuple, half_width: float) -> None:
        """Mark drivable the band swept from one lane cross-section to another."""
        step = self.grid.resolution / 2
        (a_xy, a_h), (b_xy, b_h) = end, start
        lateral = np.arange(-half_width, half_width + 1e-9, step)
        a = a_xy + lateral[:, None] * _lane_normal(np.array(a_h))
        b = b_xy + lateral[:, None] * _lane_normal(np.array(b_h))
        u = np.linspace(0.0, 1.0, int(np.linalg.norm(b_xy - a_xy) / step) + 2)
        i, j, inside = self.grid.cells((1 - u)[:, None, None] * a[None] + u[:, None, None] * b[None])
        self.drivable[i[inside], j[inside]] = True

    @staticmethod
    def _sample_lane(lane: AbstractLane, step: float) -> tuple[np.ndarray, np.ndarray]:
        s = np.arange(0.0, lane.length + step, step)
        center, heading = lane_centerline(lane, s)
        half = lane.width_at(0) / 2
        lateral = np.arange(-half, half + 1e-9, step)
        normal = _lane_normal(heading)
        xy = center[:, None, :] + lateral[None, :, None] * normal[:, None, :]
        return xy, np.broadcast_to(lateral[None, :], xy.shape[:2])

    def _rasterize_markings(self, lane: AbstractLane, step: float) -> np.ndarray:
        out = np.zeros(self.grid.shape, dtype=bool)
        s = np.arange(0.0, lane.length + step, step)
        center, heading = lane_centerline(lane, s)
        normal = _lane_normal(heading)
        half = lane.width_at(0) / 2
        offsets = np.arange(-MARKING_WIDTH / 2, MARKING_WIDTH / 2 + 1e-9, step / 2)
        for side, sign in ((0, -1.0), (1, 1.0)):
            kind = lane.line_types[side]
            if kind == LineType.NONE:
                continue
            keep = np.ones_like(s, dtype=bool) if kind != LineType.STRIPED else (s % STRIPE_PERIOD) < STRIPE_LENGTH
            pts = center[keep, None, :] + (sign * half + offsets)[None, :, None] * normal[keep, None, :]
            i, j, inside = self.grid.cells(pts)
            out[i[inside], j[inside]] = True
        return out

    # ----------------------------------------------------------------- queries
    def is_drivable(self, xy: np.ndarray) -> np.ndarray:
        i, j, inside = self.grid.cells(np.asarray(xy))
        return self.drivable[i, j] & inside

    def lane_at(self, xy: np.ndarray) -> np.ndarray:
        """Index into ``lane_indices`` of the lane under each point, -1 off-road."""
        i, j, inside = self.grid.cells(np.asarray(xy))
        return np.where(inside, self.lane_id[i, j], -1)

    def in_junction(self, xy: np.ndarray) -> np.ndarray:
        i, j, inside = self.grid.cells(np.asarray(xy))
        return self.junction[i, j] & inside

    def marking_at(self, xy: np.ndarray, dilation_cells: int = 0) -> np.ndarray:
        layer = self.marking if dilation_cells == 0 else self.dilated_marking(dilation_cells)
        i, j, inside = self.grid.cells(np.asarray(xy))
        return layer[i, j] & inside

    def dilated_marking(self, cells: int) -> np.ndarray:
        cache = self.__dict__.setdefault("_dilated", {})
        if cells not in cache:
            cache[cells] = ndimage.binary_dilation(self.marking, iterations=cells)
        return cache[cells]


CANDIDATES = 4  # segments Route.project measures exactly, the nearest by a cheaper bound


class Route:
    """A route centerline: a polyline through the lanes the ego must follow."""

    def __init__(self, xy: np.ndarray, speed_limit: np.ndarray):
        xy = np.asarray(xy, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        self.xy = xy[keep]
        self.speed_limit = np.asarray(speed_limit, dtype=np.float64)[keep]
        seg = np.diff(self.xy, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.seg_dir = seg / self.seg_len[:, None]
        self.s = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.s[-1])

    @classmethod
    def through_lanes(cls, network: RoadNetwork, lanes: list[LaneIndex], start_s: float, length: float | None = None,
                      step: float = 1.0) -> "Route":
        """The centerline of consecutive lanes, from ``start_s`` on the first, ``length`` metres long.

        ``length=None`` runs to the end of the last lane.
        """
        pieces, limits = [], []
        if length is None:
            length = sum(network.get_lane(index).length for index in lanes) - start_s
        remaining = length + start_s
        for k, index in enumerate(lanes):
            lane = network.get_lane(index)
            end = min(lane.length, remaining)
            s = np.arange(start_s if k == 0 else 0.0, end, step)
            s = np.append(s, end)
            xy, _ = lane_centerline(lane, s)
            pieces.append(xy)
            limits.append(np.full(len(s), lane.speed_limit if lane.speed_limit is not None else 30.0))
            remaining -= lane.length
            if remaining <= 0:
                break
        if remaining > 1e-6:
            raise ValueError(
                f"route through {lanes} is {length - remaining:.0f} m long, shorter than the requested "
                f"{length:.0f} m; lower the scenario's route_length"
            )
        return cls(np.concatenate(pieces), np.concatenate(limits))

    def project(self, xy: np.ndarray, near_s: float | None = None, window: tuple[float, float] = (-30.0, 200.0)
                ) -> tuple[np.ndarray, np.ndarray]:
        """Arc length along the route and unsigned distance to it, for points (..., 2).

        With ``near_s`` only the stretch [near_s + window[0], near_s + window[1]]
        is searched, so a route that passes near itself (a roundabout) cannot
        make progress jump.
        """
        pts = np.asarray(xy, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        outside = ((self.s[1:] < near_s + window[0]) | (self.s[:-1] > near_s + window[1]) if near_s is not None
                   else None)  # the segments the window leaves out
        # PDM-Closed projects every forecast agent state onto each candidate path (most of a highway plan): the
        # few nearest segments first, by squared distances from (point, segment) products, |rel - t dir|^2 =
        # |rel|^2 - t (2 rel.dir - t), with no (points, segments, 2) array; then on those alone the distances
        # as before, whose first minimum wins as it did among all (their order kept): the same result to the bit
        # unless more than CANDIDATES segments lie within the products' rounding (1e-9 m^2) of the nearest
        candidates = np.arange(len(self.seg_len))[None, :]
        if len(self.seg_len) > CANDIDATES:
            origin = self.xy[0]  # coordinates about it keep the cancellation in |rel|^2 small
            points, starts = flat - origin, self.xy[:-1] - origin
            along = points @ self.seg_dir.T - np.einsum("sk,sk->s", starts, self.seg_dir)[None, :]
            t = np.clip(along, 0.0, self.seg_len[None, :])
            squared = ((points * points).sum(axis=1)[:, None] - 2.0 * points @ starts.T
                       + (starts * starts).sum(axis=1)[None, :] - t * (2.0 * along - t))
            if outside is not None:
                squared = np.where(outside[None, :], np.inf, squared)
            candidates = np.sort(np.argpartition(squared, CANDIDATES - 1, axis=1)[:, :CANDIDATES], axis=1)
        rel = flat[:, None, :] - self.xy[candidates]
        direction = self.seg_dir[candidates]
        t = np.clip(np.einsum("nsk,nsk->ns", rel, direction), 0.0, self.seg_len[candidates])
        foot = self.xy[candidates] + t[..., None] * direction
        dist = np.linalg.norm(flat[:, None, :] - foot, axis=-1)
        if outside is not None:
            dist = np.where(outside[candidates], np.inf, dist)
        best = np.argmin(dist, axis=1)
        n = np.arange(len(flat))
        k = np.broadcast_to(candidates, dist.shape)[n, best]
        return (self.s[k] + t[n, best]).reshape(pts.shape[:-1]), dist[n, best].reshape(pts.shape[:-1])

    def heading_change(self, s: float, ahead: float) -> float:
        """Signed heading change (world frame) between s and s + ahead."""
        _, h0 = self.pose_at(s)
        _, h1 = self.pose_at(s + ahead)
        return float((h1 - h0 + np.pi) % (2 * np.pi) - np.pi)

    def pose_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        k = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.seg_len) - 1)
        xy = self.xy[k] + (s - self.s[k])[..., None] * self.seg_dir[k]
        return xy, np.arctan2(self.seg_dir[k, 1], self.seg_dir[k, 0])

    def speed_limit_at(self, s: np.ndarray) -> np.ndarray:
        k = np.clip(np.searchsorted(self.s, np.asarray(s), side="right") - 1, 0, len(self.speed_limit) - 1)
        return self.speed_limit[k]


def lanes_to(network: RoadNetwork, start: LaneIndex, destination: str | None) -> list[LaneIndex]:
    """The lanes a vehicle on ``start`` follows to the node ``destination``, as highway-env would pick them."""
    lanes = [start]
    if destination is None or start[1] == destination:
        return lanes
    path = network.shortest_path(start[1], destination)
    if not path:
        raise ValueError(f"no road leads from lane {start} to node '{destination}'")
    plan = [start] + [(a, b, None) for a, b in zip(path[:-1], path[1:])]
    current = start
    while current[1] != destination:
        end = network.get_lane(current).position(network.get_lane(current).length, 0.0)
        current = network.next_lane(current, route=plan, position=end)
        lanes.append(current)
    return lanes


def lane_path(network: RoadNetwork, lane_index: LaneIndex, start_s: float, length: float,
              route: list | None = None, step: float = 1.0) -> tuple[np.ndarray, np.ndarray, bool]:
    """Centerline (N, 2), headings (N,) from ``start_s`` on a lane, continued as highway-env's next_lane would.

    ``route`` (a highway-env route: lane indices, ids may be None) steers the
    choice at forks; it is not modified.  The flag says whether the lanes ran
    out before ``length``.
    """
    pieces, heads = [], []
    remaining = length
    index, s0 = lane_index, max(start_s, 0.0)
    plan = list(route) if route else None
    while True:
        lane = network.get_lane(index)
        s = np.arange(s0, lane.length, step)
        if len(s):
            xy, h = lane_centerline(lane, s)
            pieces.append(xy)
            heads.append(h)
            remaining -= lane.length - s0
        if remaining <= 0:
            return np.concatenate(pieces), np.concatenate(heads), False
        following = network.next_lane(index, route=plan, position=lane.position(lane.length, 0.0))
        if following == index:
            # the lane's last metre, so that even a vehicle past its end has a path to project on
            tail = np.array([max(lane.length - step, 0.0), lane.length])
            end_xy, end_h = lane_centerline(lane, tail)
            pieces.append(end_xy)
            heads.append(end_h)
            return np.concatenate(pieces), np.concatenate(heads), True
        index, s0 = following, 0.0
