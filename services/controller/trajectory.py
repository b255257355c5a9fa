"""Time-optimal, jerk-limited joint trajectories with ruckig, state to state.

ruckig's open-source build sends waypoint trajectories to a cloud API, so waypoints are never
given to it: a two-point path is one 7-DoF ruckig segment, and a dense path is a spline timed
by a 1-DoF ruckig profile along its arc length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from common.errors import ErrorCode, KpamError
from common.robot.joint_path import joint_curve
from common.robot.model import DDDQ_MAX, DDQ_MAX, DQ_MAX


@dataclass(frozen=True)
class Samples:
    """A trajectory sampled every ``dt`` [s]: q [rad], dq [rad/s], ddq [rad/s^2], shape (K, 7)."""

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    duration: float  # [s]


def plan_path(path: np.ndarray, dt: float, speed: float) -> Samples:
    """Sample a time-optimal trajectory from rest at ``path[0]`` through every waypoint to rest
    at ``path[-1]``, every ``dt`` [s], under ``speed`` times the joint limits."""
    if len(path) == 2:
        return _point_to_point(path[0], path[1], dt, speed)
    return _along_path(path, dt, speed)


def _limits(speed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return DQ_MAX * speed, DDQ_MAX * speed, DDDQ_MAX * speed


def _point_to_point(q0: np.ndarray, q1: np.ndarray, dt: float, speed: float) -> Samples:
    """One synchronised 7-DoF ruckig segment, state to state."""
    v, a, j = _limits(speed)
    traj = _ruckig(q0, q1, v, a, j)
    ts = _times(traj.duration, dt)
    out = np.array([np.concatenate(traj.at_time(t)[:3]) for t in ts])
    return Samples(out[:, :7], out[:, 7:14], out[:, 14:], traj.duration)


def _along_path(path: np.ndarray, dt: float, speed: float) -> Samples:
    """A dense path (e.g. a Cartesian line): its curve q(s) (``common.robot.joint_path``), timed by a 1-DoF
    ruckig profile s(t) whose limits keep every joint within its own (the curvature term q''(s) s'^2 is
    neglected: dense paths from IK are nearly straight)."""
    curve = joint_curve(path)
    if curve.spline is None:
        return _point_to_point(curve.knots[0], curve.knots[-1], dt, speed)
    spline = curve.spline
    s_fine = np.linspace(0.0, curve.length, 20 * len(curve.knots))
    dq_ds = np.abs(spline(s_fine, 1)).max(axis=0) + 1e-9  # [rad per unit s], per joint
    v, a, j = (float(np.min(lim / dq_ds)) for lim in _limits(speed))
    traj = _ruckig(np.zeros(1), np.array([curve.length]), np.array([v]), np.array([a]), np.array([j]))
    ts = _times(traj.duration, dt)
    sva = np.array([[x[0] for x in traj.at_time(t)[:3]] for t in ts])
    s, sd, sdd = sva[:, 0], sva[:, 1:2], sva[:, 2:3]
    d1, d2 = spline(s, 1), spline(s, 2)
    return Samples(spline(s), d1 * sd, d2 * sd**2 + d1 * sdd, traj.duration)


def _times(duration: float, dt: float) -> np.ndarray:
    """Sample times dt, 2 dt, ... ending exactly at ``duration``."""
    n = max(1, int(np.ceil(duration / dt - 1e-9)))
    return np.minimum(np.arange(1, n + 1) * dt, duration)


def _ruckig(q0: np.ndarray, q1: np.ndarray, v: np.ndarray, a: np.ndarray, j: np.ndarray) -> Trajectory:
    """Rest to rest; no intermediate waypoints (those go to ruckig's cloud API)."""
    n = len(q0)
    inp = InputParameter(n)
    inp.current_position, inp.target_position = list(map(float, q0)), list(map(float, q1))
    inp.current_velocity = inp.current_acceleration = inp.target_velocity = inp.target_acceleration = [0.0] * n
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = list(map(float, v)), list(map(float, a)), list(map(float, j))
    traj = Trajectory(n)
    if Ruckig(n).calculate(inp, traj) not in (Result.Working, Result.Finished):
        raise KpamError(ErrorCode.INTERNAL, f"ruckig found no trajectory from {q0} to {q1}")
    return traj
