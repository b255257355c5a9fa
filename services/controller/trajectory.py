"""Time-optimal, jerk-limited joint trajectories with ruckig, one state-to-state segment at a time.

ruckig's open-source build sends waypoint trajectories to a cloud API, so intermediate
waypoints are never given to it: each segment goes from a full state (q, dq, ddq) to the
next waypoint with a chosen pass-through velocity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from common.errors import ErrorCode, KpamError
from common.robot.model import DDDQ_MAX, DDQ_MAX, DQ_MAX


@dataclass(frozen=True)
class Samples:
    """A trajectory sampled every ``dt`` [s]: q [rad], dq [rad/s], ddq [rad/s^2], shape (K, 7)."""

    q: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    duration: float  # [s]


def waypoint_velocities(path: np.ndarray, speed: float) -> np.ndarray:
    """Pass-through velocities [rad/s] at each waypoint: zero at the ends, the average of the
    adjacent segments' nominal velocities inside, zero where the path turns back on a joint."""
    v_max = DQ_MAX * speed
    seg = np.diff(path, axis=0)
    t_nom = np.maximum(np.max(np.abs(seg) / v_max, axis=1), 1e-6)  # [s] per segment at full speed
    v_seg = seg / t_nom[:, None]
    v = np.zeros_like(path)
    if len(path) > 2:
        inner = 0.5 * (v_seg[:-1] + v_seg[1:])
        inner[np.sign(v_seg[:-1]) != np.sign(v_seg[1:])] = 0.0
        v[1:-1] = np.clip(inner, -v_max, v_max)
    return v


def plan_path(path: np.ndarray, dq0: np.ndarray, ddq0: np.ndarray, dt: float, speed: float) -> Samples:
    """Sample a trajectory through every waypoint of ``path`` (the first is the current q)."""
    otg = Ruckig(7)
    inp = InputParameter(7)
    inp.max_velocity = DQ_MAX * speed
    inp.max_acceleration = DDQ_MAX * speed
    inp.max_jerk = DDDQ_MAX * speed
    v_way = waypoint_velocities(path, speed)
    state = (path[0], dq0, ddq0)
    chunks, t_total, leftover = [], 0.0, 0.0
    for i in range(1, len(path)):
        traj = _segment(otg, inp, state, path[i], v_way[i])
        # sample on the global dt grid: the first sample of this segment is dt - leftover in
        ts = np.arange(dt - leftover, traj.duration + 1e-12, dt)
        if len(ts):
            chunks.append(np.array([np.concatenate(traj.at_time(t)[:3]) for t in ts]))
            leftover = traj.duration - ts[-1]
        else:
            leftover += traj.duration
        t_total += traj.duration
        state = (path[i], v_way[i], np.zeros(7))
    if not chunks:
        s = np.concatenate([path[-1], np.zeros(14)])[None]
        chunks = [s]
    out = np.concatenate(chunks)
    if np.any(np.abs(out[-1, :7] - path[-1]) > 1e-9):  # land exactly on the final waypoint
        out = np.vstack([out, np.concatenate([path[-1], np.zeros(14)])])
    return Samples(out[:, :7], out[:, 7:14], out[:, 14:], t_total)


def _segment(otg: Ruckig, inp: InputParameter, state, q_goal: np.ndarray, dq_goal: np.ndarray) -> Trajectory:
    inp.current_position, inp.current_velocity, inp.current_acceleration = (list(map(float, s)) for s in state)
    inp.target_position = list(map(float, q_goal))
    inp.target_acceleration = [0.0] * 7
    for target_v in (dq_goal, np.zeros(7)):  # a pass-through velocity that cannot be met falls back to a stop
        inp.target_velocity = list(map(float, target_v))
        traj = Trajectory(7)
        if otg.calculate(inp, traj) in (Result.Working, Result.Finished):
            return traj
    raise KpamError(ErrorCode.INTERNAL, f"ruckig found no trajectory from {state[0]} to {q_goal}")
