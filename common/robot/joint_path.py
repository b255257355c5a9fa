"""The joint-space curve along which a path is executed: through three or more distinct waypoints, a
clamped cubic spline q(s) over the waypoints' arc length s [rad]; through two, the straight segment.
The controller times it (``services.controller.trajectory``); the planner checks it for collisions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline


@dataclass(frozen=True)
class JointCurve:
    knots: np.ndarray  # (K, 7) [rad] the distinct waypoints
    s_knots: np.ndarray  # (K,) [rad] their arc length along the path
    spline: CubicSpline | None  # None for a straight segment

    @property
    def length(self) -> float:
        """[rad] the waypoints' arc length."""
        return float(self.s_knots[-1])

    def at(self, s: np.ndarray) -> np.ndarray:
        """(len(s), 7) [rad] the configurations at arc lengths s."""
        if self.spline is None:
            t = np.asarray(s)[:, None] / max(self.length, 1e-12)
            return (1.0 - t) * self.knots[0] + t * self.knots[-1]
        return self.spline(s)


def joint_curve(path: np.ndarray) -> JointCurve:
    """The curve of ``path`` (K, 7), repeated waypoints dropped."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    knots, s_knots = path[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    spline = CubicSpline(s_knots, knots, bc_type="clamped") if len(knots) > 2 else None
    return JointCurve(knots, s_knots, spline)
