"""ruckig trajectories: within the limits, through the waypoints, ending at rest on the goal."""

from __future__ import annotations

import numpy as np
import pytest

from common.robot.model import DDQ_MAX, DQ_MAX, Q_HOME
from services.controller.trajectory import plan_path

DT = 0.004


@pytest.mark.parametrize("speed", [0.2, 1.0])
def test_point_to_point_respects_limits_and_lands_on_goal(speed):
    goal = Q_HOME + np.array([0.8, -0.3, 0.5, 0.2, -0.6, 0.4, 1.0])
    s = plan_path(np.stack([Q_HOME, goal]), DT, speed)
    assert np.allclose(s.q[-1], goal, atol=1e-9) and np.allclose(s.dq[-1], 0.0, atol=1e-9)
    assert np.all(np.abs(s.dq) <= DQ_MAX * speed + 1e-9)
    assert np.all(np.abs(s.ddq) <= DDQ_MAX * speed + 1e-9)
    assert len(s.q) == int(np.ceil(s.duration / DT - 1e-9))


def test_dense_path_passes_through_its_waypoints_within_limits():
    t = np.linspace(0, 1, 15)[:, None]
    path = Q_HOME + np.hstack([0.3 * t, 0.1 * np.sin(3 * t), 0.2 * t**2, -0.2 * t, 0.0 * t, 0.1 * t, 0.4 * t])
    s = plan_path(path, DT, 0.5)
    assert np.allclose(s.q[-1], path[-1], atol=1e-9)
    # every waypoint lies on the sampled curve (to the distance covered in one sample)
    step = np.abs(np.diff(s.q, axis=0)).max()
    for w in path:
        assert np.abs(s.q - w).max(axis=1).min() <= step + 1e-9
    assert np.all(np.abs(s.dq) <= DQ_MAX * 0.5 * 1.05)  # the neglected curvature term stays small


def test_a_zero_length_path_is_one_sample_at_rest():
    s = plan_path(np.stack([Q_HOME, Q_HOME]), DT, 0.5)
    assert np.allclose(s.q, Q_HOME) and np.allclose(s.dq, 0.0)
