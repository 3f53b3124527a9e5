"""Synthetic multi-view camera rig: pinhole cameras rendered from the simulator state.

VeteranAD is camera-only; highway-env has no perspective camera, so the rig is
ray cast here in pure numpy from the same geometry as the labels
(``TrajectoryDrivingEnv.bev_semantics`` / ``agent_boxes``):

* the ground plane z = 0 of the ego frame, looked up in the ``RoadMap`` rasters
  (``drivable`` -> road surface, ``marking`` -> lane markings, else off-road);
* every valid agent row as a solid box (x, y, heading, length, width of the
  row, height ``vehicle_height``) standing on the ground, hit with the slab
  method in the box's own frame; the nearest hit along a ray wins (a near
  vehicle hides a far one, a vehicle hides the road behind it);
* sky where a ray meets neither.

Frames (docs/design.md sections 3-4): the ego frame is x forward, y left, z up from
the ground; a camera frame is OpenCV's, x right, y down, z forward.
``camera_to_ego()[c] @ [p_cam, 1] = [p_ego, 1]``.  Pixel convention is
OpenCV's too: the centre of pixel (row r, column q) is at image coordinates
(u, v) = (q, r), so the principal point of a centred camera is
((W - 1) / 2, (H - 1) / 2) and ``project`` returns coordinates whose rounding
is the pixel index.

Mounting angles: ``yaw_deg`` turns the camera about the ego z axis,
counter-clockwise (positive = looking left); ``pitch_deg`` turns it about the
ego y axis by the right-hand rule, positive = tilted down (ISO 8855).

The env (``TrajectoryDrivingEnv``, config key ``cameras``) renders every object
in perception range, not only the ``agents_max`` rows of the observation, with
a stable id per vehicle so that each car keeps its colour.

A look at a scenario: ``python -m rl_veteranad.eval.sensors_preview --scenario highway --seed 0 --out X.png``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Any

import numpy as np

from rl_veteranad.common.config import ConfigError, load_yaml
from envs.frames import box_corners, ego_to_world

# --------------------------------------------------------------------- colours
SKY = np.array([150, 196, 236], dtype=np.uint8)
OFF_ROAD = np.array([96, 128, 72], dtype=np.uint8)
ROAD = np.array([88, 88, 92], dtype=np.uint8)
MARKING = np.array([236, 236, 228], dtype=np.uint8)
# saturated vehicle colours, none of them grey, grass green, sky blue or white at any shade
VEHICLE_PALETTE = np.array(
    [
        [220, 40, 40],  # red
        [240, 140, 20],  # orange
        [230, 210, 30],  # yellow
        [150, 60, 200],  # purple
        [230, 60, 170],  # magenta
        [20, 180, 200],  # cyan
        [40, 70, 220],  # blue
        [150, 90, 40],  # brown
        [250, 150, 180],  # pink
        [20, 130, 120],  # teal
    ],
    dtype=np.float32,
)
# Lambert shading of box faces: light from above, behind-left of the ego, fixed in the ego frame
LIGHT_EGO = np.array([-0.4, 0.3, 1.0]) / np.linalg.norm([-0.4, 0.3, 1.0])
AMBIENT = 0.35

# per-pixel camera semantics, the classes of BEV_CLASSES (envs.driving_env)
BACKGROUND, DRIVABLE, LANE_MARKING, VEHICLE = 0, 1, 2, 3
# what a ray meets before vehicles are cast: off-road ground, road, marking, sky -> colour and class
_PIX_OFF_ROAD, _PIX_ROAD, _PIX_MARKING, _PIX_SKY = 0, 1, 2, 3
_PIX_RGB = np.stack([OFF_ROAD, ROAD, MARKING, SKY], axis=1)  # (3, 4)
_PIX_SEMANTICS = np.array([BACKGROUND, DRIVABLE, LANE_MARKING, BACKGROUND], dtype=np.uint8)

CAMERA_FIELDS = ("name", "position", "yaw_deg", "pitch_deg", "hfov_deg", "width", "height")
RIG_FIELDS = ("cameras", "vehicle_height", "near", "marking_antialias")
# marking dilations (raster cells) a ground pixel may use: the one nearest half its footprint, so that far
# lines stay about a pixel wide instead of breaking up; capped (0.8 m at 0.2 m cells) so that lines
# never grow over the lanes near the horizon, where they alias instead
_DILATION_LEVELS = (0, 1, 2, 3, 4)
# cv -> ego axes for a level camera looking along ego +x: x right = -y, y down = -z, z forward = +x
_CV_TO_EGO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


# ---------------------------------------------------------------------- config
@dataclass(frozen=True)
class CameraSpec:
    """One pinhole camera: mounting in the ego frame, orientation, field of view, resolution."""

    name: str
    position: tuple[float, float, float]  # [m] ego frame; z above the ground
    yaw_deg: float  # about ego z, positive = looking left
    pitch_deg: float  # about ego y, positive = tilted down
    hfov_deg: float  # horizontal field of view
    width: int  # [px]
    height: int  # [px]

    @classmethod
    def from_dict(cls, cfg: Any, where: str = "camera") -> "CameraSpec":
        if not isinstance(cfg, dict):
            raise ConfigError(f"{where} must be a mapping with fields {CAMERA_FIELDS}, got {type(cfg).__name__}")
        unknown = sorted(set(cfg) - set(CAMERA_FIELDS))
        if unknown:
            raise ConfigError(f"{where}: unknown field(s) {unknown}; known fields are {CAMERA_FIELDS}")
        missing = [f for f in CAMERA_FIELDS if f not in cfg]
        if missing:
            raise ConfigError(f"{where}: missing field '{missing[0]}' (a camera needs {CAMERA_FIELDS})")
        name = cfg["name"]
        if not isinstance(name, str) or not name:
            raise ConfigError(f"{where}: field 'name' must be a non-empty string, got {name!r}")
        where = f"camera '{name}'"
        position = cfg["position"]
        if (not isinstance(position, (list, tuple)) or len(position) != 3
                or not all(_is_real(p) and math.isfinite(p) for p in position)):
            raise ConfigError(f"{where}: field 'position' must be three finite numbers [x, y, z] (m, ego frame), "
                              f"got {position!r}")
        if position[2] <= 0:
            raise ConfigError(f"{where}: field 'position' z must be above the ground (> 0 m), got {position[2]}")
        yaw = _number(cfg, "yaw_deg", where, -180.0, 180.0, closed=True)
        pitch = _number(cfg, "pitch_deg", where, -89.0, 89.0, closed=True)
        hfov = _number(cfg, "hfov_deg", where, 1.0, 170.0, closed=True)
        width = _integer(cfg, "width", where)
        height = _integer(cfg, "height", where)
        return cls(name, tuple(float(p) for p in position), yaw, pitch, hfov, width, height)

    def to_dict(self) -> dict:
        return {"name": self.name, "position": list(self.position), "yaw_deg": self.yaw_deg,
                "pitch_deg": self.pitch_deg, "hfov_deg": self.hfov_deg, "width": self.width, "height": self.height}

    @property
    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole matrix, square pixels, principal point at the image centre (OpenCV pixel centres)."""
        f = (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)
        return np.array([[f, 0.0, (self.width - 1) / 2.0], [0.0, f, (self.height - 1) / 2.0], [0.0, 0.0, 1.0]])

    @property
    def rotation(self) -> np.ndarray:
        """3x3 rotation taking camera (OpenCV) axes to ego axes: R_z(yaw) R_y(pitch) CV_TO_EGO."""
        yaw, pitch = math.radians(self.yaw_deg), math.radians(self.pitch_deg)
        cz, sz, cy, sy = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
        rz = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
        ry = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
        return rz @ ry @ _CV_TO_EGO


def _is_real(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool)


def _number(cfg: dict, field: str, where: str, lo: float, hi: float, closed: bool) -> float:
    value = cfg[field]
    if not _is_real(value) or not math.isfinite(value):
        raise ConfigError(f"{where}: field '{field}' must be a finite number, got {value!r}")
    if not (lo <= value <= hi):
        raise ConfigError(f"{where}: field '{field}' = {value} is out of range [{lo}, {hi}]")
    return float(value)


def _integer(cfg: dict, field: str, where: str, hi: int = 8192) -> int:
    value = cfg[field]
    if not isinstance(value, Integral) or isinstance(value, bool) or not (1 <= value <= hi):
        raise ConfigError(f"{where}: field '{field}' must be an integer in [1, {hi}] pixels, got {value!r}")
    return int(value)


# ------------------------------------------------------------------------- rig
class CameraRig:
    """Pinhole cameras on the ego, with calibration and a numpy ray caster.

    Per rig (once): per-pixel ray directions in the ego frame, where each ray
    meets the ground (fixed in the ego frame) and which marking dilation suits
    its footprint.  Per frame: ground points -> world -> raster lookups, then
    each box is slab-tested only on the pixels inside its projected bounding
    rectangle, against a depth buffer.
    """

    def __init__(self, cameras: list[CameraSpec], vehicle_height: float = 1.5, near: float = 0.1,
                 marking_antialias: bool = True):
        if not cameras:
            raise ConfigError("rig field 'cameras' must list at least one camera")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"rig field 'cameras': camera names must be unique, got {names}")
        if not _is_real(vehicle_height) or not (0.1 <= vehicle_height <= 10.0):
            raise ConfigError(f"rig field 'vehicle_height' must be a number in [0.1, 10] m, got {vehicle_height!r}")
        if not _is_real(near) or not (0.0 < near <= 5.0):
            raise ConfigError(f"rig field 'near' must be a number in (0, 5] m, got {near!r}")
        if not isinstance(marking_antialias, bool):
            raise ConfigError(f"rig field 'marking_antialias' must be true or false, got {marking_antialias!r}")
        self.cameras = list(cameras)
        self.vehicle_height = float(vehicle_height)
        self.near = float(near)
        self.marking_antialias = bool(marking_antialias)
        self._K = np.stack([c.intrinsics for c in cameras])
        self._R = np.stack([c.rotation for c in cameras])
        self._t = np.array([c.position for c in cameras], dtype=np.float64)
        self._rays = []  # per camera: dict of precomputed arrays
        for cam, K, R, t in zip(cameras, self._K, self._R, self._t):
            v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float64)
            d_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
            d = d_cam @ R.T  # (H, W, 3) ego frame, z_cam = 1 along each ray
            ground = d[..., 2] < -1e-9
            t_ground = np.where(ground, -t[2] / np.where(ground, d[..., 2], -1.0), np.inf)
            flat = np.flatnonzero(ground)
            g_xy = t[:2] + t_ground.reshape(-1)[flat, None] * d.reshape(-1, 3)[flat, :2]
            # footprint across a line on the ground: range per pixel of horizontal image spacing
            rng = t_ground.reshape(-1)[flat] * np.linalg.norm(d.reshape(-1, 3)[flat], axis=1)
            self._rays.append({
                "d": d, "t_ground": t_ground, "ground_flat": flat,
                "ground_x": g_xy[:, 0].astype(np.float32), "ground_y": g_xy[:, 1].astype(np.float32),
                "footprint": rng / K[0, 0],
            })
        self._level_cache: dict[tuple, list] = {}

    # ----------------------------------------------------------- construction
    @classmethod
    def from_config(cls, cfg: dict | list) -> "CameraRig":
        """A rig from a mapping {cameras: [...], vehicle_height, near, marking_antialias} or a camera list."""
        if isinstance(cfg, list):
            cfg = {"cameras": cfg}
        if not isinstance(cfg, dict):
            raise ConfigError(f"a rig config must be a mapping or a list of cameras, got {type(cfg).__name__}")
        unknown = sorted(set(cfg) - set(RIG_FIELDS))
        if unknown:
            raise ConfigError(f"rig config: unknown field(s) {unknown}; known fields are {RIG_FIELDS}")
        if "cameras" not in cfg:
            raise ConfigError("rig config: missing field 'cameras'")
        cameras = cfg["cameras"]
        if not isinstance(cameras, list):
            raise ConfigError(f"rig field 'cameras' must be a list, got {type(cameras).__name__}")
        specs = [CameraSpec.from_dict(c, where=f"cameras[{k}]") for k, c in enumerate(cameras)]
        extra = {k: cfg[k] for k in ("vehicle_height", "near", "marking_antialias") if k in cfg}
        return cls(specs, **extra)

    def to_config(self) -> dict:
        return {"cameras": [c.to_dict() for c in self.cameras], "vehicle_height": self.vehicle_height,
                "near": self.near, "marking_antialias": self.marking_antialias}

    def scaled(self, factor: float) -> "CameraRig":
        """The same rig with every resolution scaled (fields of view kept)."""
        cameras = [CameraSpec(c.name, c.position, c.yaw_deg, c.pitch_deg, c.hfov_deg,
                              max(1, int(round(c.width * factor))), max(1, int(round(c.height * factor))))
                   for c in self.cameras]
        return CameraRig(cameras, self.vehicle_height, self.near, self.marking_antialias)

    # ------------------------------------------------------------ calibration
    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def image_shape(self) -> tuple[int, int, int, int]:
        """(N_cam, 3, H, W) of ``render``; every camera must share H and W for a stacked array."""
        sizes = {(c.height, c.width) for c in self.cameras}
        if len(sizes) != 1:
            raise ValueError(f"cameras have different resolutions {sorted(sizes)}; a stacked image needs one")
        (h, w), = sizes
        return len(self.cameras), 3, h, w

    def intrinsics(self) -> np.ndarray:
        """(N_cam, 3, 3) float32 pinhole matrices (OpenCV, pixel centres at integer coordinates)."""
        return self._K.astype(np.float32)

    def camera_to_ego(self) -> np.ndarray:
        """(N_cam, 4, 4) float32 rigid transforms from camera (x right, y down, z forward) to ego coordinates."""
        out = np.tile(np.eye(4), (len(self.cameras), 1, 1))
        out[:, :3, :3] = self._R
        out[:, :3, 3] = self._t
        return out.astype(np.float32)

    def observation_spaces(self) -> dict:
        """gymnasium spaces of ``images``, ``camera_intrinsics`` and ``camera_to_ego``."""
        from gymnasium import spaces

        n = len(self.cameras)
        return {
            "images": spaces.Box(0, 255, self.image_shape, np.uint8),
            "camera_intrinsics": spaces.Box(-np.inf, np.inf, (n, 3, 3), np.float32),
            "camera_to_ego": spaces.Box(-np.inf, np.inf, (n, 4, 4), np.float32),
        }

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ego-frame points (M, 3) -> pixel coordinates (N_cam, M, 2) float64 as (u column, v row), and a
        visibility mask (N_cam, M) bool.

        Visible: at least ``near`` in front of the camera and inside the image
        (u in [-0.5, W - 0.5), v in [-0.5, H - 0.5)); ``round(u), round(v)`` is then
        the pixel the point is rendered in.  Coordinates of points behind a
        camera are NaN.
        """
        p = np.asarray(points_ego, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points_ego must have shape (M, 3), got {p.shape}")
        # camera coordinates: R^T (p - t)
        cam = np.einsum("nji,nmj->nmi", self._R, p[None] - self._t[:, None, :])
        z = cam[..., 2]
        front = z > self.near
        safe = np.where(front, z, 1.0)
        u = self._K[:, None, 0, 0] * cam[..., 0] / safe + self._K[:, None, 0, 2]
        v = self._K[:, None, 1, 1] * cam[..., 1] / safe + self._K[:, None, 1, 2]
        uv = np.stack([u, v], axis=-1)
        uv[~front] = np.nan
        w = np.array([c.width for c in self.cameras])[:, None]
        h = np.array([c.height for c in self.cameras])[:, None]
        with np.errstate(invalid="ignore"):
            inside = (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)
        return uv, front & inside

    # -------------------------------------------------------------- rendering
    def render(self, road_map, ego_position_world: np.ndarray, ego_heading_world: float, boxes_ego: np.ndarray,
               *, ids: np.ndarray | None = None, return_labels: bool = False):
        """Images (N_cam, 3, H, W) uint8 of the scene seen from the ego.

        ``road_map``: the ``RoadMap`` of the road network; ``ego_position_world``,
        ``ego_heading_world``: the ego pose in highway-env's world frame;
        ``boxes_ego``: agent rows (N, 8) x, y, heading, length, width, vx, vy, valid
        in the ego frame (rows with valid > 0 are drawn).  A box's colour is
        ``VEHICLE_PALETTE[ids[k] % len]`` (``ids`` default: the row index).

        With ``return_labels`` also returns per-pixel ``semantics`` (N_cam, H, W)
        uint8 in the BEV classes (0 background, 1 drivable, 2 lane marking,
        3 vehicle), ``instance`` (N_cam, H, W) int16 (row index of the box
        seen, -1 none) and ``depth`` (N_cam, H, W) float32: the distance along
        the camera's optical axis (z of the OpenCV camera frame) to the surface
        the pixel's centre ray meets, in metres, exact from the ray caster
        (a ray's parameter is its z, the rays are scaled to z_cam = 1);
        ``inf`` where it meets none (sky).
        """
        rows = np.asarray(boxes_ego, dtype=np.float64).reshape(-1, 8) if np.size(boxes_ego) else np.zeros((0, 8))
        row_index = np.flatnonzero(rows[:, 7] > 0)
        boxes = rows[row_index]
        finite = np.isfinite(boxes[:, :5]).all(axis=1) & (boxes[:, 3] > 0) & (boxes[:, 4] > 0)
        row_index, boxes = row_index[finite], boxes[finite]
        if ids is None:
            colour_id = row_index
        else:
            colour_id = np.asarray(ids, dtype=np.int64).reshape(-1)[row_index]
        colours = VEHICLE_PALETTE[colour_id % len(VEHICLE_PALETTE)]
        corners = self._box_corners_3d(boxes)  # (A, 8, 3)
        ego_xy = np.asarray(ego_position_world, dtype=np.float64)
        ego_heading = float(ego_heading_world)

        # the ego -> world map as an affine one, taken from envs.frames (the one place the frames meet),
        # then folded with the raster's origin and resolution: ground pixel -> fractional raster cell
        grid = road_map.grid
        basis, _ = ego_to_world(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), None, ego_xy, ego_heading)
        origin_cell = (basis[0] - (grid.x0, grid.y0)) / grid.resolution
        axis_x = (basis[1] - basis[0]) / grid.resolution  # cells per metre of ego x
        axis_y = (basis[2] - basis[0]) / grid.resolution
        drivable = road_map.drivable.reshape(-1)
        n_rows, n_cols = grid.shape

        images = np.empty(self.image_shape, dtype=np.uint8)  # raises if the cameras' resolutions differ
        semantics, instances, depths = [], [], []
        for c, cam in enumerate(self.cameras):
            rays = self._rays[c]
            h, w = cam.height, cam.width
            gx, gy = rays["ground_x"], rays["ground_y"]
            # float32: 1e-7 relative of a few thousand cells is far below a cell
            fi = gx * np.float32(axis_x[0]) + gy * np.float32(axis_y[0]) + np.float32(origin_cell[0])
            fj = gx * np.float32(axis_x[1]) + gy * np.float32(axis_y[1]) + np.float32(origin_cell[1])
            inside = (fi >= 0) & (fi < n_rows) & (fj >= 0) & (fj < n_cols)
            cell = np.where(inside, fi.astype(np.int64) * n_cols + fj.astype(np.int64), 0)  # fi, fj >= 0: trunc = floor
            ground_cls = np.take(drivable, cell) & inside  # 0 off-road, 1 road
            ground_cls = ground_cls.view(np.uint8)
            for dilation, idx in self._dilation_groups(c, grid.resolution):
                layer = (road_map.marking if dilation == 0 else road_map.dilated_marking(dilation)).reshape(-1)
                marked = np.take(layer, cell[idx]) & inside[idx]
                ground_cls[idx[marked]] = _PIX_MARKING
            pix = np.full(h * w, _PIX_SKY, dtype=np.uint8)
            pix[rays["ground_flat"]] = ground_cls

            instance, shade, depth = self._cast_boxes(c, boxes, corners)
            instance, shade = instance.reshape(-1), shade.reshape(-1)
            hit = np.flatnonzero(instance >= 0)
            rgb = _PIX_RGB[:, pix]  # (3, h*w)
            sem = _PIX_SEMANTICS[pix]
            if len(hit):
                rgb[:, hit] = np.clip(colours[instance[hit]] * shade[hit, None] + 0.5, 0, 255).astype(np.uint8).T
                sem[hit] = VEHICLE
            images[c] = rgb.reshape(3, h, w)
            if return_labels:
                semantics.append(sem.reshape(h, w))
                inst = np.full(h * w, -1, dtype=np.int16)
                inst[hit] = row_index[instance[hit]]
                instances.append(inst.reshape(h, w))
                depths.append(depth.astype(np.float32))
        if return_labels:
            return images, {"semantics": np.stack(semantics), "instance": np.stack(instances),
                            "depth": np.stack(depths)}
        return images

    def _dilation_groups(self, c: int, resolution: float) -> list:
        """Per camera, (marking dilation in cells, indices into its ground pixels), finest level per pixel."""
        key = (c, resolution)
        if key not in self._level_cache:
            footprint = self._rays[c]["footprint"]
            if self.marking_antialias:
                wanted = footprint / 2.0 / resolution  # half a pixel's footprint each side of the line
                levels = np.array(_DILATION_LEVELS)
                level = levels[np.minimum(np.searchsorted(levels, np.round(wanted)), len(levels) - 1)]
            else:
                level = np.zeros(len(footprint), dtype=np.int64)
            self._level_cache[key] = [(int(d), np.flatnonzero(level == d)) for d in np.unique(level)]
        return self._level_cache[key]

    def _box_corners_3d(self, boxes: np.ndarray) -> np.ndarray:
        if not len(boxes):
            return np.zeros((0, 8, 3))
        foot = box_corners(boxes[:, :2], boxes[:, 2], boxes[:, 3], boxes[:, 4])  # (A, 4, 2), as the BEV label
        bottom = np.concatenate([foot, np.zeros((len(boxes), 4, 1))], axis=-1)
        top = np.concatenate([foot, np.full((len(boxes), 4, 1), self.vehicle_height)], axis=-1)
        return np.concatenate([bottom, top], axis=1)

    def _cast_boxes(self, c: int, boxes: np.ndarray, corners: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per pixel of camera c: index (into ``boxes``) of the nearest box hit (-1 none), its face shade, and the
        depth (z_cam) of the surface seen: the nearest box, else the ground, else inf."""
        cam = self.cameras[c]
        rays = self._rays[c]
        h, w = cam.height, cam.width
        instance = np.full((h, w), -1, dtype=np.int64)
        shade = np.zeros((h, w), dtype=np.float32)
        depth = rays["t_ground"].copy()
        if not len(boxes):
            return instance, shade, depth
        K, R, origin = self._K[c], self._R[c], self._t[c]
        pc = (corners - origin) @ R  # (A, 8, 3) camera coordinates
        z = pc[..., 2]
        for a in np.argsort(np.linalg.norm(boxes[:, :2] - origin[:2], axis=1)):  # near first: fewer depth writes
            if (z[a] <= self.near).all():
                continue
            if (z[a] <= self.near).any():  # straddles the camera plane: test the whole image
                r0, r1, q0, q1 = 0, h, 0, w
            else:
                u = K[0, 0] * pc[a, :, 0] / z[a] + K[0, 2]
                v = K[1, 1] * pc[a, :, 1] / z[a] + K[1, 2]
                q0, q1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, w)
                r0, r1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, h)
                if q0 >= q1 or r0 >= r1:
                    continue
            self._slab(boxes[a], a, origin, rays["d"][r0:r1, q0:q1], depth[r0:r1, q0:q1],
                       instance[r0:r1, q0:q1], shade[r0:r1, q0:q1])
        return instance, shade, depth

    def _slab(self, box: np.ndarray, a: int, origin: np.ndarray, d: np.ndarray, depth: np.ndarray,
              instance: np.ndarray, shade: np.ndarray) -> None:
        """Ray/box intersection in the box frame; writes nearer hits into the (view) buffers."""
        x, y, heading, length, width = box[:5]
        c, s = math.cos(heading), math.sin(heading)
        ox, oy, oz = origin[0] - x, origin[1] - y, origin[2]
        o_b = np.array([c * ox + s * oy, -s * ox + c * oy, oz])
        dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
        d_b = np.stack([c * dx + s * dy, -s * dx + c * dy, dz], axis=0)  # (3, h, w)
        d_b = np.where(np.abs(d_b) < 1e-12, 1e-12, d_b)
        inv = 1.0 / d_b
        lo = np.array([-length / 2, -width / 2, 0.0])[:, None, None]
        hi = np.array([length / 2, width / 2, self.vehicle_height])[:, None, None]
        t1 = (lo - o_b[:, None, None]) * inv
        t2 = (hi - o_b[:, None, None]) * inv
        t_near = np.minimum(t1, t2)
        t_far = np.maximum(t1, t2)
        axis = np.argmax(t_near, axis=0)
        t_min = np.take_along_axis(t_near, axis[None], axis=0)[0]
        t_max = t_far.min(axis=0)
        hit = (t_max >= t_min) & (t_min > self.near) & (t_min < depth)
        if not hit.any():
            return
        # entry face normal in the box frame: -sign(d) along the entry axis; then in the ego frame
        sign = -np.sign(np.take_along_axis(d_b, axis[None], axis=0)[0])
        box_axes = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # rows: box x, y, z in ego
        face_light = box_axes @ LIGHT_EGO  # n . l for the + face of each axis
        lambert = np.maximum(sign * face_light[axis], 0.0)
        depth[hit] = t_min[hit]
        instance[hit] = a
        shade[hit] = (AMBIENT + (1.0 - AMBIENT) * lambert[hit]).astype(np.float32)


def load_rig(name: str | dict | list = "tiny") -> CameraRig:
    """``configs/env/cameras/<name>.yaml`` (or a path to a YAML file, or an inline config) as a rig."""
    if isinstance(name, (dict, list)):
        return CameraRig.from_config(name)
    return CameraRig.from_config(load_yaml(name, "env/cameras"))
