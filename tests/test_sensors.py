"""The synthetic camera rig (envs.sensors): calibration, projection, and that what is rendered
lies where the exported calibration says.

Test scenes: highway-env's straight 2-lane road (400 m), ego at world (100, 0) heading 0, i.e. on
the centre of lane 0.  highway-env's world y grows to the RIGHT of travel, so in the ego frame
(y left) the road's lines are: continuous edge at ego y = +2 (world y = -2), striped lane divider
at ego y = -2 (world y = 2, stripes where world x mod 4.33 < 3), continuous edge at ego y = -6.
Boxes are placed by hand as agent rows (x, y, heading, length, width, vx, vy, valid).
"""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.road import RoadNetwork

import envs  # noqa: F401  (registers the scenarios)
from envs.road_map import RoadMap
from envs.sensors import (
    AMBIENT,
    DRIVABLE,
    LANE_MARKING,
    LIGHT_EGO,
    MARKING,
    OFF_ROAD,
    ROAD,
    SKY,
    VEHICLE,
    VEHICLE_PALETTE,
    CameraRig,
    load_rig,
)

EGO_XY = np.array([100.0, 0.0])
EGO_HEADING = 0.0
FRONT_LEFT, FRONT, FRONT_RIGHT = 0, 1, 2


def camera(name, yaw, width=320, height=180, pitch=0.0, hfov=70.0, position=(0.5, 0.0, 1.6)):
    return {"name": name, "position": list(position), "yaw_deg": yaw, "pitch_deg": pitch, "hfov_deg": hfov,
            "width": width, "height": height}


RIG_CONFIG = {"vehicle_height": 1.5, "cameras": [camera("front_left", 55.0), camera("front", 0.0),
                                                  camera("front_right", -55.0)]}


@pytest.fixture(scope="module")
def road():
    return RoadMap(RoadNetwork.straight_road_network(lanes=2, length=400))


@pytest.fixture(scope="module")
def rig():
    return CameraRig.from_config(RIG_CONFIG)


def rows(*boxes):
    """Agent rows from (x, y, heading, length, width) tuples."""
    out = np.zeros((len(boxes), 8), dtype=np.float32)
    for k, (x, y, heading, length, width) in enumerate(boxes):
        out[k] = [x, y, heading, length, width, 0.0, 0.0, 1.0]
    return out


def pixel(uv):
    """Pixel (row, column) that a projected point (u, v) falls in (OpenCV: pixel centres at integers)."""
    q, r = np.floor(np.asarray(uv) + 0.5).astype(int)
    return r, q


def rgb_at(images, cam, uv):
    r, q = pixel(uv)
    return images[cam, :, r, q]


def shaded(colour_index, normal_ego):
    """The rendered colour of a box face with this ego-frame normal."""
    lambert = max(float(np.dot(normal_ego, LIGHT_EGO)), 0.0)
    return np.clip(VEHICLE_PALETTE[colour_index] * (AMBIENT + (1 - AMBIENT) * lambert) + 0.5, 0, 255).astype(np.uint8)


def box_corners_3d(x, y, heading, length, width, height=1.5):
    c, s = np.cos(heading), np.sin(heading)
    pts = []
    for dl in (-length / 2, length / 2):
        for dw in (-width / 2, width / 2):
            for z in (0.0, height):
                pts.append([x + c * dl - s * dw, y + s * dl + c * dw, z])
    return np.array(pts)


# ----------------------------------------------------------------- calibration
def test_calibration_shapes_dtypes_and_rigid_transforms(rig):
    K = rig.intrinsics()
    T = rig.camera_to_ego()
    assert K.shape == (3, 3, 3) and K.dtype == np.float32
    assert T.shape == (3, 4, 4) and T.dtype == np.float32
    f = 160.0 / np.tan(np.radians(35.0))
    np.testing.assert_allclose(K[FRONT], [[f, 0, 159.5], [0, f, 89.5], [0, 0, 1]], rtol=1e-6)
    R = T[:, :3, :3].astype(np.float64)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.tile(np.eye(3), (3, 1, 1)), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
    np.testing.assert_array_equal(T[:, 3], np.tile([0, 0, 0, 1], (3, 1)))
    np.testing.assert_allclose(T[:, :3, 3], np.tile([0.5, 0.0, 1.6], (3, 1)), atol=1e-6)
    # OpenCV axes in the ego frame: front camera z forward = ego +x, x right = ego -y, y down = ego -z
    np.testing.assert_allclose(R[FRONT], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-6)
    # front-left looks 55 deg to the left (CCW), front-right 55 deg to the right
    np.testing.assert_allclose(R[FRONT_LEFT][:, 2], [np.cos(np.radians(55)), np.sin(np.radians(55)), 0], atol=1e-6)
    np.testing.assert_allclose(R[FRONT_RIGHT][:, 2], [np.cos(np.radians(55)), -np.sin(np.radians(55)), 0], atol=1e-6)
    # a camera-frame point maps to the ego frame through T, and project() inverts that
    p_cam = np.array([1.0, -0.5, 10.0, 1.0])
    p_ego = T[FRONT].astype(np.float64) @ p_cam
    uv, visible = rig.project(p_ego[None, :3])
    np.testing.assert_allclose(uv[FRONT, 0], K[FRONT, :2, :2] @ (p_cam[:2] / p_cam[2]) + K[FRONT, :2, 2], atol=1e-3)
    assert visible[FRONT, 0]


def test_project_marks_points_behind_and_outside_invisible(rig):
    points = np.array([[-10.0, 0.0, 1.0],  # behind every camera
                       [50.0, 0.0, 1.6],  # straight ahead at camera height: the front principal point
                       [0.5, 0.0, 30.0]])  # straight above: outside every image
    uv, visible = rig.project(points)
    assert uv.shape == (3, 3, 2) and visible.shape == (3, 3)
    assert not visible[:, 0].any() and np.isnan(uv[:, 0]).all()
    assert visible[FRONT, 1] and not visible[FRONT_LEFT, 1] and not visible[FRONT_RIGHT, 1]
    np.testing.assert_allclose(uv[FRONT, 1], [159.5, 89.5], atol=1e-6)
    assert not visible[:, 2].any()


@pytest.mark.parametrize(
    "change, field",
    [
        (lambda c: c["cameras"][1].pop("hfov_deg"), "hfov_deg"),
        (lambda c: c["cameras"][0].pop("position"), "position"),
        (lambda c: c["cameras"][1].update(width=0), "width"),
        (lambda c: c["cameras"][2].update(height=-4), "height"),
        (lambda c: c["cameras"][2].update(height=72.5), "height"),
        (lambda c: c["cameras"][1].update(hfov_deg=0.0), "hfov_deg"),
        (lambda c: c["cameras"][1].update(hfov_deg=190.0), "hfov_deg"),
        (lambda c: c["cameras"][1].update(pitch_deg=95.0), "pitch_deg"),
        (lambda c: c["cameras"][1].update(position=[0.5, 0.0, -1.0]), "position"),
        (lambda c: c["cameras"][1].update(yaw_deg="left"), "yaw_deg"),
        (lambda c: c["cameras"][1].update(roll_deg=3.0), "roll_deg"),
        (lambda c: c["cameras"][1].update(name="front_left"), "cameras"),
        (lambda c: c.update(vehicle_height=0.0), "vehicle_height"),
        (lambda c: c.pop("cameras"), "cameras"),
        (lambda c: c.update(marking_antialias="yes"), "marking_antialias"),
        (lambda c: c.update(fov=70), "fov"),
    ],
)
def test_bad_rig_config_raises_value_error_naming_the_field(change, field):
    cfg = copy.deepcopy(RIG_CONFIG)
    change(cfg)
    with pytest.raises(ValueError, match=field):
        CameraRig.from_config(cfg)


def test_shipped_rigs_load():
    tiny, paper = load_rig("tiny"), load_rig("paper")
    assert tiny.names == paper.names == ["front_left", "front", "front_right"]
    assert paper.image_shape == (3, 3, 432, 768)
    n, c, h, w = tiny.image_shape
    assert (n, c) == (3, 3) and h * w <= 160 * 90
    assert [cam.yaw_deg for cam in paper.cameras] == [55.0, 0.0, -55.0]
    # the tiny rig is the paper rig at a lower resolution: same fields of view, same mounting
    np.testing.assert_allclose(tiny.camera_to_ego(), paper.camera_to_ego())
    assert [cam.hfov_deg for cam in tiny.cameras] == [cam.hfov_deg for cam in paper.cameras]
    # a list of cameras is a rig too
    assert CameraRig.from_config(RIG_CONFIG["cameras"]).image_shape == (3, 3, 180, 320)


# ------------------------------------------------------------------- rendering
def test_depth_label_is_the_analytic_depth_of_the_car_the_ground_and_the_sky(road, rig):
    """A level camera's optical axis is ego x: a car's rear face at x = 17.5 m (centre 20 m, length 5 m) lies at
    depth 17.5 - 0.5 (the camera's x) for every pixel that sees it, the ground seen in row r at
    1.6 * f_y / (r - c_y), and the sky rows at infinity."""
    box = (20.0, 0.0, 0.0, 5.0, 2.0)
    _, labels = rig.render(road, EGO_XY, EGO_HEADING, rows(box), return_labels=True)
    depth, instance = labels["depth"], labels["instance"]
    assert depth.shape == (3, 180, 320) and depth.dtype == np.float32
    K = rig.intrinsics()[FRONT]
    car = instance[FRONT] == 0
    rear_face = car & (labels["semantics"][FRONT] == VEHICLE)
    np.testing.assert_allclose(depth[FRONT][rear_face], 17.5 - 0.5, rtol=1e-6)
    ground_rows = np.arange(180)[:, None] > K[1, 2]
    ground = ground_rows & ~car
    expected = np.broadcast_to(1.6 * K[1, 1] / (np.arange(180)[:, None] - K[1, 2]), (180, 320))
    np.testing.assert_allclose(depth[FRONT][ground], expected[ground], rtol=1e-6)  # float32
    assert np.isinf(depth[FRONT][np.arange(180) < K[1, 2]]).all()  # above the horizon: the sky
    # a side camera's depth is along its own axis: the ground at the bottom row of the 55 deg camera as well
    side = depth[FRONT_LEFT][179]
    np.testing.assert_allclose(side, 1.6 * K[1, 1] / (179 - K[1, 2]), rtol=1e-6)


def test_car_ahead_is_centred_where_the_calibration_predicts(road, rig):
    box = (20.0, 0.0, 0.0, 5.0, 2.0)
    images, labels = rig.render(road, EGO_XY, EGO_HEADING, rows(box), return_labels=True)
    assert images.shape == (3, 3, 180, 320) and images.dtype == np.uint8
    uv, visible = rig.project(np.array([[20.0, 0.0, 0.75]]))
    assert visible[FRONT, 0]
    u, v = uv[FRONT, 0]
    assert abs(u - 159.5) < 1e-6  # straight ahead: the principal column
    # the pixel the centre projects to shows the car's rear face (normal -x towards the ego)
    np.testing.assert_array_equal(rgb_at(images, FRONT, (u, v)), shaded(0, [-1, 0, 0]))
    r, q = pixel((u, v))
    assert labels["instance"][FRONT, r, q] == 0 and labels["semantics"][FRONT, r, q] == VEHICLE
    # the rendered extent of the car is where its projected corners say, centred on the predicted column
    rr, qq = np.nonzero(labels["instance"][FRONT] == 0)
    assert abs((qq.min() + qq.max()) / 2 - u) <= 2
    corners_uv, corners_visible = rig.project(box_corners_3d(*box))
    assert corners_visible[FRONT].all()
    cu, cv = corners_uv[FRONT, :, 0], corners_uv[FRONT, :, 1]
    assert abs(qq.min() - cu.min()) <= 1 and abs(qq.max() - cu.max()) <= 1
    assert abs(rr.min() - cv.min()) <= 1 and abs(rr.max() - cv.max()) <= 1
    # every pixel of the car is its rear face's shade (its roof, 0.1 m below the camera, is under a pixel high)
    seen = {tuple(c) for c in images[FRONT].transpose(1, 2, 0)[labels["instance"][FRONT] == 0]}
    assert seen <= {tuple(shaded(0, [-1, 0, 0])), tuple(shaded(0, [0, 0, 1]))}
    # not in the side cameras: their centres are not the car, and the car is nowhere in them
    for cam in (FRONT_LEFT, FRONT_RIGHT):
        assert not (labels["instance"][cam] == 0).any()
        assert not np.array_equal(images[cam, :, 90, 160], shaded(0, [-1, 0, 0]))
    assert not visible[FRONT_LEFT, 0] and not visible[FRONT_RIGHT, 0]


def test_box_faces_are_shaded_by_their_normal(road, rig):
    """A car 8 m ahead turned 30 deg to the left: rear, left side (facing the ego) and roof, each its own shade."""
    heading = np.radians(30.0)
    images, labels = rig.render(road, EGO_XY, EGO_HEADING, rows((8.0, 0.0, heading, 5.0, 2.0)), return_labels=True)
    c, s = np.cos(heading), np.sin(heading)
    faces = {"rear": [-c, -s, 0.0], "left": [-s, c, 0.0], "top": [0.0, 0.0, 1.0]}
    seen = {tuple(v) for v in images[FRONT].transpose(1, 2, 0)[labels["instance"][FRONT] == 0]}
    assert seen == {tuple(shaded(0, n)) for n in faces.values()}
    # the top face is the lightest; the faces differ from each other and from the road
    brightness = {name: shaded(0, n).astype(int).sum() for name, n in faces.items()}
    assert brightness["top"] > max(brightness["rear"], brightness["left"]) and brightness["rear"] != brightness["left"]
    # the face a point lies on shows that face's shade: the middle of the rear face, the middle of the roof
    uv, visible = rig.project(np.array([[8.0 - 2.5 * c, -2.5 * s, 0.75], [8.0 + 1.5 * c, 1.5 * s, 1.5]]))
    np.testing.assert_array_equal(rgb_at(images, FRONT, uv[FRONT, 0]), shaded(0, faces["rear"]))
    np.testing.assert_array_equal(rgb_at(images, FRONT, uv[FRONT, 1]), shaded(0, faces["top"]))


def test_car_alongside_straddling_the_camera_plane(road, rig):
    """A car in the left lane level with the ego (partly behind every camera's image plane) shows its side."""
    box = (0.5, 4.0, 0.0, 5.0, 2.0)
    images, labels = rig.render(road, EGO_XY, EGO_HEADING, rows(box), return_labels=True)
    side_points = np.array([[1.5, 3.0, 0.75], [2.5, 3.0, 0.75]])  # on its right face, facing the ego
    uv, visible = rig.project(side_points)
    assert visible[FRONT_LEFT].all() and not visible[FRONT].any()
    for k in range(2):
        np.testing.assert_array_equal(rgb_at(images, FRONT_LEFT, uv[FRONT_LEFT, k]), shaded(0, [0, -1, 0]))
    assert (labels["instance"][FRONT_LEFT] == 0).mean() > 0.1
    assert not (labels["instance"][FRONT_RIGHT] == 0).any()


def test_nearer_car_occludes_farther_car(road, rig):
    far = (30.0, 1.8, 0.0, 5.0, 2.0)
    near = (15.0, 0.0, 0.0, 5.0, 2.0)
    target = np.array([[30.0, 1.8, 0.75]])  # the far car's centre: behind the near car as seen from the camera
    uv, visible = rig.project(target)
    assert visible[FRONT, 0]
    alone = rig.render(road, EGO_XY, EGO_HEADING, rows(far))
    np.testing.assert_array_equal(rgb_at(alone, FRONT, uv[FRONT, 0]), shaded(0, [-1, 0, 0]))
    # far car listed first: occlusion is by depth, not by drawing order
    both, labels = rig.render(road, EGO_XY, EGO_HEADING, rows(far, near), return_labels=True)
    np.testing.assert_array_equal(rgb_at(both, FRONT, uv[FRONT, 0]), shaded(1, [-1, 0, 0]))
    r, q = pixel(uv[FRONT, 0])
    assert labels["instance"][FRONT, r, q] == 1
    # the far car still shows where the near one does not cover it (its left part and its roof)
    assert (labels["instance"][FRONT] == 0).sum() > 20
    # the two cars, and their faces, have distinct colours
    assert not np.array_equal(shaded(0, [-1, 0, 0]), shaded(1, [-1, 0, 0]))


def unproject_to_ground(rig, cam, r, q):
    """Ego-frame ground points (z = 0) seen by pixels (r, q), from the exported calibration only."""
    K = rig.intrinsics()[cam].astype(np.float64)
    T = rig.camera_to_ego()[cam].astype(np.float64)
    d_cam = np.stack([(q - K[0, 2]) / K[0, 0], (r - K[1, 2]) / K[1, 1], np.ones_like(q, dtype=np.float64)], axis=-1)
    d = d_cam @ T[:3, :3].T
    t = -T[2, 3] / d[..., 2]
    return T[:3, 3] + t[..., None] * d


def near_marking(images, cam, uv):
    """Whether a marking-coloured pixel lies within one pixel of a projected point."""
    r, q = pixel(uv)
    patch = images[cam, :, max(r - 1, 0):r + 2, max(q - 1, 0):q + 2]
    return bool((patch == MARKING[:, None, None]).all(axis=0).any())


def test_lane_markings_appear_where_their_ground_lines_project(road, rig):
    images, labels = rig.render(road, EGO_XY, EGO_HEADING, np.zeros((0, 8)), return_labels=True)
    x = np.arange(4.0, 40.0, 0.5)
    f = rig.intrinsics()[FRONT, 0, 0]
    checked = {"edge": 0, "edge_exact": 0, "stripe": 0, "gap": 0}
    # continuous edge lines, ego y = +2 (left) and -6 (right): every projected point of the line centre
    # has paint within a pixel; up to 15 m away (line >= 4 px wide) the very pixel is paint
    for y in (2.0, -6.0):
        uv, visible = rig.project(np.stack([x, np.full_like(x, y), np.zeros_like(x)], axis=1))
        for cam in range(3):
            for k in np.flatnonzero(visible[cam]):
                assert near_marking(images, cam, uv[cam, k]), (cam, x[k], y)
                checked["edge"] += 1
                if np.hypot(x[k], y) < 15:
                    np.testing.assert_array_equal(rgb_at(images, cam, uv[cam, k]), MARKING, err_msg=f"{cam} {x[k]}")
                    checked["edge_exact"] += 1
    # striped divider at ego y = -2: paint where world x mod 4.33 is in the first 3 m, road in the gaps
    x = np.arange(4.0, 15.0, 0.1)
    phase = (EGO_XY[0] + x) % 4.33
    stripe = (phase > 0.6) & (phase < 2.4)
    gap = (phase > 3.4) & (phase < 3.95) & (x < 12)
    uv, visible = rig.project(np.stack([x, np.full_like(x, -2.0), np.zeros_like(x)], axis=1))
    for cam in range(3):
        for k in np.flatnonzero(visible[cam] & stripe):
            np.testing.assert_array_equal(rgb_at(images, cam, uv[cam, k]), MARKING, err_msg=f"{cam} x={x[k]}")
            checked["stripe"] += 1
        for k in np.flatnonzero(visible[cam] & gap):
            np.testing.assert_array_equal(rgb_at(images, cam, uv[cam, k]), ROAD, err_msg=f"{cam} x={x[k]}")
            checked["gap"] += 1
    assert checked["edge"] > 60 and checked["edge_exact"] > 5 and checked["stripe"] > 20 and checked["gap"] > 5, checked
    # and the converse: every painted pixel up to 40 m sees the ground next to one of the three lines
    # (0.15 m half line + 0.2 m raster cell + the half-pixel widening of far lines)
    for cam in range(3):
        r, q = np.nonzero(labels["semantics"][cam] == LANE_MARKING)
        assert (images[cam, :, r, q] == MARKING).all()
        ground = unproject_to_ground(rig, cam, r.astype(np.float64), q.astype(np.float64))
        distance = np.linalg.norm(ground[:, :2] - rig.camera_to_ego()[cam, :2, 3], axis=1)
        close = distance < 40
        assert close.sum() > 100
        offset = np.min(np.abs(ground[close, 1:2] - np.array([2.0, -2.0, -6.0])[None]), axis=1)
        assert (offset <= 0.5 + distance[close] / f / 2).all(), offset.max()


def test_road_and_off_road_points_project_onto_their_colours(road, rig):
    images, labels = rig.render(road, EGO_XY, EGO_HEADING, np.zeros((0, 8)), return_labels=True)
    on_road = np.array([[8.0, 0.0, 0.0], [15.0, -4.0, 0.0], [6.0, -4.5, 0.0], [25.0, 1.0, 0.0], [4.0, -3.0, 0.0]])
    off_road = np.array([[10.0, 10.0, 0.0], [12.0, -14.0, 0.0], [5.0, 6.0, 0.0], [30.0, -20.0, 0.0]])
    for points, colour, cls in ((on_road, ROAD, DRIVABLE), (off_road, OFF_ROAD, 0)):
        uv, visible = rig.project(points)
        assert visible.any(axis=0).all()  # every point is seen by some camera
        for cam, k in zip(*np.nonzero(visible)):
            np.testing.assert_array_equal(rgb_at(images, cam, uv[cam, k]), colour, err_msg=f"{cam} {points[k]}")
            r, q = pixel(uv[cam, k])
            assert labels["semantics"][cam, r, q] == cls
    # the upper half is sky (level cameras: the horizon is the principal row)
    assert (images[:, :, :89, :] == SKY[None, :, None, None]).all()
    assert not (images[:, :, 91:, :] == SKY[None, :, None, None]).all(axis=1).any()


def test_yaw_and_pitch_move_the_image_the_right_way(road):
    box = rows((20.0, 0.0, 0.0, 5.0, 2.0))
    centre = np.array([[20.0, 0.0, 0.75]])
    columns = {}
    for yaw in (0.0, 10.0):
        rig = CameraRig.from_config([camera("front", yaw)])
        _, labels = rig.render(road, EGO_XY, EGO_HEADING, box, return_labels=True)
        _, qq = np.nonzero(labels["instance"][0] == 0)
        columns[yaw] = (qq.min() + qq.max()) / 2
        uv, visible = rig.project(centre)
        assert visible[0, 0] and abs(columns[yaw] - uv[0, 0, 0]) <= 2
    f = 160.0 / np.tan(np.radians(35.0))
    # yawing the camera left moves the car ahead to the right, by about f tan(10 deg)
    assert columns[10.0] - columns[0.0] == pytest.approx(f * np.tan(np.radians(10.0)), abs=2)
    # pitching down moves the horizon up by f tan(pitch)
    rig = CameraRig.from_config([camera("front", 0.0, pitch=5.0)])
    image = rig.render(road, EGO_XY, EGO_HEADING, np.zeros((0, 8)))[0]
    sky_rows = np.flatnonzero((image == SKY[:, None, None]).all(axis=(0, 2)))
    horizon = 89.5 - f * np.tan(np.radians(5.0))
    assert abs(sky_rows.max() + 0.5 - horizon) <= 1


def test_rotated_ego_and_box_keep_world_geometry(road, rig):
    """The same world scene seen from an ego turned by 90 deg: ground and boxes stay put in the world."""
    heading = np.pi / 2  # world: facing +y, i.e. to the right of the road's travel direction
    ego = np.array([100.0, 0.0])
    images, labels = rig.render(road, ego, heading, rows((20.0, 0.0, 0.3, 5.0, 2.0)), return_labels=True)
    # ahead (world +y) from world y = 0: road up to the edge line at world y = 6, off-road beyond
    uv, visible = rig.project(np.array([[5.0, 0.0, 0.0], [6.0, 0.0, 0.0], [12.0, 0.0, 0.0]]))
    assert visible[FRONT].all()
    np.testing.assert_array_equal(rgb_at(images, FRONT, uv[FRONT, 0]), ROAD)
    np.testing.assert_array_equal(rgb_at(images, FRONT, uv[FRONT, 1]), MARKING)
    np.testing.assert_array_equal(rgb_at(images, FRONT, uv[FRONT, 2]), OFF_ROAD)
    uv, visible = rig.project(np.array([[20.0, 0.0, 0.75]]))
    r, q = pixel(uv[FRONT, 0])
    assert labels["instance"][FRONT, r, q] == 0


def test_invalid_rows_are_not_rendered(road, rig):
    boxes = rows((20.0, 0.0, 0.0, 5.0, 2.0), (30.0, 4.0, 0.0, 5.0, 2.0))
    empty, labels = rig.render(road, EGO_XY, EGO_HEADING, np.zeros((0, 8)), return_labels=True)
    assert not (labels["semantics"] == VEHICLE).any() and (labels["instance"] == -1).all()
    boxes[:, 7] = 0.0
    np.testing.assert_array_equal(rig.render(road, EGO_XY, EGO_HEADING, boxes), empty)
    boxes[1, 7] = 1.0
    _, labels = rig.render(road, EGO_XY, EGO_HEADING, boxes, return_labels=True)
    assert set(np.unique(labels["instance"])) == {-1, 1}


# ----------------------------------------------------------- on a real scenario
def test_real_highway_state_matches_agents_and_bev_label():
    env = gym.make("veteranad/highway-v0")
    try:
        obs, info = env.reset(seed=0)
        base = env.unwrapped
        ego = base.vehicle
        rig = load_rig("paper")
        agents = obs["agents"]
        images, labels = rig.render(base.road_map, ego.position, ego.heading, agents, return_labels=True)
        assert images.shape == (3, 3, 432, 768) and images.dtype == np.uint8
        assert rig.observation_spaces()["images"].contains(images)
        assert load_rig("tiny").render(base.road_map, ego.position, ego.heading, agents).shape == \
            load_rig("tiny").image_shape
        # every agent's centre at mid-height shows that agent, or one nearer to the camera
        valid = np.flatnonzero(agents[:, 7] > 0)
        assert len(valid) >= 3
        centres = np.concatenate([agents[valid, :2], np.full((len(valid), 1), 0.75)], axis=1)
        uv, visible = rig.project(centres)
        camera_xy = rig.camera_to_ego()[0, :2, 3]
        distance = np.linalg.norm(agents[:, :2] - camera_xy, axis=1)
        seen = 0
        for cam, k in zip(*np.nonzero(visible)):
            r, q = pixel(uv[cam, k])
            shown = labels["instance"][cam, r, q]
            assert shown >= 0 and (shown == valid[k] or distance[shown] < distance[valid[k]])
            seen += shown == valid[k]
        assert seen >= 2
        # ground seen within 30 m agrees with the BEV label: off-road is off-road, road (drivable or
        # marking) is road, away from the road's edges (a 1 m cell is coarser than a pixel there)
        bev = info["bev_semantics"]
        cells = base.bev_grid()
        on_road = bev > 0
        interior = np.zeros_like(on_road)
        core = np.ones_like(on_road[1:-1, 1:-1])
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                core &= on_road[1 + di:bev.shape[0] - 1 + di, 1 + dj:bev.shape[1] - 1 + dj] == on_road[1:-1, 1:-1]
        interior[1:-1, 1:-1] = core
        pick = interior & (np.linalg.norm(cells, axis=-1) < 30) & (bev < 3)
        points = np.concatenate([cells[pick], np.zeros((pick.sum(), 1))], axis=1)
        expected = bev[pick]
        uv, visible = rig.project(points)
        compared = {0: 0, 1: 0, 2: 0}
        for cam, k in zip(*np.nonzero(visible)):
            r, q = pixel(uv[cam, k])
            if labels["instance"][cam, r, q] >= 0:
                continue  # hidden behind a vehicle
            seen_class = labels["semantics"][cam, r, q]
            assert (seen_class > 0) == (expected[k] > 0), (cam, points[k], seen_class, expected[k])
            compared[int(expected[k])] += 1
        assert min(compared.values()) > 20, compared
        # the painted lines seen up to 30 m lie inside the BEV label's (wider) marking cells
        bev_cfg = base.config["bev"]
        for cam in range(3):
            r, q = np.nonzero(labels["semantics"][cam] == LANE_MARKING)
            ground = unproject_to_ground(rig, cam, r.astype(np.float64), q.astype(np.float64))
            ground = ground[np.linalg.norm(ground[:, :2], axis=1) < 30]
            i = np.floor((ground[:, 0] - bev_cfg["x_min"]) / bev_cfg["resolution"]).astype(int)
            j = np.floor((ground[:, 1] - bev_cfg["y_min"]) / bev_cfg["resolution"]).astype(int)
            assert len(i) > 50 and (bev[i, j] == 2).mean() > 0.97, (bev[i, j] == 2).mean()
    finally:
        env.close()
