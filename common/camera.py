"""Pinhole projection in the CV camera convention (+z forward, +x right, +y down).

K is the (3, 3) intrinsic matrix [px] and X_WC the camera in world, as in ``RenderReply``; pixel
(u, v) has its centre at integer (u, v) (``common.robot.model.camera_intrinsics``), so the image
spans u in [-0.5, width - 0.5), v in [-0.5, height - 0.5).
"""

from __future__ import annotations

import numpy as np

from common.geometry import apply, inv


def project(K: np.ndarray, X_WC: np.ndarray, p_W: np.ndarray) -> np.ndarray:
    """(N, 3) pixel coordinates and camera depth (u [px], v [px], z [m]) of world points p_W (N, 3).

    z <= 0 is behind the camera; its (u, v) are not meaningful (z = 0 gives inf)."""
    p_C = apply(inv(X_WC), np.atleast_2d(p_W))
    z = p_C[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (p_C[:, :2] / z[:, None]) @ K[:2, :2].T + K[:2, 2]
    return np.column_stack([uv, z])


def back_project(K: np.ndarray, X_WC: np.ndarray, uvz: np.ndarray) -> np.ndarray:
    """(N, 3) world points [m] at pixels (u, v) and camera depths z [m]: the inverse of ``project``."""
    uvz = np.atleast_2d(uvz)
    xy = np.linalg.solve(K[:2, :2], (uvz[:, :2] - K[:2, 2]).T).T  # normalised image coordinates
    p_C = np.column_stack([xy * uvz[:, 2:3], uvz[:, 2]])
    return apply(X_WC, p_C)


def in_image(uvz: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N,) bool: in front of the camera and inside the image (the frustum, no occlusion test)."""
    u, v, z = np.atleast_2d(uvz).T
    return (z > 0.0) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)


def depth_points_W(depth: np.ndarray, K: np.ndarray, X_WC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) [m] of the pixels with depth (> 0), and those pixels' (row, col) indices (N, 2)."""
    rows, cols = np.nonzero(depth > 0.0)
    uvz = np.column_stack([cols, rows, depth[rows, cols]]).astype(np.float64)
    return back_project(K, X_WC, uvz), np.column_stack([rows, cols])
