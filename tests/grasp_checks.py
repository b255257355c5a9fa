"""Checks every keypoint-guided grasp planner must pass, for the planner tests of each category."""

from __future__ import annotations

import numpy as np

from common.geometry import pose_error
from services.planner.ik import IkSolver


def check_sorted_and_deterministic(planner, points_W: np.ndarray, keypoints_W: dict[str, np.ndarray]) -> None:
    """Candidates come best first, and the same seed gives the same candidates."""
    first = planner(points_W, keypoints_W, seed=3)
    again = planner(points_W, keypoints_W, seed=3)
    scores = [c.score for c in first]
    assert scores == sorted(scores, reverse=True)
    assert all(np.array_equal(a.X_WG, b.X_WG) for a, b in zip(first, again))


def check_ik_reaches_the_grasp(planner, points_W: np.ndarray, keypoints_W: dict[str, np.ndarray]) -> None:
    """With an IK solver, at most max_candidates come back, each with a configuration that reaches it."""
    ik = IkSolver()
    candidates = planner(points_W, keypoints_W, ik, seed=0, max_candidates=2)
    assert 1 <= len(candidates) <= 2
    for c in candidates:
        assert pose_error(ik.fk(c.q), c.X_WG)[0] < 1e-3
