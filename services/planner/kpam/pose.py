"""The decision variable of the kPAM optimisation: T_action in SE(3) as a 6-vector around a guess.

``x = (t, w)``: T(x) p = R(w) (T0 p - c) + c + t, with T0 the initial guess and c a centre [m]
(the centroid of the guessed keypoints). Rotating about c rather than the world origin keeps a
rotation from also moving the keypoints, so the problem stays well conditioned. Derivatives use
the left Jacobian of SO(3): R(w + d) = Exp(Jl(w) d) R(w) to first order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from common.geometry import make_X

SMALL_ANGLE = 1e-6  # [rad] below this, series expansions replace the closed forms


def skew(v: np.ndarray) -> np.ndarray:
    """The matrix [v]x with [v]x u = v x u."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector w [rad] (Rodrigues)."""
    a = float(np.linalg.norm(w))
    W = skew(w)
    if a < SMALL_ANGLE:
        return np.eye(3) + W + 0.5 * (W @ W)
    return np.eye(3) + np.sin(a) / a * W + (1.0 - np.cos(a)) / a**2 * (W @ W)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] of the rotation matrix R."""
    return Rotation.from_matrix(R).as_rotvec()


def left_jacobian(w: np.ndarray) -> np.ndarray:
    """Jl(w) = I + (1 - cos a)/a^2 [w]x + (a - sin a)/a^3 [w]x^2, a = |w|."""
    a = float(np.linalg.norm(w))
    W = skew(w)
    if a < SMALL_ANGLE:
        return np.eye(3) + 0.5 * W + W @ W / 6.0
    return np.eye(3) + (1.0 - np.cos(a)) / a**2 * W + (a - np.sin(a)) / a**3 * (W @ W)


def right_jacobian_inv(r: np.ndarray) -> np.ndarray:
    """Jr(r)^-1, so that Log(Exp(r) Exp(e)) = r + Jr(r)^-1 e to first order."""
    a = float(np.linalg.norm(r))
    W = skew(r)
    if a < SMALL_ANGLE:
        return np.eye(3) + 0.5 * W + W @ W / 12.0
    return np.eye(3) + 0.5 * W + (1.0 / a**2 - (1.0 + np.cos(a)) / (2.0 * a * np.sin(a))) * (W @ W)


@dataclass(frozen=True)
class Parametrisation:
    """T(x) around the guess X_0 (4x4) with rotation centre c_W [m]."""

    X_0: np.ndarray
    c_W: np.ndarray

    def transform(self, x: np.ndarray) -> np.ndarray:
        """T_action(x) as a 4x4 transform."""
        R = exp_so3(x[3:])
        return make_X(R @ self.X_0[:3, :3], R @ (self.X_0[:3, 3] - self.c_W) + self.c_W + x[:3])

    def evaluate(self, x: np.ndarray, p_W: np.ndarray) -> PoseEval:
        """T(x) applied to the keypoints p_W (N, 3), with the Jacobians of the results."""
        R = exp_so3(x[3:])
        Jl = left_jacobian(x[3:])
        Rr = (p_W @ self.X_0[:3, :3].T + self.X_0[:3, 3] - self.c_W) @ R.T
        J = np.zeros((len(p_W), 3, 6))
        J[:, :, :3] = np.eye(3)
        J[:, :, 3:] = -_skews(Rr) @ Jl
        return PoseEval(R=R, Jl=Jl, R_action=R @ self.X_0[:3, :3], q_W=Rr + self.c_W + x[:3], J=J)


@dataclass(frozen=True)
class PoseEval:
    """T(x) at one x: R(w), Jl(w), the rotation of T_action, transformed keypoints q_W (N, 3) [m]
    and their Jacobians J (N, 3, 6) with respect to x."""

    R: np.ndarray
    Jl: np.ndarray
    R_action: np.ndarray
    q_W: np.ndarray
    J: np.ndarray

    def rotated_jacobian(self, v: np.ndarray) -> np.ndarray:
        """d(R_action v)/dx (3, 6) for a direction v expressed before the action."""
        J = np.zeros((3, 6))
        J[:, 3:] = -skew(self.R_action @ v) @ self.Jl
        return J


def _skews(V: np.ndarray) -> np.ndarray:
    """[v]x for each row of V (N, 3) -> (N, 3, 3)."""
    S = np.zeros((len(V), 3, 3))
    S[:, 0, 1], S[:, 0, 2], S[:, 1, 2] = -V[:, 2], V[:, 1], -V[:, 0]
    S[:, 1, 0], S[:, 2, 0], S[:, 2, 1] = V[:, 2], -V[:, 1], V[:, 0]
    return S
