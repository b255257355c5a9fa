"""SE(3) and keypoints, named by frame: ``X_AB`` is frame B expressed in frame A (4x4 homogeneous).

Quaternions follow MuJoCo's (w, x, y, z) order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from common.errors import ErrorCode, KpamError

RIGID_TOL = 1e-6  # max |R^T R - I| of a valid rotation


def make_X(R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """Homogeneous transform from a rotation matrix and a translation [m]."""
    X = np.eye(4)
    if R is not None:
        X[:3, :3] = R
    if p is not None:
        X[:3, 3] = p
    return X


def inv(X: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform: ``inv(X_AB) = X_BA``."""
    R, p = X[:3, :3], X[:3, 3]
    return make_X(R.T, -R.T @ p)


def apply(X_AB: np.ndarray, p_B: np.ndarray) -> np.ndarray:
    """Points p_B of shape (3,) or (N, 3) expressed in A."""
    return p_B @ X_AB[:3, :3].T + X_AB[:3, 3]


def from_pos_quat(p: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    return make_X(Rotation.from_quat(np.asarray(quat_wxyz)[[1, 2, 3, 0]]).as_matrix(), p)


def quat_wxyz(R: np.ndarray) -> np.ndarray:
    return Rotation.from_matrix(R).as_quat()[[3, 0, 1, 2]]


def rot_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix of ``angle`` [rad] about the unit ``axis``."""
    axis = np.asarray(axis, dtype=float)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()


def pose_error(X_a: np.ndarray, X_b: np.ndarray) -> tuple[float, float]:
    """Translation [m] and rotation-angle [rad] distance between two poses."""
    dp = float(np.linalg.norm(X_a[:3, 3] - X_b[:3, 3]))
    R = X_a[:3, :3].T @ X_b[:3, :3]
    return dp, float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def check_rigid(X: np.ndarray, name: str = "X") -> np.ndarray:
    """Raise ``INVALID_FIELD`` unless X is a rigid 4x4 transform."""
    X = np.asarray(X, dtype=float)
    if X.shape != (4, 4):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{name}: expected a 4x4 transform, got shape {X.shape}")
    R = X[:3, :3]
    if not np.allclose(X[3], [0, 0, 0, 1]) or np.abs(R.T @ R - np.eye(3)).max() > RIGID_TOL or np.linalg.det(R) < 0:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{name}: not a rigid transform (rotation not orthonormal or bottom row not [0 0 0 1])")
    return X


@dataclass(frozen=True)
class Keypoint:
    """A semantic 3D keypoint: a named point ``p_F`` [m] expressed in frame ``frame``."""

    name: str
    frame: str
    p_F: np.ndarray

    def transformed(self, X_GF: np.ndarray, frame: str) -> Keypoint:
        return Keypoint(self.name, frame, apply(X_GF, self.p_F))


@dataclass(frozen=True)
class OrientedKeypoint:
    """A keypoint with a local frame (kPAM 2.0): ``X_FK`` is keypoint frame K in frame ``frame``."""

    name: str
    frame: str
    X_FK: np.ndarray

    @property
    def p_F(self) -> np.ndarray:
        return self.X_FK[:3, 3]

    def transformed(self, X_GF: np.ndarray, frame: str) -> OrientedKeypoint:
        return OrientedKeypoint(self.name, frame, X_GF @ self.X_FK)
