"""A task file's episode bound to one scene's fixture frames (``ResetReply.fixture_frames``), once per
episode: the approach, the insertion search and the yaw search in W, the success checks and the
placement errors (thesis fig. 3-8: the final distances of the spec's ``point_target`` and
``keypoint_l2`` keypoints to their targets)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.errors import ErrorCode, KpamError
from common.geometry import apply, inv, make_X, rot_axis_angle
from common.tasks import Task, load_task
from common.tasks.episode_spec import AxisWithin, EpisodeSpec, InBox
from common.tasks.kpam_spec import KeypointL2Spec, PointTargetSpec, fixture_frame


@dataclass(frozen=True)
class BoundTask:
    task: Task
    X_WF: dict[str, np.ndarray]  # fixture frames of the scene

    @property
    def name(self) -> str:
        return self.task.name

    @property
    def episode(self) -> EpisodeSpec:
        return self.task.episode

    def frame(self, name: str) -> np.ndarray:
        """X_WF of a fixture site, or the identity for ``world``."""
        return fixture_frame(self.X_WF, name, f"{self.name}.episode")

    def height_over_support(self, p_W: np.ndarray) -> float:
        """[m] the lowest of points ``p_W`` (N, 3) above the support plane (inf without one)."""
        if not self.episode.support_frame:
            return float("inf")
        return float(apply(inv(self.frame(self.episode.support_frame)), p_W)[:, 2].min())

    def approach_shift_W(self) -> np.ndarray:
        """[m] in W from the place pose to the approach pose."""
        return self.frame(self.episode.approach_frame)[:3, :3] @ self.episode.approach_offset_F

    def insertion_offsets_W(self) -> list[np.ndarray]:
        """[m] in W: where a blocked insertion is tried, in turn (the first is zero)."""
        R_WF = self.frame(self.episode.approach_frame)[:3, :3]
        return [R_WF @ p_F for p_F in self.episode.insertion.offsets_F()]

    def insertion_probe_W(self) -> np.ndarray:
        """[m] in W: the engagement probe of an insertion that arrived."""
        return self.frame(self.episode.approach_frame)[:3, :3] @ self.episode.insertion.probe_F

    def yaw_turns(self, T_action: np.ndarray, keypoints_W: dict[str, np.ndarray]) -> list[tuple[np.ndarray, float]]:
        """(T_action turned, the turn [rad]) for each angle of the task's yaw search (none without one),
        about the vertical of its frame through where T_action puts its keypoint."""
        search = self.episode.yaw_search
        if search is None:
            return []
        z_W = self.frame(search.frame)[:3, :3] @ [0.0, 0.0, 1.0]
        pivot_W = apply(T_action, keypoints_W[search.keypoint])
        return [(make_X(p=pivot_W) @ make_X(rot_axis_angle(z_W, a)) @ make_X(p=-pivot_W) @ T_action, a)
                for a in search.angles]

    def holds(self, check: InBox | AxisWithin, keypoints_W: dict[str, np.ndarray]) -> bool:
        X_WF = self.frame(check.frame)
        if isinstance(check, InBox):
            p_F = apply(inv(X_WF), keypoints_W[check.keypoint])
            return bool(np.all(p_F >= check.lo_F) and np.all(p_F <= check.hi_F))
        v_F = X_WF[:3, :3].T @ (keypoints_W[check.keypoint_to] - keypoints_W[check.keypoint_from])
        cos = v_F @ check.axis_F / max(np.linalg.norm(v_F), 1e-12)
        return bool(np.arccos(np.clip(cos, -1.0, 1.0)) <= check.max_angle)

    def failed_checks(self, keypoints_W: dict[str, np.ndarray]) -> list[str]:
        """Names of the success checks that do not hold for these keypoints."""
        return [c.name for c in self.episode.success if not self.holds(c, keypoints_W)]

    def placement_errors(self, keypoints_W: dict[str, np.ndarray]) -> dict[str, float]:
        """[m] per keypoint of the spec's point and L2 targets: distance to its target."""
        out = {}
        for term in self.task.kpam.terms:
            if isinstance(term, PointTargetSpec):
                pairs = [(term.keypoint, term.target_F)]
            elif isinstance(term, KeypointL2Spec):
                pairs = list(zip(term.keypoint_names, term.targets_F))
            else:
                continue
            X = self.frame(term.frame)
            for k, target_F in pairs:
                out[k] = float(np.linalg.norm(keypoints_W[k] - apply(X, target_F)))
        return out


def episode_task(name: str) -> Task:
    """The task ``name`` (``common/tasks``); INVALID_FIELD when it has no ``[episode]`` table."""
    task = load_task(name)
    if task.episode is None:
        raise KpamError(ErrorCode.INVALID_FIELD, f"task {name!r} has no [episode] table: it can be solved, not run")
    return task
