"""Keypoint-guided heel grasps for upright shoes (thesis 3.3.2, "Robot Grasping": the keypoints focus
the search on the heel; 3.5.1: the robot picks the shoe by the heel).

The keypoints fix the heel frame H: origin at ``heel_top``, +z world up, +x the shoe's length
direction (heel to toe, horizontal), +y lateral. The local point cloud (the shoe's depth points, in
W) gives the heel counter: its middle along x, its thickness and its top. A candidate approaches
from above (G's +z = −z world) with the opening axis along +x, so one pad lies behind the heel and
the other inside the collar opening, the pads HEEL_DEPTH below the counter's top; candidates vary
the lateral offset, the depth, the yaw about the vertical, the approach's tilt about the opening
axis and a pitch that leans the hand over the opening (for heels facing the robot). The gripper frame, its boxes, the opening widths, the collision and table checks and the IK
filter are those of the mug rim grasp (``services.planner.grasp``).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from common.errors import ErrorCode, KpamError
from common.geometry import apply, inv, make_X, rot_axis_angle
from common.robot.gripper import PAD_HALF
from services.planner.grasp import (
    MIN_SUPPORT,
    WALL_RANGE,
    Feasible,
    GraspCandidate,
    best_first,
    fit_fingers,
    new_rejections,
    precise_point,
    wall_alignment,
)
from services.planner.ik import IkSolver

HEEL_DEPTH = 0.018  # [m] nominal pad centre below the heel counter's top (the pads overlap the wall fully)
DEPTHS = (HEEL_DEPTH, 0.014, 0.022)  # [m] candidate pad depths, nominal first
LATERAL_OFFSETS = (0.0, -0.004, 0.004)  # [m] along H's y: the pads stay on the counter's 30 mm flat back
YAWS = np.radians((0.0, -8.0, 8.0))  # [rad] about the vertical, from the length direction
TILTS = np.radians((0.0, 15.0, -15.0, 30.0, -30.0))  # [rad] of the approach from the vertical about the opening axis (the
# pads stay parallel to the counter): near the robot's base the arm reaches the heel only with a tilted hand (val, the
# 17 scenes of seeds 21-30 with the shoe at x < 0.45 m and its yaw within 45 deg of 0: ±15 deg placed 11, ±30 deg 13;
# lifted from the views of tests/test_shoe_grasp.py, a shoe held at 30 deg turns 2.3-7.4 deg in the pads, at 0 and 15 deg
# 0.6-9.1 deg). The ranking's penalty counts each TILTS[1] of tilt as one unit
PITCHES = np.radians((0.0, 20.0))  # [rad] of the hand about G's x, leaning it over the shoe's opening: the pads meet
# the counter at 20 deg, but a heel that faces the robot's base (x < 0.4 m) has no IK for an upright hand. Lifted,
# the shoe turns by the pitch about G's x through the pads' centre, its counter flat between the pads (val seed 1,
# two pitched grasps: 20.0 and 20.2 deg; the turn predicted so is within 2.4 mm and 1.1 deg): its settle_G
COUNTER_HALF_WIDTH = 0.02  # [m] |y_H| of the points that may be the heel counter's back (its flat back is 15 mm each side)
COUNTER_BAND_X = (-0.03, 0.03)  # [m] along H's x from heel_top: where the counter may be
COUNTER_BAND_Z = (-0.03, 0.035)  # [m] along z from heel_top: the counter's top part (the detected heel_top lies up to 2.2 cm low)
MIN_COUNTER_POINTS = 5
HEEL_RADIUS = 0.05  # [m] in xy around the counter's middle: the heel's points (support, the wall's normal)


@dataclass(frozen=True)
class HeelEstimate:
    """The heel counter seen in the cloud, in H."""

    x: float  # [m] middle of the wall along the length direction
    wall: float  # [m] thickness
    top: float  # [m] height of the counter's top (≈ 0 for exact keypoints)


def heel_frame(keypoints_W: dict[str, np.ndarray]) -> np.ndarray:
    """X_WH: origin at heel_top, +z world up, +x heel to toe (the mean of the sole line heel_bottom →
    toe and the top line heel_top → toe_top, made horizontal), +y lateral (to the shoe's left)."""
    kp = {k: np.asarray(keypoints_W[k], float) for k in ("toe", "toe_top", "heel_bottom", "heel_top")}
    x = kp["toe"] + kp["toe_top"] - kp["heel_bottom"] - kp["heel_top"]
    x[2] = 0.0
    if np.linalg.norm(x) < 1e-6:
        raise KpamError(ErrorCode.UNREACHABLE, "shoe keypoints give no horizontal heel-to-toe direction: is the shoe upright?")
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, 1.0])
    return make_X(np.column_stack([x, np.cross(z, x), z]), kp["heel_top"])


def estimate_heel(p_H: np.ndarray) -> HeelEstimate:
    """The counter's middle, thickness and top from the points of its flat back near heel_top."""
    band = ((np.abs(p_H[:, 1]) < COUNTER_HALF_WIDTH) & (p_H[:, 0] > COUNTER_BAND_X[0]) & (p_H[:, 0] < COUNTER_BAND_X[1])
            & (p_H[:, 2] > COUNTER_BAND_Z[0]) & (p_H[:, 2] < COUNTER_BAND_Z[1]))
    if band.sum() < MIN_COUNTER_POINTS:
        raise KpamError(ErrorCode.UNREACHABLE, f"no heel counter points: {int(band.sum())} of {len(p_H)} cloud points lie "
                        f"within {COUNTER_HALF_WIDTH} m of the centre line, {COUNTER_BAND_X} m along it and {COUNTER_BAND_Z} m "
                        f"up from heel_top (need {MIN_COUNTER_POINTS}): is the heel in view, are the keypoints right?")
    lo, hi = np.percentile(p_H[band, 0], [10.0, 90.0])
    wall_points = band & (p_H[:, 0] > lo - 0.002) & (p_H[:, 0] < hi + 0.002)
    return HeelEstimate(x=float((lo + hi) / 2.0), wall=float(np.clip(hi - lo, *WALL_RANGE)),
                        top=float(np.percentile(p_H[wall_points, 2], 95.0)))


def _candidate_pose(X_WH: np.ndarray, heel: HeelEstimate, lateral: float, depth: float, yaw: float,
                    tilt: float, pitch: float) -> np.ndarray:
    """X_WG: opening axis along H's x turned by ``yaw`` about the vertical, approach −z tilted by ``tilt``
    about the opening axis and by ``pitch`` about G's x, pads ``depth`` below the counter's top."""
    y = rot_axis_angle([0.0, 0.0, 1.0], yaw)[:, 0]
    z = np.array([0.0, 0.0, -1.0])
    R_HG = (np.column_stack([np.cross(y, z), y, z]) @ rot_axis_angle([0.0, 1.0, 0.0], tilt)
            @ rot_axis_angle([1.0, 0.0, 0.0], pitch))
    return X_WH @ make_X(R_HG, np.array([heel.x, lateral, heel.top - depth]))


def plan_shoe_heel_grasp(points_W: np.ndarray, keypoints_W: dict[str, np.ndarray], ik: IkSolver | None = None,
                         q_seed: np.ndarray | None = None, seed: int = 0, table_z: float = 0.0,
                         max_candidates: int = 8, precise: str = "", lying_grasp: str = "body") -> list[GraspCandidate]:
    """Heel counter grasps from above, best first (at most ``max_candidates`` with IK, all feasible ones without).

    points_W: (N, 3) [m] the shoe's cloud in W; keypoints_W: the six shoe keypoints in W (``toe``,
    ``toe_top``, ``heel_bottom``, ``heel_top`` are used); seed: of the IK restarts; table_z: [m] the
    table plane z = table_z in W; precise: the keypoint the task places most precisely
    (``precise_term``); lying_grasp: unused (the shoe starts upright). KpamError UNREACHABLE, saying why, when no
    candidate survives."""
    points_W = np.asarray(points_W, float).reshape(-1, 3)
    X_WH = heel_frame(keypoints_W)
    p_H = apply(inv(X_WH), points_W)
    heel = estimate_heel(p_H)
    near = np.linalg.norm(p_H[:, :2] - [heel.x, 0.0], axis=1) < HEEL_RADIUS
    grid = list(itertools.product(LATERAL_OFFSETS, DEPTHS, YAWS, TILTS, PITCHES))
    rejected = new_rejections()
    feasible = []
    for lateral, depth, yaw, tilt, pitch in grid:
        X_WG = _candidate_pose(X_WH, heel, lateral, depth, yaw, tilt, pitch)
        fit = fit_fingers(X_WG, points_W, heel.wall, near, table_z, rejected)
        if fit is None:
            continue
        width_open, between, p_G = fit.width_open, fit.between, fit.p_G
        patch = (near & (np.abs(p_G[:, 0]) < PAD_HALF[0]) & (np.abs(p_G[:, 2]) < PAD_HALF[2])
                 & (np.abs(p_G[:, 1]) < width_open / 2.0))  # the wall between the pads
        centred = 1.0 - (abs(lateral) / max(LATERAL_OFFSETS) + abs(yaw) / max(YAWS) + abs(tilt) / TILTS[1]
                         + abs(pitch) / max(PITCHES) + abs(depth - HEEL_DEPTH) / (max(DEPTHS) - HEEL_DEPTH)) / 5.0
        score = centred + min(between / (4 * MIN_SUPPORT), 1.0) + wall_alignment(points_W[patch], X_WG[:3, 1])
        feasible.append(Feasible(score, X_WG, width_open, fit.width_narrow, make_X(rot_axis_angle([1.0, 0.0, 0.0], pitch))))
    searched = (f"heel grasp among {len(grid)} candidates (counter {heel.wall * 1e3:.1f} mm thick, "
                f"top {heel.top * 1e3:+.1f} mm from heel_top)")
    return best_first(feasible, rejected, searched, ik, q_seed, seed, max_candidates, precise_point(keypoints_W, precise))
