"""Whether the episode believes its place succeeded, from its own sensing (no ground truth).

The object is taken to have moved rigidly with the gripper from the grasp to the release
(``X_move`` = X_WG_release X_WG_grasp⁻¹, both measured). Where it was put, two checks:
1. the task's success checks hold for the planned-on keypoints moved by ``X_move`` (an insertion
   search can release beyond what the task accepts);
2. a wrist-camera look at the moved keypoints (straight up LOOK_LIFT, then an aimed view as perception's,
   a move that fails leaves the place unverified) shows depth where the
   moved cloud says the object is: of the moved cloud's points in view and in the sensor's range,
   those whose measured depth is within DEPTH_TOL of the predicted one confirm it, those seen farther
   contradict it (the camera sees past where the object should be); nearer ones are hidden and pixels
   with no depth (grazing walls, edges) say nothing. The place is believed when at least MIN_CONFIRMED
   of the counted points confirm it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.camera import in_image, project
from common.geometry import apply, make_X
from common.messages import PathKind
from common.robot.model import WRIST_CAMERA
from services.episodes.toolkit import IMAGE_SIZE, EpisodeFailed

DEPTH_TOL = 0.04  # [m] measured vs predicted depth of a moved cloud point that confirms it: the thesis's 4 cm of a
# failed place (a hanging mug swings on the peg after release)
LOOK_BACK = 0.25  # [m] further back along the approach from the retreat: the camera then sees the place from ~0.45 m
LOOK_LIFT = 0.15  # [m] straight up from the retreat before an aimed look's joint move (it swings clear of the fixture)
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
    """(fraction of the counted points that the depth image confirms, how many were counted)."""
    h, w = depth.shape
    uvz = project(K, X_WC, points_W)
    keep = in_image(uvz, w, h) & (uvz[:, 2] > SENSOR_RANGE[0]) & (uvz[:, 2] < SENSOR_RANGE[1])
    u, v, z = uvz[keep].T
    measured = depth[np.rint(v).astype(int), np.rint(u).astype(int)]
    confirms = np.abs(measured - z) <= DEPTH_TOL
    contradicts = measured > z + DEPTH_TOL
    counted = int(confirms.sum() + contradicts.sum())
    return (float(confirms.sum()) / counted if counted else float("nan")), counted


def believe_placed(ep, X_GC: np.ndarray, X_move: np.ndarray, keypoints_W: dict[str, np.ndarray],
                   points_W: np.ndarray) -> Belief:
    """The belief after a release (``ep``: the pick-and-place episode's state; it moves the arm to look)."""
    moved_W = {k: apply(X_move, p) for k, p in keypoints_W.items()}
    failed = ep.task.failed_checks(moved_W)
    if failed:
        return Belief(False, f"released where the task's checks fail: {', '.join(failed)}")
    try:
        frame = _look(ep, X_GC, moved_W)
    except EpisodeFailed as exc:
        return Belief(True, f"the checks hold where it was released; the look failed ({exc.reason})")
    if frame is None:
        return Belief(True, "the checks hold where it was released; no view of the place is reachable to confirm it")
    cloud_W = apply(X_move, points_W[::max(1, int(np.ceil(len(points_W) / MAX_POINTS)))])
    fraction, counted = depth_agreement(cloud_W, frame.depth, frame.K, frame.X_WC)
    if counted < MIN_COUNTED:
        return Belief(True, f"the checks hold where it was released; the look counts only {counted} points", fraction)
    seen = f"the look confirms {fraction:.0%} of {counted} points of the object where it was released"
    return Belief(fraction >= MIN_CONFIRMED, seen, fraction)


def _look(ep, X_GC: np.ndarray, keypoints_W: dict[str, np.ndarray]):
    """A frame of the place: straight back along the approach axis LOOK_BACK more (the camera looks along it,
    so the place is in the middle of the image), or where that line has no path, straight up LOOK_LIFT and
    an aimed view of ``keypoints_W``; None where no view is reachable."""
    try:
        ep.move(ep.X_WG @ make_X(p=[0.0, 0.0, -LOOK_BACK]), PathKind.CARTESIAN, "belief look", "execution")
        return ep.stack.render(ep.world_id, WRIST_CAMERA, *IMAGE_SIZE)
    except EpisodeFailed as exc:
        if exc.category != "planning":
            raise
    X_WG_up = ep.X_WG.copy()
    X_WG_up[2, 3] += LOOK_LIFT
    try:
        ep.move(X_WG_up, PathKind.CARTESIAN, "belief lift", "execution")
    except EpisodeFailed as exc:
        if exc.category != "planning":
            raise
    path = next(ep.aimed_paths(X_GC, keypoints_W, 1), None)
    return None if path is None else ep.view(path, "belief look")
