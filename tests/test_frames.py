"""World (highway-env: x along the road, y to the RIGHT, heading clockwise) <-> ego (x fwd, y left, CCW)."""

from __future__ import annotations

import numpy as np
import pytest

from envs.frames import box_corners, boxes_intersect, ego_to_world, vector_world_to_ego, world_to_ego, wrap_angle


def left_of(heading: float) -> np.ndarray:
    """World-frame unit vector pointing to the left of travel for a world heading (y is to the right)."""
    return np.array([np.sin(heading), -np.cos(heading)])


def forward_of(heading: float) -> np.ndarray:
    return np.array([np.cos(heading), np.sin(heading)])


def test_car_ahead_left_reads_positive_x_and_y():
    # world y grows to the right, so y = 4 is one lane to the LEFT of an ego at y = 8
    xy, heading = world_to_ego(np.array([[120.0, 4.0]]), np.array([0.0]), np.array([100.0, 8.0]), 0.0)
    np.testing.assert_allclose(xy, [[20.0, 4.0]], atol=1e-12)
    np.testing.assert_allclose(heading, [0.0], atol=1e-12)
    # and one to the right reads negative y
    xy, _ = world_to_ego(np.array([[90.0, 12.0]]), None, np.array([100.0, 8.0]), 0.0)
    np.testing.assert_allclose(xy, [[-10.0, -4.0]], atol=1e-12)


@pytest.mark.parametrize("ego_heading", [0.0, 0.5, -1.2, np.pi / 2, 3.0])
def test_ego_axes_under_rotation(ego_heading):
    ego = np.array([10.0, -3.0])
    ahead = ego + 7.0 * forward_of(ego_heading)
    left = ego + 2.5 * left_of(ego_heading)
    xy, _ = world_to_ego(np.stack([ahead, left]), None, ego, ego_heading)
    np.testing.assert_allclose(xy, [[7.0, 0.0], [0.0, 2.5]], atol=1e-12)


@pytest.mark.parametrize("ego_heading", [0.0, 0.7, -2.0, np.pi])
def test_round_trips_are_exact(ego_heading):
    rng = np.random.default_rng(0)
    world_xy = rng.uniform(-100, 100, (50, 2))
    world_h = rng.uniform(-np.pi, np.pi, 50)
    ego_xy = np.array([3.0, -7.0])
    xy, h = world_to_ego(world_xy, world_h, ego_xy, ego_heading)
    back_xy, back_h = ego_to_world(xy, h, ego_xy, ego_heading)
    np.testing.assert_allclose(back_xy, world_xy, atol=1e-10, rtol=0)
    np.testing.assert_allclose(wrap_angle(back_h - world_h), 0.0, atol=1e-12)
    # and the other way round
    ego_pts = rng.uniform(-50, 50, (20, 2))
    ego_h = rng.uniform(-np.pi, np.pi, 20)
    w_xy, w_h = ego_to_world(ego_pts, ego_h, ego_xy, ego_heading)
    again_xy, again_h = world_to_ego(w_xy, w_h, ego_xy, ego_heading)
    np.testing.assert_allclose(again_xy, ego_pts, atol=1e-10, rtol=0)
    np.testing.assert_allclose(wrap_angle(again_h - ego_h), 0.0, atol=1e-12)


def test_headings_flip_sign():
    # a world heading of +0.3 (clockwise: turning right) is -0.3 in the ego frame (CCW positive)
    _, h = world_to_ego(np.zeros((1, 2)), np.array([0.3]), np.zeros(2), 0.0)
    np.testing.assert_allclose(h, [-0.3])
    # relative to a rotated ego
    _, h = world_to_ego(np.zeros((1, 2)), np.array([0.5]), np.zeros(2), 0.2)
    np.testing.assert_allclose(h, [-0.3])
    _, h = ego_to_world(np.zeros((1, 2)), np.array([0.3]), np.zeros(2), 0.2)
    np.testing.assert_allclose(h, [-0.1])
    # wrapped to [-pi, pi)
    _, h = world_to_ego(np.zeros((1, 2)), np.array([-3.0]), np.zeros(2), 3.0)
    np.testing.assert_allclose(h, [6.0 - 2 * np.pi])


def test_vectors_rotate_like_positions():
    heading = 0.4
    v, _ = world_to_ego(np.array([[5.0, 1.0]]), None, np.zeros(2), heading)
    np.testing.assert_allclose(vector_world_to_ego(np.array([[5.0, 1.0]]), heading), v, atol=1e-12)
    np.testing.assert_allclose(vector_world_to_ego(10.0 * forward_of(heading)[None], heading), [[10.0, 0.0]], atol=1e-12)
    np.testing.assert_allclose(vector_world_to_ego(3.0 * left_of(heading)[None], heading), [[0.0, 3.0]], atol=1e-12)


def test_box_corners_order_in_the_world_frame():
    # heading 0 in highway-env's world: forward is +x, left of travel is -y
    corners = box_corners(np.array([10.0, 2.0]), np.array(0.0), np.array(5.0), np.array(2.0))
    np.testing.assert_allclose(
        corners, [[12.5, 1.0], [12.5, 3.0], [7.5, 3.0], [7.5, 1.0]], atol=1e-12
    )  # front-left, front-right, rear-right, rear-left
    # rotated: each corner is centre +- L/2 forward +- W/2 left-of-travel
    h = 0.9
    corners = box_corners(np.array([0.0, 0.0]), np.array(h), np.array(4.0), np.array(2.0))
    f, l = forward_of(h), left_of(h)
    expected = [2 * f + l, 2 * f - l, -2 * f - l, -2 * f + l]
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def test_box_corners_broadcast():
    xy = np.zeros((3, 7, 2))
    corners = box_corners(xy, np.zeros((3, 7)), np.full(7, 5.0)[None, :], np.full(7, 2.0)[None, :])
    assert corners.shape == (3, 7, 4, 2)


def square(cx: float, cy: float, heading: float = 0.0, size: float = 2.0) -> np.ndarray:
    return box_corners(np.array([cx, cy]), np.array(heading), np.array(size), np.array(size))


def test_boxes_intersect_cases():
    a = square(0.0, 0.0)
    assert boxes_intersect(a, square(1.5, 0.5))  # overlapping
    assert boxes_intersect(a, square(0.0, 0.0, size=0.5))  # one inside the other
    assert not boxes_intersect(a, square(2.001, 0.0))  # a 1 mm gap: no contact
    assert not boxes_intersect(a, square(0.0, -5.0))
    # rotated 45 deg: a diamond whose bounding box overlaps the square but whose edge does not
    d = 2.3
    assert not boxes_intersect(a, square(d, d, np.pi / 4))
    assert not boxes_intersect(square(d, d, np.pi / 4), a)
    # rotated 45 deg, vertex poking into the square's side
    assert boxes_intersect(a, square(1.8, 0.0, np.pi / 4))
    # and a rotated pair well apart along the diagonal
    assert not boxes_intersect(square(0.0, 0.0, 0.3), square(3.0, 3.0, -0.5))


def test_boxes_intersect_broadcasts():
    a = square(0.0, 0.0)
    others = np.stack([square(1.5, 0.5), square(2.001, 0.0), square(1.8, 0.0, np.pi / 4), square(2.3, 2.3, np.pi / 4)])
    result = boxes_intersect(a, others)
    assert result.dtype == bool
    np.testing.assert_array_equal(result, [True, False, True, False])
