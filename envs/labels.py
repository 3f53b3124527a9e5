"""Labels and the privileged agent table: ego-frame boxes of the other objects, and the BEV semantics under the ego.

``TrajectoryDrivingEnv`` calls these with its current state: the ``agents`` rows of its observation, and the
``bev_semantics`` and ``agent_boxes`` it puts in ``info`` (``label_shapes``), beside the cameras' ``depth``, which
the ray caster gives with the images; with ``expert_plan_label``, PDM-Closed's plan from the state and whether
the env would take it as a plan (``expert_plan_valid``).  A box row is
``AGENT_FIELDS``: ego-frame centre, heading, length, width, velocity and a valid flag (0 for padding).
"""

from __future__ import annotations

import numpy as np

from envs.frames import box_corners, ego_to_world, vector_world_to_ego, world_to_ego
from envs.road_map import RoadMap
from envs.tracker import PLAN_STEPS

AGENT_FIELDS = ("x", "y", "heading", "length", "width", "vx", "vy", "valid")
BEV_CLASSES = ("background", "drivable", "lane_marking", "vehicle")
# the per-camera depth label (envs.sensors.CameraRig.render): metres along the optical axis, inf for the sky; half
# precision halves what a demonstration frame stores (0.05 % relative error, 0.03 m at 60 m)
DEPTH_DTYPE = np.float16


def object_rows(ego, objects: list, reach: float, region: tuple[float, float, float, float] | None = None
                ) -> tuple[np.ndarray, list]:
    """Ego-frame rows (N, 8) of the ``objects`` within ``reach`` of the ``ego`` (and an ego-frame x/y region),
    nearest first, and those objects in the same order."""
    if not objects:
        return np.zeros((0, len(AGENT_FIELDS)), dtype=np.float32), []
    xy, heading = world_to_ego(np.array([o.position for o in objects]), np.array([o.heading for o in objects]),
                               ego.position, ego.heading)
    velocity = vector_world_to_ego(np.array([o.velocity for o in objects]), ego.heading)
    distance = np.linalg.norm(xy, axis=1)
    keep = distance < reach
    if region is not None:
        x_min, x_max, y_min, y_max = region
        keep &= (xy[:, 0] >= x_min) & (xy[:, 0] < x_max) & (xy[:, 1] >= y_min) & (xy[:, 1] < y_max)
    order = [k for k in np.argsort(distance) if keep[k]]
    rows = np.array(
        [[xy[k, 0], xy[k, 1], heading[k], objects[k].LENGTH, objects[k].WIDTH, *velocity[k], 1.0] for k in order],
        dtype=np.float32,
    ).reshape(-1, len(AGENT_FIELDS))
    return rows, [objects[k] for k in order]


def agent_table(rows: np.ndarray, agents_max: int) -> np.ndarray:
    """The first (nearest) ``agents_max`` rows, zero-padded (valid = 0)."""
    table = np.zeros((agents_max, len(AGENT_FIELDS)), dtype=np.float32)
    table[: len(rows)] = rows[: len(table)]
    return table


def bev_region(bev: dict) -> tuple[float, float, float, float]:
    """The ego-frame x/y extent of the BEV label (x_min, x_max, y_min, y_max) of a config's ``bev`` section."""
    return bev["x_min"], bev["x_max"], bev["y_min"], bev["y_max"]


def bev_grid(bev: dict) -> np.ndarray:
    """Ego-frame centres (H, W, 2) of the BEV label cells."""
    res = bev["resolution"]
    xs = np.arange(bev["x_min"], bev["x_max"], res) + res / 2
    ys = np.arange(bev["y_min"], bev["y_max"], res) + res / 2
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)


def bev_semantics(road_map: RoadMap, ego, bev: dict, agent_boxes: np.ndarray) -> np.ndarray:
    """(H, W) uint8 around the ``ego``: 0 background, 1 drivable, 2 lane marking, 3 vehicle (the valid rows of
    ``agent_boxes``, ego frame)."""
    cells = bev_grid(bev)
    world, _ = ego_to_world(cells, None, ego.position, ego.heading)
    # a cell is a marking if one passes within half a cell of its centre: markings are thinner than a cell
    dilation = max(int(round(bev["resolution"] / 2 / road_map.grid.resolution)), 0)
    labels = np.where(road_map.is_drivable(world), 1, 0).astype(np.uint8)
    labels[road_map.marking_at(world, dilation)] = 2
    rows = agent_boxes[agent_boxes[:, 7] > 0]
    if len(rows):
        corners = box_corners(rows[:, :2], rows[:, 2], rows[:, 3], rows[:, 4])  # (A, 4, 2) ego frame
        inside = _points_in_boxes(cells.reshape(-1, 2), corners).any(axis=0)
        labels.reshape(-1)[inside] = 3
    return labels


def label_shapes(config: dict, image_shape: tuple[int, int, int, int] | None = None
                 ) -> dict[str, tuple[tuple[int, ...], type]]:
    """Shape and dtype of each label an env with this config puts in ``info`` (empty when labels are off);
    ``image_shape`` (N_cam, 3, H, W): the camera rig's, for the ``depth`` label (None: no cameras, no depth)."""
    shapes = ({"expert_plan": ((PLAN_STEPS, 3), np.float32), "expert_plan_valid": ((), np.bool_)}
              if config["expert_plan_label"] else {})
    if not config["compute_labels"]:
        return shapes
    bev = config["bev"]
    size = (
        int(round((bev["x_max"] - bev["x_min"]) / bev["resolution"])),
        int(round((bev["y_max"] - bev["y_min"]) / bev["resolution"])),
    )
    shapes |= {
        "bev_semantics": (size, np.uint8),
        "agent_boxes": ((config["agents_max"], len(AGENT_FIELDS)), np.float32),
    }
    if image_shape is not None:
        cameras, _, height, width = image_shape
        shapes["depth"] = ((cameras, height, width), DEPTH_DTYPE)
    return shapes


def _points_in_boxes(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """(A, N) whether each point lies inside each box given by its 4 ordered corners."""
    origin = corners[:, 3]  # the corner whose edges to corners 0 and 2 span the box
    u = corners[:, 0] - origin
    v = corners[:, 2] - origin
    d = points[None, :, :] - origin[:, None, :]
    pu = np.einsum("anK,aK->an", d, u) / np.sum(u * u, axis=1)[:, None]
    pv = np.einsum("anK,aK->an", d, v) / np.sum(v * v, axis=1)[:, None]
    return (pu >= 0) & (pu <= 1) & (pv >= 0) & (pv <= 1)
