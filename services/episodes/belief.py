"""Whether the episode believes its place succeeded, from its own sensing (no ground truth).

The object is taken to have moved rigidly with the gripper from the grasp to the release, as it hangs in the pads
(``X_move`` = X_WG_release X_WG_held⁻¹: both measured, the grasp less its expected settle). A wrist-camera look at
the moved keypoints (straight back along the approach axis; where that has no path, up and an aimed view as perception's) checks that the depth shows the object where the moved cloud says it is: of the moved
cloud's points in view and in the sensor's range, those whose measured depth is within DEPTH_TOL of the
predicted one confirm it, and so do those past which the camera sees another part of the cloud (into a
mug, its inside bottom); those seen farther otherwise contradict it (the camera sees past where the object
should be); nearer ones are hidden and pixels with no depth (grazing walls, edges) say nothing. The place is
believed when at least MIN_CONFIRMED of the counted points confirm it, in the frame where the depth has
stopped changing (at most 1 s: a placed object tips or swings); a look that cannot be made believes the
release. (The task's checks on the moved planned-on keypoints were tried too and dropped:
a mug set on the shelf with its bottom lower than detected presses the arm up at the release, and the
moved bottom then reads above the board: 4 of 8 lying successes believed failed.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scipy.spatial import cKDTree

from common.camera import back_project, in_image, project
from common.geometry import apply, make_X
from common.messages import PathKind
from services.episodes.toolkit import EpisodeFailed, unless_unreachable

DEPTH_TOL = 0.04  # [m] measured vs predicted depth of a moved cloud point that confirms it: the thesis's 4 cm of a
# failed place (a hanging mug swings on the peg after release)
LOOK_BACK = 0.25  # [m] further back along the approach from the retreat: the camera then sees the place from ~0.45 m
LOOK_LIFT = 0.15  # [m] straight up from the retreat before an aimed look's joint move (it swings clear of the fixture)
NEAR_TOL = DEPTH_TOL  # [m] a surface seen past a point this near another point of the cloud is the object's (at 1 cm
# instead, 3 of 8 lying successes were believed failed and no failure more was caught)
MIN_CONFIRMED = 0.5  # [-] fraction of the counted points
MIN_COUNTED = 30  # counted points below which the look says nothing
MAX_POINTS = 3000  # of the moved cloud checked (a fixed stride)
SENSOR_RANGE = (0.35, 1.4)  # [m] where the wrist camera measures depth at all


@dataclass(frozen=True)
class Belief:
    success: bool
    reason: str
    confirmed: float = float("nan")  # [-] the look's fraction of confirming points (nan: no look)


def depth_agreement(points_W: np.ndarray, depth: np.ndarray, K: np.ndarray, X_WC: np.ndarray) -> tuple[float, int]:
    """(fraction of the counted points that the depth image confirms, how many were counted). A point is
    confirmed where its pixel's depth is within DEPTH_TOL of its own, or where the surface seen there lies
    within NEAR_TOL of another of the points (looking into a mug, past a wall point, at its inside
    bottom); contradicted where the surface seen lies farther and near none of them."""
    h, w = depth.shape
    uvz = project(K, X_WC, points_W)
    keep = in_image(uvz, w, h) & (uvz[:, 2] > SENSOR_RANGE[0]) & (uvz[:, 2] < SENSOR_RANGE[1])
    u, v = np.rint(uvz[keep, :2]).T.astype(int)
    z = uvz[keep, 2]
    measured = depth[v, u]
    confirms = np.abs(measured - z) <= DEPTH_TOL
    farther = measured > z + DEPTH_TOL
    if farther.any():
        seen_W = back_project(K, X_WC, np.column_stack([u[farther], v[farther], measured[farther]]))
        near = cKDTree(points_W).query(seen_W, k=1, distance_upper_bound=NEAR_TOL)[0] <= NEAR_TOL
        confirms[np.flatnonzero(farther)[near]] = True
        farther[np.flatnonzero(farther)[near]] = False
    counted = int(confirms.sum() + farther.sum())
    return (float(confirms.sum()) / counted if counted else float("nan")), counted


def believe_placed(ep, X_move: np.ndarray, keypoints_W: dict[str, np.ndarray], points_W: np.ndarray) -> Belief:
    """The belief after a release (``ep``: the pick-and-place episode's state; it moves the arm to look)."""
    moved_W = {k: apply(X_move, p) for k, p in keypoints_W.items()}
    try:
        looked = _look(ep, moved_W)
    except EpisodeFailed as exc:
        ep.settle()
        return Belief(True, f"released as planned; the look failed ({exc.reason})")
    frame = ep.settle()  # until what was released is at rest, seen from where the look ended
    if not looked:
        return Belief(True, "released as planned; no view of the place is reachable to confirm it")
    cloud_W = apply(X_move, points_W[::max(1, int(np.ceil(len(points_W) / MAX_POINTS)))])
    fraction, counted = depth_agreement(cloud_W, frame.depth, frame.K, frame.X_WC)
    if counted < MIN_COUNTED:
        return Belief(True, f"released as planned; the look counts only {counted} points", fraction)
    seen = f"the look confirms {fraction:.0%} of {counted} points of the object where it was released"
    return Belief(fraction >= MIN_CONFIRMED, seen, fraction)


def _look(ep, keypoints_W: dict[str, np.ndarray]) -> bool:
    """Move the wrist camera to see the place: straight back along the approach axis LOOK_BACK more (away
    from what was released; the camera looks along the axis, so the place is in the middle of the image), or
    where that line has no path, straight up LOOK_LIFT and an aimed view of ``keypoints_W`` (a joint move:
    nothing checks it for collisions yet). False where neither is reachable."""
    if unless_unreachable(ep.move, ep.X_WG @ make_X(p=[0.0, 0.0, -LOOK_BACK]), PathKind.CARTESIAN, "belief look",
                          "execution") is not None:
        return True
    X_WG_up = ep.X_WG.copy()
    X_WG_up[2, 3] += LOOK_LIFT
    unless_unreachable(ep.move, X_WG_up, PathKind.CARTESIAN, "belief lift", "execution")
    path = next(ep.aimed_paths(keypoints_W, 1), None)
    if path is None:
        return False
    ep.follow(path, "belief look", "execution")
    return True
