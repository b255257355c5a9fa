"""The episode's only reader of ground truth (``kpam/truth/**``): it scores, and hands nothing back to a
decision, except the declared keypoint oracle of ``given_keypoints``.

- ``snapshot()``: the object's true keypoints once it is at rest, before each attempt's perception
  (the robot does not touch it before the pick), for the keypoint errors;
- ``given_keypoints(offsets)``: the factorised pipeline's perception (thesis 8.2): the true keypoints
  plus the caller's errors, in place of the keypoint network;
- ``outcome(believed)``: between attempts, what the episode would score had it stopped there;
- ``score(result)``: after the episode, the task's success checks and placement errors (also of an
  episode that failed on the way: where it left the object), the last attempt's outcome, and the
  contacts in the moves the pipeline claims collision-free (``collisions``: thesis table 4.3's false
  negatives).
"""

from __future__ import annotations

import numpy as np

from common.messages import ROBOT_BODY_PREFIX

from services.episodes.client import Stack
from services.episodes.task import BoundTask

PLACEMENT_TOL = 0.04  # [m] a placed keypoint farther from its target fails (the thesis's 4 cm, sec. 8.2)
FALLEN_Z = -0.10  # [m] in W: an object with a keypoint below it has fallen off the table (its top at z = 0; no floor)
GRIPPER_BODIES = tuple(ROBOT_BODY_PREFIX + b for b in ("wsg_base", "wsg_finger_left", "wsg_finger_right"))  # what holds the object


def attempt_outcome(placement_errors: dict[str, float], failed_checks: list[str], believed: bool) -> dict:
    """An attempt scored: ``success`` when the task's checks pass and every placed keypoint is within
    PLACEMENT_TOL of its target; the largest placement error [m]; what the episode believed."""
    worst = max(placement_errors.values(), default=float("inf"))
    return {"success": not failed_checks and worst < PLACEMENT_TOL, "max_error_m": round(float(worst), 6),
            "failed_checks": list(failed_checks), "believed": bool(believed)}


class Scorer:
    def __init__(self, stack: Stack, world_id: str, task: BoundTask, object_name: str):
        self.stack, self.world_id, self.task, self.object_name = stack, world_id, task, object_name
        self._keypoints_W: dict[str, np.ndarray] = {}  # the snapshot's true keypoints [m]

    def snapshot(self) -> None:
        self._keypoints_W = self.stack.truth(self.world_id).objects[self.object_name].keypoints_W

    def offsets_W(self, keypoints_W: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """[m] per keypoint planned on: its position minus the snapshot's truth."""
        return {k: np.asarray(p, float) - self._keypoints_W[k] for k, p in keypoints_W.items()}

    def keypoint_errors(self, keypoints_W: dict[str, np.ndarray]) -> dict[str, float]:
        """[m] per keypoint planned on: its distance to the snapshot's truth; none where the object had fallen off
        the table (what was looked at then is not the object, and its distance to it is no perception error)."""
        if min(p[2] for p in self._keypoints_W.values()) < FALLEN_Z:
            return {}
        return {k: float(np.linalg.norm(d)) for k, d in self.offsets_W(keypoints_W).items()}

    def given_keypoints(self, offsets_W: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The snapshot's true keypoints, each plus its offset [m] in ``offsets_W`` (missing: none)."""
        unknown = sorted(set(offsets_W) - set(self._keypoints_W))
        if unknown:
            raise ValueError(f"keypoint offsets for {unknown}: the object's keypoints are {sorted(self._keypoints_W)}")
        return {k: p + np.asarray(offsets_W.get(k, np.zeros(3)), float) for k, p in self._keypoints_W.items()}

    def outcome(self, believed: bool) -> dict:
        """``attempt_outcome`` on the truth now."""
        keypoints_W = self.stack.truth(self.world_id).objects[self.object_name].keypoints_W
        return attempt_outcome(self.task.placement_errors(keypoints_W), self.task.failed_checks(keypoints_W), believed)

    def score(self, result) -> None:
        """The final truth into ``result``: sim_time, placement errors, the failed success checks, and the last
        attempt's outcome appended to ``result.attempt_outcomes``."""
        truth = self.stack.truth(self.world_id)
        keypoints_W = truth.objects[self.object_name].keypoints_W
        result.sim_time = truth.time
        result.placement_errors = self.task.placement_errors(keypoints_W)
        result.failed_checks = self.task.failed_checks(keypoints_W)
        result.collisions = self.collisions(truth, result.claimed_moves)
        result.attempt_outcomes.append(attempt_outcome(result.placement_errors, result.failed_checks, result.believed_success))

    def collisions(self, truth, moves: list[dict]) -> list[dict]:
        """The truth's contacts during ``moves`` (what, t_start, t_end [s], and on a place line the task's
        ``place_contacts``) that a collision-free path must not make: one that began during the move, or a robot
        link's that goes on into it; never the gripper on the object in a move that starts holding it (the grasp it
        carries), nor, on the "place" line, the object on its ``place_contacts`` (where it is set down). One entry
        per move and pair: the first."""
        found = []
        for move in moves:
            t0, t1 = move["t_start"], move["t_end"]
            during = [c for c in truth.contacts if c.t_end >= t0 and c.t_start <= t1]
            holding = any(self._grasp(c) and c.t_start < t0 for c in during)
            seen = set()
            for c in during:
                robot = c.a.startswith(ROBOT_BODY_PREFIX) or c.b.startswith(ROBOT_BODY_PREFIX)
                set_down = move["what"] == "place" and self.object_name in (c.a, c.b) and bool({c.a, c.b} & set(move.get("place_contacts", ())))
                if (c.a, c.b) in seen or (holding and self._grasp(c)) or set_down or not (c.t_start >= t0 or robot):
                    continue
                seen.add((c.a, c.b))
                found.append({"what": move["what"], "a": c.a, "b": c.b, "t": round(max(c.t_start, t0), 4),
                              "depth_mm": round(c.depth_max * 1000, 2)})
        return found

    def _grasp(self, contact) -> bool:
        """A contact of the gripper with the object."""
        pair = {contact.a, contact.b}
        return self.object_name in pair and bool(pair & set(GRIPPER_BODIES))
