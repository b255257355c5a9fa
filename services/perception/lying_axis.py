"""The end keypoints of an object lying on its side, refit to its cloud as a horizontal cylinder.

The integral network averages what it sees: where a lying mug's two ends look alike, each end's
heatmap spreads over both and its expectation lands between them (on 20 lying shelf trials the
fused bottom-to-top distance was 1.3–13 cm against 7–12 cm true). The body's cloud pins the axis
down instead: for each horizontal direction in N_DIRECTIONS, the points' profile across it (lateral
offset, height) is fit with a circle (algebraic fit, refit twice on the best KEEP of the points: the
handle and stray points drop out); the direction whose profile is the tightest circle is the axis.
The ends are the END_PERCENTILES of the kept points along it. Which end is which: the closed end's
face, where the views see it (points within FACE_BAND of one end and FACE_RADIUS of the axis, at least
MIN_FACE_POINTS and FACE_RATIO times the other end's: a mug's bottom is a disk, its rim an open ring);
else the network's detection (on 80 lying val looks the network swapped them 12 times; the face
decided 28 looks, all rightly, and put 4 of the 12 right). The detection is the per-axis median of the
views that agree with the fit (their axis within MAX_TURN of it and at least MIN_VIEW_LENGTH of its length:
a view whose ends collapsed says nothing of their order), else of all views. It stands where the object is
not lying, the cloud is too small, no profile is a circle within MAX_FIT_COST of RADIUS_RANGE whose points
span MIN_ARC of it, or the detected axis is more than MAX_TURN off the fitted one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LYING_AXES = {"mug": ("bottom_center", "top_center")}  # per category: the keypoints at its cylinder's closed and open ends
LYING_TILT = np.radians(45.0)  # [rad] a detected axis within this of horizontal is refit
N_DIRECTIONS = 36  # horizontal directions tried, over 180 deg
KEEP = 0.8  # fraction of the points the circle fits keep (the rest: the handle, stray points)
END_PERCENTILES = (1.0, 99.0)  # of the points along the axis: its ends
MAX_FIT_COST = 0.003  # [m] mean distance of the kept points to the best circle
RADIUS_RANGE = (0.015, 0.08)  # [m] a plausible body radius (mugs: 3-6 cm)
MIN_ARC = np.radians(60.0)  # [rad] the kept points' angular extent about the circle's centre (5th-95th percentile)
MAX_TURN = np.radians(60.0)  # [rad] between the detected and the fitted axis
MIN_VIEW_LENGTH = 0.5  # [-] of the fitted length: a view's detected axis at least this long can agree with the fit
MIN_POINTS = 200
FACE_BAND = 0.005  # [m] along the axis from an end: a closed end's face
FACE_RADIUS = 0.35  # [-] of the fit radius: a face's points near the axis (an open end's inner wall is farther out)
MIN_FACE_POINTS = 20
FACE_RATIO = 4.0  # [-] the face's points over the other end's at least


@dataclass(frozen=True)
class CylinderFit:
    axis_W: np.ndarray  # (3,) unit, horizontal (its sign is arbitrary)
    p_W: np.ndarray  # (3,) a point on the axis
    radius: float  # [m]
    cost: float  # [m] mean distance of the kept points to the circle
    arc: float  # [rad] the kept points' angular extent about the axis (5th to 95th percentile)
    kept: np.ndarray  # (N,) bool: the points on the circle (not the handle, not strays)


def _circle(u: np.ndarray, z: np.ndarray) -> tuple[float, float, float]:
    """Algebraic (Kasa) least-squares circle through points (u, z): centre and radius."""
    A = np.column_stack([u, z, np.ones_like(u)])
    c = np.linalg.lstsq(A, u * u + z * z, rcond=None)[0]
    u0, z0 = c[0] / 2.0, c[1] / 2.0
    return u0, z0, float(np.sqrt(max(c[2] + u0 * u0 + z0 * z0, 0.0)))


def fit_horizontal_cylinder(points_W: np.ndarray) -> CylinderFit:
    """The horizontal axis whose cross-section profile of ``points_W`` (N, 3) [m] is the tightest circle."""
    centroid = points_W.mean(axis=0)
    n_keep = max(3, int(KEEP * len(points_W)))
    best = None
    for theta in np.linspace(0.0, np.pi, N_DIRECTIONS, endpoint=False):
        axis = np.array([np.cos(theta), np.sin(theta), 0.0])
        across = np.array([-np.sin(theta), np.cos(theta), 0.0])
        u, z = (points_W - centroid) @ across, points_W[:, 2]
        kept = np.ones(len(u), bool)
        for _ in range(3):  # fit all; keep the best KEEP, refit; keep, refit; keep: the cost's points
            u0, z0, r = _circle(u[kept], z[kept])
            residual = np.abs(np.hypot(u - u0, z - z0) - r)
            kept = residual <= np.partition(residual, n_keep - 1)[n_keep - 1]
        cost = float(residual[kept].mean())
        if best is None or cost < best.cost:
            angle = np.arctan2(u[kept] - u0, z[kept] - z0)  # from straight up: a view from above sees the top
            arc = float(np.subtract(*np.percentile(angle, [95.0, 5.0])))
            best = CylinderFit(axis, centroid + u0 * across + (z0 - centroid[2]) * np.array([0.0, 0.0, 1.0]), r, cost,
                               arc, kept)
    return best


def refit_lying_ends(category: str, views_W: dict[str, np.ndarray], points_W: np.ndarray
                     ) -> tuple[dict[str, np.ndarray], bool]:
    """The keypoints of several views' detections ``views_W`` (per keypoint an (n_views, 3) array [m] in W): their
    per-axis median, or where the category's LYING_AXES ends refit to the cylinder of its cloud ``points_W``
    (N, 3) [m] in W (non-finite points dropped), the median of the views that agree with the fit, its ends moved
    onto the fit; and whether they were. Unrefit (False) where the median's axis is steeper than LYING_TILT,
    under MIN_POINTS points are left, or the fit fails the module's checks."""
    views_W = {k: np.asarray(v, float).reshape(-1, 3) for k, v in views_W.items()}
    median_W = {k: np.median(v, axis=0) for k, v in views_W.items()}
    if category not in LYING_AXES:
        return median_W, False
    first, second = LYING_AXES[category]
    detected = median_W[second] - median_W[first]
    points_W = np.asarray(points_W, float).reshape(-1, 3)
    points_W = points_W[np.isfinite(points_W).all(axis=1)]
    norm = np.linalg.norm(detected)
    if not norm > 0.0 or abs(detected[2]) / norm > np.sin(LYING_TILT) or len(points_W) < MIN_POINTS:
        return median_W, False
    fit = fit_horizontal_cylinder(points_W)
    if not (fit.cost <= MAX_FIT_COST and RADIUS_RANGE[0] <= fit.radius <= RADIUS_RANGE[1] and fit.arc >= MIN_ARC):
        return median_W, False
    lo, hi = np.percentile((points_W[fit.kept] - fit.p_W) @ fit.axis_W, END_PERCENTILES)
    axes = views_W[second] - views_W[first]
    lengths = np.linalg.norm(axes, axis=1)
    agree = (np.abs(axes @ fit.axis_W) >= np.cos(MAX_TURN) * lengths) & (lengths >= MIN_VIEW_LENGTH * (hi - lo))
    if agree.any():
        median_W = {k: np.median(v[agree], axis=0) for k, v in views_W.items()}
        detected = median_W[second] - median_W[first]
        norm = np.linalg.norm(detected)
    if not abs(fit.axis_W @ detected) >= np.cos(MAX_TURN) * norm:
        return median_W, False
    axis = fit.axis_W if fit.axis_W @ detected >= 0.0 else -fit.axis_W
    if axis @ fit.axis_W < 0.0:
        lo, hi = -hi, -lo
    at_lo, at_hi = end_faces(points_W, fit, axis, lo, hi)
    if at_hi >= max(MIN_FACE_POINTS, FACE_RATIO * at_lo):
        lo, hi = hi, lo  # the closed end's face is where the network put the open end
    return {**median_W, first: fit.p_W + lo * axis, second: fit.p_W + hi * axis}, True


def end_faces(points_W: np.ndarray, fit: CylinderFit, axis_W: np.ndarray, lo: float, hi: float) -> tuple[int, int]:
    """The points of ``points_W`` on a face across the axis at either end (at ``lo`` and ``hi`` [m] along ``axis_W``
    from ``fit.p_W``): within FACE_BAND of the end and FACE_RADIUS of the fit radius of the axis."""
    t = (points_W - fit.p_W) @ axis_W
    near_axis = np.linalg.norm((points_W - fit.p_W) - np.outer(t, axis_W), axis=1) < FACE_RADIUS * fit.radius
    return int((near_axis & (np.abs(t - lo) < FACE_BAND)).sum()), int((near_axis & (np.abs(t - hi) < FACE_BAND)).sum())
