"""Trajectory -> steering / acceleration at simulation rate, on highway-env's bicycle.

Controller: time-indexed pure pursuit for steering plus a feed-forward PD speed
controller, both on a smooth reference made once per plan: a cubic Hermite curve
through the current position and the eight planned poses, with PCHIP slopes (no
overshoot, so a plan that stops does not ask the car to pass its stop point and
back up) except at the start, where the slope is the vehicle's own velocity.  NAVSIM tracks with an LQR on a
linearized bicycle; we chose pure pursuit because highway-env's vehicle is a
kinematic bicycle with steering applied instantly, so no linearization is needed,
it has no failure mode at standstill or on tight roundabout arcs, and measured
errors stay well under the 0.5 m tolerance (tests/test_tracker.py).

Everything is vectorized over a leading batch axis: the environment steps one
ego, the PDM-Closed planner and the PDM scorer roll out many proposals at once,
with exactly the vehicle model highway-env integrates (``bicycle_step`` is
``highway_env.vehicle.kinematics.Vehicle.step`` in array form).

World frame (highway-env) throughout; see ``envs.frames``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicHermiteSpline

PLAN_STEPS = 8  # poses per plan
PLAN_DT = 0.5  # [s] spacing of planned poses


@dataclass(frozen=True)
class TrackerConfig:
    dt: float = 0.1  # [s] simulation step
    vehicle_length: float = 5.0  # [m] highway-env Vehicle.LENGTH; the bicycle's wheelbase is half of it
    lookahead_time: float = 0.6  # [s] pure-pursuit target point ahead on the reference
    min_lookahead: float = 2.0  # [m] keeps pure pursuit well-posed at low speed
    k_position: float = 1.0  # [1/s] longitudinal position error -> speed correction
    max_speed: float = 40.0  # [m/s] highway-env's Vehicle.MAX_SPEED
    max_steering: float = np.pi / 3  # [rad] highway-env's ControlledVehicle.MAX_STEERING_ANGLE
    min_acceleration: float = -8.0  # [m/s^2]
    max_acceleration: float = 5.0  # [m/s^2]


class Reference:
    """A plan as a smooth curve of time: position, velocity and acceleration (B, 2) at any t >= 0.

    A cubic Hermite curve through the current position and the eight poses.  Its
    slopes are central differences, set to zero per coordinate where the
    neighbouring secants disagree in sign (as PCHIP does), so a plan that stops
    never asks the car to pass its stop point and back up; the first slope is the
    vehicle's own velocity.  Beyond 4 s the curve continues at its final velocity.
    """

    def __init__(self, state: np.ndarray, plan_xy: np.ndarray):
        knots_t = np.arange(PLAN_STEPS + 1) * PLAN_DT
        knots = np.concatenate([state[:, None, :2], plan_xy], axis=1)  # (B, 9, 2)
        secant = np.diff(knots, axis=1) / PLAN_DT
        slopes = np.empty_like(knots)
        slopes[:, 1:-1] = np.where(secant[:, 1:] * secant[:, :-1] > 0, 0.5 * (secant[:, 1:] + secant[:, :-1]), 0.0)
        slopes[:, -1] = secant[:, -1]
        slopes[:, 0] = state[:, 3:4] * np.stack([np.cos(state[:, 2]), np.sin(state[:, 2])], axis=-1)
        self._curve = CubicHermiteSpline(knots_t, knots, slopes, axis=1)
        self._end = knots_t[-1]
        self._end_position = knots[:, -1]
        self._end_velocity = slopes[:, -1]

    def position(self, t: np.ndarray) -> np.ndarray:
        """Positions (B, len(t), 2)."""
        t = np.asarray(t, dtype=np.float64)
        inside = np.minimum(t, self._end)
        return self._curve(inside) + (t - inside)[None, :, None] * self._end_velocity[:, None, :]

    def velocity(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        return np.where((t > self._end)[None, :, None], self._end_velocity[:, None, :], self._curve(np.minimum(t, self._end), 1))

    def targets(self, steps: int, config: TrackerConfig) -> "TrackingTargets":
        t = np.arange(steps) * config.dt
        return TrackingTargets(
            position=self.position(t),
            velocity_next=self.velocity(t + 1.5 * config.dt),
            pursuit_point=self.position(t + config.lookahead_time),
        )


@dataclass
class TrackingTargets:
    """What the controller needs at each of the next simulation steps, (B, steps, 2) each."""

    position: np.ndarray
    velocity_next: np.ndarray  # reference velocity in the middle of the following step
    pursuit_point: np.ndarray


def control(state: np.ndarray, targets: TrackingTargets, step: int, config: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration and steering (B,) at simulation step ``step`` since the plan started.

    Longitudinal: the Euler step moves the car at its current speed for the
    whole step, so the speed to reach is the reference's at the middle of the
    next step, plus a position-error correction; the command reaches it in one
    step (the reference is smooth, so the command is too).
    Lateral: pure pursuit for a bicycle referenced at its centre, whose velocity
    points along heading + slip angle beta.  The arc tangent to that velocity
    through the target point (angle alpha from the heading, distance d) has
    curvature 2 sin(alpha - beta) / d, and the bicycle turns with curvature
    2 sin(beta) / L; equating them gives tan(beta) = sin(alpha) / (d / L + cos(alpha)).
    """
    heading, speed = state[:, 2], state[:, 3]
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)
    p_ref, v_next = targets.position[:, step], targets.velocity_next[:, step]
    lon_error = np.sum((p_ref - state[:, :2]) * direction, axis=-1)
    speed_target = np.sum(v_next * direction, axis=-1) + config.k_position * lon_error
    acceleration = (np.maximum(speed_target, 0.0) - speed) / config.dt
    acceleration = np.clip(acceleration, config.min_acceleration, config.max_acceleration)

    to_target = targets.pursuit_point[:, step] - state[:, :2]
    distance = np.linalg.norm(to_target, axis=-1)
    # world lateral (-sin, cos) is highway-env's "positive steering" side
    alpha = np.arctan2(
        -np.sin(heading) * to_target[:, 0] + np.cos(heading) * to_target[:, 1],
        np.cos(heading) * to_target[:, 0] + np.sin(heading) * to_target[:, 1],
    )
    lookahead = np.maximum(distance, config.min_lookahead)
    beta = np.where(
        distance > 1e-3, np.arctan2(np.sin(alpha), lookahead / config.vehicle_length + np.cos(alpha)), 0.0
    )
    steering = np.clip(np.arctan(2.0 * np.tan(beta)), -config.max_steering, config.max_steering)
    return acceleration, steering


def slip_angle(steering: np.ndarray) -> np.ndarray:
    """Angle between body heading and the centre's velocity on highway-env's bicycle."""
    return np.arctan(0.5 * np.tan(steering))


def bicycle_step(state: np.ndarray, acceleration: np.ndarray, steering: np.ndarray, config: TrackerConfig) -> np.ndarray:
    """highway-env's kinematic bicycle (Vehicle.step), batched."""
    x, y, heading, speed = state.T
    # Vehicle.clip_actions: above MAX_SPEED the acceleration is pulled back towards it
    acceleration = np.where(speed > config.max_speed, np.minimum(acceleration, config.max_speed - speed), acceleration)
    beta = slip_angle(steering)
    dt = config.dt
    out = np.empty_like(state)
    out[:, 0] = x + speed * np.cos(heading + beta) * dt
    out[:, 1] = y + speed * np.sin(heading + beta) * dt
    out[:, 2] = heading + speed * np.sin(beta) / (config.vehicle_length / 2) * dt
    out[:, 3] = speed + acceleration * dt
    return out


def rollout(state: np.ndarray, plan_xy: np.ndarray, steps: int, config: TrackerConfig) -> np.ndarray:
    """Track plans from ``state`` for ``steps`` simulation steps: states (B, steps + 1, 4)."""
    targets = Reference(state, plan_xy).targets(steps, config)
    states = np.empty((state.shape[0], steps + 1, 4))
    states[:, 0] = state
    for k in range(steps):
        acceleration, steering = control(states[:, k], targets, k, config)
        states[:, k + 1] = bicycle_step(states[:, k], acceleration, steering, config)
    return states
