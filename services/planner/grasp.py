"""Keypoint-guided antipodal grasps for mugs (thesis 3.3.2, "Robot Grasping").

The keypoints restrict the search to the rim: the mug axis runs from ``bottom_center`` to
``top_center`` and candidates stay away from ``handle_center``. The local point cloud (the mug's
depth points, in W) gives the geometry: the rim's radius, wall and height, and per candidate the
points between the pads, the points the open fingers would hit and the wall's normal.

Gripper frame G (site ``tcp``): +z the approach, +y the opening axis, the pads' centre at the origin.
A rim candidate approaches along the mug's −axis (from above an upright mug, from the side of a
lying one) with the opening axis radial, the pads RIM_DEPTH below the rim, straddling the wall. A
lying mug also gets body candidates: from above, the pads either side of the body at or a little
above the axis' height, the opening across the axis (the thesis's robot held lying mugs so, within
its stroke), ranked first. A task that stands the mug up asks for rim grasps first instead
(``lying_grasp="rim"``): then each rim candidate of a lying mug is also tilted about the opening axis
(RIM_TILTS), which brings the hand from above the side (a reachable wrist, clear of the table) and,
once the mug stands, leaves the hand above it. A task that turns a lying mug where it lies, or hangs it as it lies
(``lying_grasp="body_or_handle"``) also gets grasps of a handle that points up, from above
(``_handle_candidates``): such a handle keeps a body grasp's palm off a small mug, and a large one is
wider than the stroke.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from common.errors import ErrorCode, KpamError
from common.geometry import apply, inv, make_X, rot_axis_angle
from common.messages import LYING_GRASPS
from common.robot.gripper import PAD_HALF, PRE_GRASP_DISTANCE, RIM_DEPTH, gripper_boxes_G, gripper_corners_G
from common.robot.model import GRIPPER_WIDTH_MAX
from services.planner.ik import IkSolver

N_ANGLES = 36  # candidate angles about the axis
HANDLE_EXCLUSION = np.radians(60.0)  # [rad] either side of the handle: no candidates, no rim estimate
RIM_BAND = (-0.03, 0.01)  # [m] along the axis from top_center: the points that may be the rim
MAX_RIM_RADIUS = 0.08  # [m] from the axis
MIN_RIM_POINTS = 10
WALL_RANGE = (0.002, 0.012)  # [m] the estimated wall thickness is clipped to this
SECTOR_HALF = np.radians(12.0)  # [rad] the local patch of a candidate, either side of its angle
MIN_SUPPORT = 3  # wall points between the pads
PAD_CLEARANCES = (0.02, 0.014, 0.009)  # [m] each pad to the wall when open, widest tried first
COLLISION_MARGIN = 0.003  # [m] around the gripper boxes
TABLE_MARGIN = 0.005  # [m] of every gripper box corner above the table plane
PRE_GRASP_TABLE_MARGIN = 0.015  # [m] of every gripper box corner above the table plane at the pre-grasp: the
# collision-aware pre-grasp keeps 2 collision.PADDING (10 mm) between the hand and the table top
IK_RESTARTS = 4
RIM_TILTS = np.radians([0.0, 25.0, -25.0, 45.0, -45.0])  # [rad] about the opening axis, of a lying mug's rim
# candidates with lying_grasp="rim" (the pads stay on the wall: it is locally normal to that axis)
LYING_TILT = np.radians(30.0)  # [rad] a mug axis within this of horizontal is lying: body grasps join the rim grasps
BODY_FRACTIONS = (0.5, 0.35, 0.65, 0.2, 0.8)  # body grasp centres, as fractions of the way from bottom_center to top_center
BODY_YAWS = np.radians([0.0, -15.0, 15.0, 180.0, 165.0, -165.0])  # [rad] of the hand about the vertical, from along
# the axis (the hand's x): the WSG is symmetric, but the wrist's configuration for a yaw and for it + 180 deg are not
BODY_RAISES = (0.0, 0.006, 0.012)  # [m] pads' centre above the axis: the palm, 5 cm above the pads, then clears a
# wide body or a handle that points up; a flat pad still touches the body's widest line while it lies within the pad
# (half 16 mm)
BODY_OFF_CENTRE_COST = 0.5  # [-] off a body grasp's score per unit |fraction - 0.5|, and per BODY_RAISES[-1] of raise
BODY_PREFERENCE = 3.0  # [-] added to a body grasp's score: a centred one ranks ahead of every rim grasp (at most 3,
# before a precise term); a raised or end one (up to 0.65 off) can fall behind the best rim grasps
BODY_SIDE_BAND = 0.01  # [m] the body's sides: points this far in from the widest ones, for the wall alignment
HANDLE_UP_MAX = np.radians(45.0)  # [rad] a lying mug's handle within this of straight up can be held from above
# (lying_grasp="body_or_handle": where a handle that points up keeps the palm off the body)
HANDLE_GRIP_DEPTH = 0.006  # [m] the pads' centre below the top of the handle's loop
HANDLE_LOOP_HALF = (0.03, 0.02)  # [m] the loop's points: within this of handle_center along the axis and across
# the handle's plane, beyond handle_center from the axis
HANDLE_PREFERENCE = 2.0  # [-] added to a handle grasp's score: after a centred body grasp, ahead of most rim grasps
AXIAL_DEPTHS = (0.008, 0.012)  # [m] an end-to-end grasp's pads' centre below the top of the lying mug's body: the pads
# (half 16 mm along the approach) cover the top of the rim's annulus and of the bottom's face
AXIAL_PREFERENCE = 1.5  # [-] added to an end-to-end grasp's score: after a handle grasp, ahead of most rim grasps (the
# pads hold the rim's top arc only)
# A pinched object turns in the pads mostly about the pads' tangential axis (G's x through the tcp):
# gravity's torque about it is resisted by the pads' pressure alone. A keypoint the task must place
# precisely moves by (its distance to that axis) x (the turn); candidates that keep it near rank higher.
PRECISE_WEIGHT = 2.0  # [-] score of a precise keypoint on the axis, falling linearly to 0 at PRECISE_LEVER_MAX
PRECISE_LEVER_MAX = 0.12  # [m]

FLAT = np.eye(4)  # settle_G of pads that close flat on what they hold: it does not turn between them on the lift


class Feasible(NamedTuple):
    """A grasp that passed the geometric checks, before IK."""

    score: float  # [-] higher is better
    X_WG: np.ndarray  # (4, 4) grasp pose
    width_open: float  # [m] opening width for the approach
    width_narrow: float  # [m] the narrowest opening in PAD_CLEARANCES whose fingers also miss the cloud
    settle_G: np.ndarray = FLAT  # (4, 4) in G: how the object turns in the pads on the lift (GraspReply.settle_G)


@dataclass(frozen=True)
class GraspCandidate:
    X_WG: np.ndarray  # (4, 4) grasp pose
    X_WG_pre: np.ndarray  # (4, 4) PRE_GRASP_DISTANCE back along the approach
    width_open: float  # [m] opening width for the approach
    score: float  # [-] higher is better
    q: np.ndarray | None  # (7,) [rad] IK solution of X_WG, None when no IK was asked
    settle_G: np.ndarray  # (4, 4) in G: how the object turns in the pads on the lift
    width_narrow: float  # [m] the narrowest opening whose fingers also miss the cloud (<= width_open)


@dataclass(frozen=True)
class RimEstimate:
    """The rim seen in the cloud, in the mug's cylindrical coordinates about the keypoint axis."""

    radius: float  # [m] of the wall's middle
    wall: float  # [m] thickness
    height: float  # [m] of the rim along the axis, from top_center (≈ 0 for exact keypoints)


def _axis_frame(keypoints_W: dict[str, np.ndarray]) -> np.ndarray:
    """X_WA: origin at top_center, +z up the mug axis, +x towards the handle (perpendicular to the axis)."""
    top, bottom, handle = (np.asarray(keypoints_W[k], float) for k in ("top_center", "bottom_center", "handle_center"))
    z = top - bottom
    z /= np.linalg.norm(z)
    x = handle - top
    x -= (x @ z) * z
    if np.linalg.norm(x) < 1e-6:  # handle on the axis: any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    return make_X(np.column_stack([x, np.cross(z, x), z]), top)


def _cylindrical(p_A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Radius [m], angle from the handle [rad] in (-pi, pi] and height [m] of points in A."""
    return np.hypot(p_A[:, 0], p_A[:, 1]), np.arctan2(p_A[:, 1], p_A[:, 0]), p_A[:, 2]


def estimate_rim(p_A: np.ndarray) -> RimEstimate:
    """Rim radius, wall and height from the ring of points near the top, the handle's sector left out."""
    rho, theta, h = _cylindrical(p_A)
    ring = (h > RIM_BAND[0]) & (h < RIM_BAND[1]) & (rho < MAX_RIM_RADIUS) & (np.abs(theta) > HANDLE_EXCLUSION)
    if ring.sum() < MIN_RIM_POINTS:
        raise KpamError(ErrorCode.UNREACHABLE, f"no rim points: {int(ring.sum())} of {len(p_A)} cloud points lie within "
                        f"{RIM_BAND} m of top_center along the axis and {MAX_RIM_RADIUS} m of it, away from the handle "
                        f"(need {MIN_RIM_POINTS}): is the rim in view, are the keypoints right?")
    lo, hi = np.percentile(rho[ring], [10.0, 90.0])
    wall_points = ring & (rho > lo - 0.002) & (rho < hi + 0.002)
    return RimEstimate(radius=float((lo + hi) / 2.0), wall=float(np.clip(hi - lo, *WALL_RANGE)),
                       height=float(np.percentile(h[wall_points], 95.0)))


def wall_alignment(p_W: np.ndarray, y_W: np.ndarray) -> float:
    """|cos| between the wall's normal (least-variance direction of the patch) and the opening axis."""
    if len(p_W) < 3:
        return 0.0
    _, _, vt = np.linalg.svd(p_W - p_W.mean(axis=0), full_matrices=False)
    return float(abs(vt[-1] @ y_W))


def _in_box(p_G: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    return np.all(np.abs(p_G - centre) < half, axis=1)


def _candidate_pose(X_WA: np.ndarray, rim: RimEstimate, angle: float, tilt: float = 0.0) -> np.ndarray:
    """X_WG at ``angle`` about the axis: approach along −axis, opening axis radially outwards; turned by
    ``tilt`` [rad] about that opening axis through the pads' centre."""
    radial_A = np.array([np.cos(angle), np.sin(angle), 0.0])
    p_A = rim.radius * radial_A + np.array([0.0, 0.0, rim.height - RIM_DEPTH])
    y, z = radial_A, np.array([0.0, 0.0, -1.0])
    return X_WA @ make_X(np.column_stack([np.cross(y, z), y, z]), p_A) @ make_X(rot_axis_angle([0.0, 1.0, 0.0], tilt))


def plan_mug_grasp(points_W: np.ndarray, keypoints_W: dict[str, np.ndarray], ik: IkSolver | None = None,
                   q_seed: np.ndarray | None = None, seed: int = 0, table_z: float = 0.0,
                   max_candidates: int = 8, precise: str = "", lying_grasp: str = "body") -> list[GraspCandidate]:
    """Antipodal rim grasps and, for a lying mug, body grasps from above (``_body_candidates``), best
    first (at most ``max_candidates`` with IK, all feasible ones without).

    points_W: (N, 3) [m] the mug's cloud in W; keypoints_W: ``top_center``, ``bottom_center``,
    ``handle_center`` in W; table_z: [m] the table plane z = table_z in W; precise: the keypoint the
    task places most precisely (``precise_term``), which replaces the preference for grasps far from
    the handle; lying_grasp: which grasps of a lying mug rank first, "body" (held lying) or "rim" (tilted
    rim grasps too: held so that it can be stood up). KpamError UNREACHABLE, saying why, when no candidate
    survives; INVALID_FIELD for an unknown ``lying_grasp``."""
    if lying_grasp not in LYING_GRASPS:
        raise KpamError(ErrorCode.INVALID_FIELD, f"lying_grasp: {lying_grasp!r} is not one of {list(LYING_GRASPS)}")
    points_W = np.asarray(points_W, float).reshape(-1, 3)
    rng = np.random.default_rng(seed)
    X_WA = _axis_frame(keypoints_W)
    rejected = new_rejections()
    precise_W = precise_point(keypoints_W, precise)
    lying = abs(X_WA[2, 2]) < np.sin(LYING_TILT)
    rim_first = lying and lying_grasp == "rim"
    try:
        feasible, searched = _rim_candidates(points_W, X_WA, rng, table_z, precise_W is not None, rejected,
                                             RIM_TILTS if rim_first else (0.0,))
    except KpamError:
        if not lying:
            raise
        feasible, searched = [], "rim grasp (no rim points)"
    if lying:
        body, body_searched = _body_candidates(points_W, keypoints_W, table_z, rejected, 0.0 if rim_first else BODY_PREFERENCE)
        feasible, searched = feasible + body, f"{searched} or {body_searched}"
    if lying and lying_grasp == "body_or_handle":
        handle, handle_searched = _handle_candidates(points_W, keypoints_W, table_z, rejected)
        axial, axial_searched = _axial_candidates(points_W, keypoints_W, table_z, rejected)
        feasible, searched = feasible + handle + axial, f"{searched} or {handle_searched} or {axial_searched}"
    return best_first(feasible, rejected, searched, ik, q_seed, seed, max_candidates, precise_W)


def _rim_candidates(points_W: np.ndarray, X_WA: np.ndarray, rng: np.random.Generator, table_z: float, precise: bool,
                    rejected: dict[str, int], tilts=(0.0,)) -> tuple[list[Feasible], str]:
    """Feasible rim grasps at N_ANGLES angles about the axis, each at ``tilts``
    [rad] about its opening axis, and what was searched; ``precise``: a precise keypoint is scored, so no
    preference for grasps far from the handle."""
    p_A = apply(inv(X_WA), points_W)
    rim = estimate_rim(p_A)
    rho, theta, h = _cylindrical(p_A)
    step = 2.0 * np.pi / N_ANGLES
    angles = rng.uniform(0.0, step) + step * np.arange(N_ANGLES)
    angles = np.angle(np.exp(1j * angles))  # (-pi, pi]: 0 is the handle
    angles = angles[np.abs(angles) > HANDLE_EXCLUSION]
    feasible = []
    for angle, tilt in itertools.product(angles, tilts):
        X_WG = _candidate_pose(X_WA, rim, angle, tilt)
        sector = np.abs(np.angle(np.exp(1j * (theta - angle)))) < SECTOR_HALF
        fit = fit_fingers(X_WG, points_W, rim.wall, sector, table_z, rejected)
        if fit is None:
            continue
        width_open, between = fit.width_open, fit.between
        patch = sector & (h > rim.height - RIM_DEPTH - PAD_HALF[2]) & (h < rim.height) & (rho < MAX_RIM_RADIUS)
        away = 0.0 if precise else (abs(angle) - HANDLE_EXCLUSION) / (np.pi - HANDLE_EXCLUSION)
        score = away + min(between / (4 * MIN_SUPPORT), 1.0) + wall_alignment(points_W[patch], X_WG[:3, 1])
        feasible.append(Feasible(score, X_WG, width_open, fit.width_narrow))
    tilted = f" x {len(tilts)} tilts" if len(tilts) > 1 else ""
    return feasible, f"rim grasp among {len(angles)} angles{tilted} (rim radius {rim.radius * 1e3:.1f} mm, wall {rim.wall * 1e3:.1f} mm)"


def _lying_ends(keypoints_W: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A lying mug's ``bottom_center`` and ``top_center`` [m] in W, and the unit horizontal direction from one to the
    other."""
    bottom, top = np.asarray(keypoints_W["bottom_center"], float), np.asarray(keypoints_W["top_center"], float)
    axis_h = (top - bottom) * [1.0, 1.0, 0.0]
    return bottom, top, axis_h / np.linalg.norm(axis_h)


def _body_candidates(points_W: np.ndarray, keypoints_W: dict[str, np.ndarray], table_z: float,
                     rejected: dict[str, int], preference: float) -> tuple[list[Feasible], str]:
    """Feasible grasps of a lying mug's body from above (thesis 3.5: lying mugs
    are held across the body, within the stroke): the pads on either side of it, at or BODY_RAISES above
    the axis' height, at BODY_FRACTIONS of the way from the bottom, the hand yawed by BODY_YAWS;
    scored ``preference`` up, less an off-centre cost: BODY_PREFERENCE puts a centred one ahead of every
    rim grasp (a lying mug's rim grasp needs the hand horizontal near the table, and its fingers push the
    mug, which rolls)."""
    bottom, top, axis_h = _lying_ends(keypoints_W)
    z = np.array([0.0, 0.0, -1.0])
    feasible = []
    for fraction, yaw, raise_ in itertools.product(BODY_FRACTIONS, BODY_YAWS, BODY_RAISES):
        x = rot_axis_angle([0.0, 0.0, 1.0], yaw) @ axis_h
        y = np.cross(z, x)
        centre_W = bottom + fraction * (top - bottom)
        X_WG = make_X(np.column_stack([x, y, z]), centre_W + [0.0, 0.0, raise_])
        p_G = apply(inv(X_WG), points_W)
        radius = np.hypot(p_G[:, 1], p_G[:, 2] - raise_)  # [m] from the axis (at z_G = raise_: G's z points down)
        ring = (np.abs(p_G[:, 0]) < PAD_HALF[0]) & (radius < MAX_RIM_RADIUS)  # a slice across the body: often one side seen
        if ring.sum() < MIN_SUPPORT:
            rejected["no wall between the pads"] += 1
            continue
        diameter = 2.0 * float(np.percentile(radius[ring], 90.0))
        slab = ring & (np.abs(p_G[:, 2]) < PAD_HALF[2])
        fit = fit_fingers(X_WG, points_W, diameter, slab, table_z, rejected)
        if fit is None:
            continue
        width_open, between = fit.width_open, fit.between
        sides = slab & (np.abs(p_G[:, 1]) > diameter / 2.0 - BODY_SIDE_BAND)
        off_centre = BODY_OFF_CENTRE_COST * (abs(fraction - 0.5) + raise_ / BODY_RAISES[-1])
        score = (preference + min(between / (4 * MIN_SUPPORT), 1.0) + wall_alignment(points_W[sides], X_WG[:3, 1])
                 - off_centre)
        feasible.append(Feasible(score, X_WG, width_open, fit.width_narrow))
    return feasible, f"lying body grasp among {len(BODY_FRACTIONS) * len(BODY_YAWS) * len(BODY_RAISES)} candidates"


def _handle_candidates(points_W: np.ndarray, keypoints_W: dict[str, np.ndarray], table_z: float,
                       rejected: dict[str, int]) -> tuple[list[Feasible], str]:
    """Feasible grasps of a lying mug's handle loop from above, where the handle points
    within HANDLE_UP_MAX of up (then a body grasp's palm meets it): the approach along the handle towards the axis,
    the pads across the handle's plane HANDLE_GRIP_DEPTH below the loop's top as the cloud shows it, the hand's x
    along the axis either way; scored HANDLE_PREFERENCE up. The mug's mass hangs under the pads (its axis below the
    handle), so it can be turned where it lies."""
    bottom, top, handle = (np.asarray(keypoints_W[k], float) for k in ("bottom_center", "top_center", "handle_center"))
    axis = (top - bottom) / np.linalg.norm(top - bottom)
    out = (handle - bottom) - ((handle - bottom) @ axis) * axis  # from the axis to the handle, across the axis
    reach = float(np.linalg.norm(out))
    out /= reach
    if np.arccos(np.clip(out[2], -1.0, 1.0)) > HANDLE_UP_MAX:
        return [], "handle grasp (the handle does not point up)"
    across = np.cross(axis, out)  # the handle plane's normal: the pads close along it
    p = points_W - bottom
    s, u, v = p @ axis, p @ out, p @ across
    loop = (np.abs(s - (handle - bottom) @ axis) < HANDLE_LOOP_HALF[0]) & (np.abs(v) < HANDLE_LOOP_HALF[1]) & (u > reach)
    if loop.sum() < MIN_SUPPORT:
        rejected["no wall between the pads"] += 1
        return [], "handle grasp (no points of the handle's loop)"
    thickness = float(np.clip(np.subtract(*np.percentile(v[loop], [95.0, 5.0])), *WALL_RANGE))
    centre_W = (bottom + ((handle - bottom) @ axis) * axis + (np.percentile(u[loop], 98.0) - HANDLE_GRIP_DEPTH) * out
                + float(np.median(v[loop])) * across)
    feasible = []
    for x in (axis, -axis):
        X_WG = make_X(np.column_stack([x, np.cross(-out, x), -out]), centre_W)
        fit = fit_fingers(X_WG, points_W, thickness, loop, table_z, rejected)
        if fit is None:
            continue
        width_open, between = fit.width_open, fit.between
        feasible.append(Feasible(HANDLE_PREFERENCE + min(between / (4 * MIN_SUPPORT), 1.0), X_WG, width_open,
                                 fit.width_narrow))
    return feasible, "handle grasp from above"


def _axial_candidates(points_W: np.ndarray, keypoints_W: dict[str, np.ndarray], table_z: float,
                      rejected: dict[str, int]) -> tuple[list[Feasible], str]:
    """Feasible end-to-end grasps of a lying mug from above: the pads close along its axis on the tops of the
    bottom's face and of the rim, AXIAL_DEPTHS below the top of the body as the cloud shows it, centred between the
    ends (the farther of the keypoints' and the cloud's, which may miss the far end), the hand's y along the axis
    either way; scored AXIAL_PREFERENCE up. A mug wider than the stroke, or whose handle keeps a body grasp's palm off
    it, can still be turned where it lies when it is shorter than the stroke; the mug hangs under the pads."""
    bottom, top, axis_h = _lying_ends(keypoints_W)
    across = np.cross([0.0, 0.0, 1.0], axis_h)
    p = points_W - bottom
    s, u = p @ axis_h, p @ across
    strip = np.abs(u) < PAD_HALF[0]  # the points under the pads' footprint, across the axis
    if strip.sum() < MIN_SUPPORT:
        rejected["no wall between the pads"] += 1
        return [], "end-to-end grasp (no points along the axis)"
    ends = (min(0.0, float(np.percentile(s[strip], 1.0))),
            max(float((top - bottom) @ axis_h), float(np.percentile(s[strip], 99.0))))
    middle_W = bottom + 0.5 * (ends[0] + ends[1]) * axis_h
    top_z = float(np.percentile(points_W[strip, 2], 98.0))
    feasible = []
    for depth, y in itertools.product(AXIAL_DEPTHS, (axis_h, -axis_h)):
        centre_W = np.array([middle_W[0], middle_W[1], top_z - depth])
        X_WG = make_X(np.column_stack([np.cross(y, [0.0, 0.0, -1.0]), y, [0.0, 0.0, -1.0]]), centre_W)
        fit = fit_fingers(X_WG, points_W, ends[1] - ends[0], strip, table_z, rejected)
        if fit is None:
            continue
        width_open, between = fit.width_open, fit.between
        feasible.append(Feasible(AXIAL_PREFERENCE + min(between / (4 * MIN_SUPPORT), 1.0), X_WG, width_open,
                                 fit.width_narrow))
    return feasible, f"end-to-end grasp ({(ends[1] - ends[0]) * 1e3:.0f} mm long)"


def precise_point(keypoints_W: dict[str, np.ndarray], precise: str) -> np.ndarray | None:
    """keypoints_W[precise], None for no precise keypoint (""); INVALID_FIELD for an unknown one."""
    if not precise:
        return None
    if precise not in keypoints_W:
        raise KpamError(ErrorCode.INVALID_FIELD, f"precise_keypoint: {precise!r} is not among the keypoints "
                                                 f"{sorted(keypoints_W)}")
    return np.asarray(keypoints_W[precise], float)


def precise_term(X_WG: np.ndarray, p_W: np.ndarray) -> float:
    """PRECISE_WEIGHT for a keypoint p_W on the pads' tangential axis of X_WG, falling linearly with its
    distance to that axis to 0 at PRECISE_LEVER_MAX."""
    p_G = apply(inv(X_WG), p_W[None])[0]
    return PRECISE_WEIGHT * max(0.0, 1.0 - np.hypot(p_G[1], p_G[2]) / PRECISE_LEVER_MAX)


def best_first(feasible: list[Feasible], rejected: dict[str, int], searched: str,
               ik: IkSolver | None, q_seed: np.ndarray | None, seed: int, max_candidates: int,
               precise_W: np.ndarray | None = None) -> list[GraspCandidate]:
    """The feasible grasps best first, each score plus ``precise_term`` of
    ``precise_W`` when given: filtered by IK (``_with_ik``) when ``ik`` is given, else all of them;
    UNREACHABLE naming what was ``searched`` and the rejections when none is."""
    if not feasible:
        raise KpamError(ErrorCode.UNREACHABLE, f"no feasible {searched}: " + ", ".join(f"{k}: {v}" for k, v in rejected.items()))
    if precise_W is not None:
        feasible = [f._replace(score=f.score + precise_term(f.X_WG, precise_W)) for f in feasible]
    feasible.sort(key=lambda f: -f.score)
    return _with_ik(feasible, ik, q_seed, seed, max_candidates) if ik else [
        GraspCandidate(f.X_WG, _pre_grasp(f.X_WG), f.width_open, float(f.score), None, f.settle_G, f.width_narrow)
        for f in feasible]


def new_rejections() -> dict[str, int]:
    """Counts of rejected candidates by reason, for the UNREACHABLE message."""
    return {"no wall between the pads": 0, "fingers hit the cloud": 0, "fingers below the table": 0,
            "pre-grasp near the table": 0}


class Fit(NamedTuple):
    """How a candidate's fingers fit (``fit_fingers``)."""

    width_open: float  # [m] the widest opening in PAD_CLEARANCES whose open fingers miss the cloud
    between: int  # wall points between the pads at it
    p_G: np.ndarray  # (N, 3) [m] the cloud in G
    width_narrow: float  # [m] the narrowest such opening (a fixture beside the object may leave room for it only)


def fit_fingers(X_WG: np.ndarray, points_W: np.ndarray, wall: float, mask: np.ndarray, table_z: float,
                rejected: dict[str, int]) -> Fit | None:
    """For a candidate X_WG: the opening widths whose open fingers miss the cloud (``_open_widths``), the
    wall points between the pads and the cloud in G; None, counted in ``rejected``, when there is no
    such width, a gripper box corner is within TABLE_MARGIN of the table, or at the pre-grasp within
    PRE_GRASP_TABLE_MARGIN (a tilted approach can rise from below: the hand at its start is in the table)."""
    p_G = apply(inv(X_WG), points_W)
    width_open, between, width_narrow = _open_widths(p_G, wall, mask)
    if width_open is None:
        rejected["no wall between the pads" if between < MIN_SUPPORT else "fingers hit the cloud"] += 1
        return None
    corners_W = apply(X_WG, gripper_corners_G(width_open))
    if corners_W[:, 2].min() < table_z + TABLE_MARGIN:
        rejected["fingers below the table"] += 1
        return None
    if apply(_pre_grasp(X_WG), gripper_corners_G(width_open))[:, 2].min() < table_z + PRE_GRASP_TABLE_MARGIN:
        rejected["pre-grasp near the table"] += 1
        return None
    return Fit(width_open, between, p_G, width_narrow)


def _open_widths(p_G: np.ndarray, wall: float, region: np.ndarray) -> tuple[float | None, int, float]:
    """The widest opening in PAD_CLEARANCES around a ``wall`` [m] thick whose fingers miss the cloud
    (p_G, in G), or None; the points of ``region`` (a mask of p_G) between the pads (within the
    pad's footprint) at it; and the narrowest such opening that keeps MIN_SUPPORT points between the pads (the
    narrower ones' fingers sit on the same footprint, so the table checks of the widest hold for them)."""
    pad_region = (np.abs(p_G[:, 0]) < PAD_HALF[0]) & (np.abs(p_G[:, 2]) < PAD_HALF[2]) & region
    width_open, between_open, width_narrow = None, 0, 0.0
    for clearance in PAD_CLEARANCES:
        width = min(wall + 2.0 * clearance, GRIPPER_WIDTH_MAX)
        between = int((pad_region & (np.abs(p_G[:, 1]) < width / 2.0 - COLLISION_MARGIN)).sum())
        if between < MIN_SUPPORT:
            break
        if not any(_in_box(p_G, c, hh + COLLISION_MARGIN).any() for c, hh in gripper_boxes_G(width)):
            if width_open is None:
                width_open, between_open = width, between
            width_narrow = width
    if width_open is None:
        return None, between, 0.0
    return width_open, between_open, width_narrow


def _pre_grasp(X_WG: np.ndarray) -> np.ndarray:
    """X_WG_pre: PRE_GRASP_DISTANCE back along the approach of X_WG."""
    return X_WG @ make_X(p=np.array([0.0, 0.0, -PRE_GRASP_DISTANCE]))


def _with_ik(feasible: list[Feasible], ik: IkSolver, q_seed: np.ndarray | None, seed: int,
            max_candidates: int) -> list[GraspCandidate]:
    """The first ``max_candidates`` feasible grasps whose pre-grasp and grasp poses both have IK."""
    out = []
    for f in feasible:
        X_WG_pre = _pre_grasp(f.X_WG)
        try:
            q_pre = ik.solve(X_WG_pre, q_seed=q_seed, restarts=IK_RESTARTS, seed=seed).q
            q = ik.solve(f.X_WG, q_seed=q_pre, restarts=IK_RESTARTS, seed=seed).q
        except KpamError:
            continue
        out.append(GraspCandidate(f.X_WG, X_WG_pre, f.width_open, float(f.score), q, f.settle_G, f.width_narrow))
        if len(out) == max_candidates:
            break
    if not out:
        raise KpamError(ErrorCode.UNREACHABLE, f"all {len(feasible)} feasible grasps are unreachable "
                        "(no IK for the pre-grasp or the grasp)")
    return out
