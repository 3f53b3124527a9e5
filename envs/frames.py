"""The one place where highway-env's world frame meets the ego frame.

highway-env's world frame is a screen frame: x along the road, y pointing to the
*right* of travel, headings growing clockwise as seen from above.  Everything the
planner sees or outputs lives in the ego frame of docs/design.md section 3 (nuPlan /
ISO 8855): x forward, y left, heading counter-clockwise.  The simulator, the
tracker and the PDM scorer stay in the world frame; conversion happens here only.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def world_to_ego(
    xy: np.ndarray, heading: np.ndarray | None, ego_xy: np.ndarray, ego_heading: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """World positions (..., 2) and headings (...) -> ego-frame positions and headings."""
    d = np.asarray(xy, dtype=np.float64) - np.asarray(ego_xy, dtype=np.float64)
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    forward = c * d[..., 0] + s * d[..., 1]
    # world lateral (-s, c) points to the right of travel, so left is its negative
    left = s * d[..., 0] - c * d[..., 1]
    out = np.stack([forward, left], axis=-1)
    if heading is None:
        return out, None
    return out, wrap_angle(-(np.asarray(heading) - ego_heading))


def ego_to_world(
    xy: np.ndarray, heading: np.ndarray | None, ego_xy: np.ndarray, ego_heading: float
) -> tuple[np.ndarray, np.ndarray | None]:
    """Inverse of :func:`world_to_ego`."""
    xy = np.asarray(xy, dtype=np.float64)
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    forward, left = xy[..., 0], xy[..., 1]
    wx = c * forward + s * left
    wy = s * forward - c * left
    out = np.stack([wx, wy], axis=-1) + np.asarray(ego_xy, dtype=np.float64)
    if heading is None:
        return out, None
    return out, wrap_angle(ego_heading - np.asarray(heading))


def vector_world_to_ego(v: np.ndarray, ego_heading: float) -> np.ndarray:
    """Rotate world-frame vectors (..., 2), e.g. velocities, into the ego frame."""
    c, s = np.cos(ego_heading), np.sin(ego_heading)
    v = np.asarray(v, dtype=np.float64)
    return np.stack([c * v[..., 0] + s * v[..., 1], s * v[..., 0] - c * v[..., 1]], axis=-1)


def box_corners(xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Corners (..., 4, 2) of oriented boxes, ordered front-left, front-right, rear-right, rear-left.

    "Left" here is in the frame the boxes are given in; only the order around the
    box matters to callers (front edge = corners 0 and 1).
    """
    xy = np.asarray(xy, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    half_l = np.asarray(length, dtype=np.float64)[..., None] / 2 * np.array([1, 1, -1, -1])
    half_w = np.asarray(width, dtype=np.float64)[..., None] / 2 * np.array([-1, 1, 1, -1])
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    x = xy[..., None, 0] + c * half_l - s * half_w
    y = xy[..., None, 1] + s * half_l + c * half_w
    return np.stack([x, y], axis=-1)


def boxes_intersect(corners_a: np.ndarray, corners_b: np.ndarray) -> np.ndarray:
    """Separating-axis test for convex quadrilaterals, broadcast over leading dims.

    corners_a, corners_b: (..., 4, 2). Returns a bool array (...).
    """
    a = np.asarray(corners_a)
    b = np.asarray(corners_b)
    a, b = np.broadcast_arrays(a, b)
    overlap = np.ones(a.shape[:-2], dtype=bool)
    for poly in (a, b):
        for i in range(2):  # a rectangle has two distinct edge normals
            edge = poly[..., i + 1, :] - poly[..., i, :]
            axis = np.stack([-edge[..., 1], edge[..., 0]], axis=-1)[..., None, :]
            proj_a = np.sum(a * axis, axis=-1)
            proj_b = np.sum(b * axis, axis=-1)
            separated = (proj_a.max(-1) < proj_b.min(-1)) | (proj_b.max(-1) < proj_a.min(-1))
            overlap &= ~separated
    return overlap
