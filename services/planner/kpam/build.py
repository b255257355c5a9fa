"""A task's kPAM terms (``common.tasks.kpam_spec``) -> solver terms for one request's keypoints and fixture frames."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.geometry import apply
from common.tasks.kpam_spec import (
    AxisAlignmentSpec,
    KeypointL2Spec,
    OrientedTargetSpec,
    PlaneSpec,
    PointTargetSpec,
    TaskSpec,
    TermKind,
    TermSpec,
    fixture_frame,
)
from common.tasks.toml_table import MIN_NORM, invalid
from services.planner.kpam.terms import AxisAlignment, HalfSpace, KeypointL2, OrientedTarget, PointTarget, PointToPlane, Term


@dataclass(frozen=True)
class Frames:
    """What a spec's terms resolve against: fixture frames, keypoint stack indices, oriented rotations."""

    X_WF: dict[str, np.ndarray]
    index: dict[str, int]
    R_WK: dict[str, np.ndarray]
    geometry: np.ndarray  # stack indices of the object's geometry points

def _term(spec: TermSpec, frames: Frames) -> Term:
    X_WF = fixture_frame(frames.X_WF, spec.frame, spec.path)
    if isinstance(spec, PointTargetSpec):
        return PointTarget(spec.name, frames.index[spec.keypoint], apply(X_WF, spec.target_F), spec.tolerance)
    if isinstance(spec, AxisAlignmentSpec):
        return AxisAlignment(spec.name, frames.index[spec.keypoint_from], frames.index[spec.keypoint_to],
                             X_WF[:3, :3] @ spec.axis_F, spec.weight, spec.tolerance)
    if isinstance(spec, KeypointL2Spec):
        return KeypointL2(spec.name, np.array([frames.index[k] for k in spec.keypoint_names]), apply(X_WF, spec.targets_F),
                          spec.weight)
    if isinstance(spec, PlaneSpec):
        n_W = X_WF[:3, :3] @ spec.normal_F
        geometry = spec.kind is TermKind.GEOMETRY_HALF_SPACE
        indices = frames.geometry if geometry else np.array([frames.index[k] for k in spec.keypoint_names])
        term = PointToPlane if spec.kind is TermKind.POINT_TO_PLANE else HalfSpace
        return term(spec.name, indices, n_W, spec.offset + float(n_W @ X_WF[:3, 3]), spec.tolerance_or_weight)
    assert isinstance(spec, OrientedTargetSpec)
    return OrientedTarget(spec.name, frames.index[spec.keypoint], frames.R_WK[spec.keypoint], X_WF @ spec.X_FT,
                          spec.tolerance, spec.rot_tolerance)


def check_keypoints(task: TaskSpec, keypoints_W: dict[str, np.ndarray], X_WK: dict[str, np.ndarray]) -> None:
    """INVALID_FIELD where a keypoint or oriented keypoint that ``task`` reads is missing."""
    for names, given, field in ((task.keypoints, keypoints_W, "keypoints_W"), (task.oriented_keypoints, X_WK, "oriented_keypoints_W")):
        missing = [k for k in names if k not in given]
        if missing:
            raise invalid(field, f"task {task.name!r} needs keypoints {missing}, got {sorted(given)}")


def build_terms(task: TaskSpec, keypoints_W: dict[str, np.ndarray], X_WK: dict[str, np.ndarray],
                X_WF: dict[str, np.ndarray], geometry_W: np.ndarray | None = None) -> tuple[list[Term], np.ndarray]:
    """The terms for one request and the point stack (N, 3) [m] they index: the keypoints, the oriented origins,
    then the object's geometry points (its convex hull's vertices). Without ``geometry_W`` the task's geometry terms
    are left out (a pipeline that knows no geometry cannot state them)."""
    check_keypoints(task, keypoints_W, X_WK)
    p_W = np.array([keypoints_W[k] for k in task.keypoints] + [X_WK[k][:3, 3] for k in task.oriented_keypoints], dtype=float)
    n_kp = len(p_W)
    if geometry_W is not None:
        p_W = np.vstack([p_W, geometry_W])
    frames = Frames(X_WF, {k: i for i, k in enumerate(task.keypoints + task.oriented_keypoints)},
                    {k: X_WK[k][:3, :3] for k in task.oriented_keypoints}, np.arange(n_kp, len(p_W)))
    for spec in task.terms:
        if isinstance(spec, AxisAlignmentSpec):
            gap = np.linalg.norm(p_W[frames.index[spec.keypoint_to]] - p_W[frames.index[spec.keypoint_from]])
            if gap < MIN_NORM:
                raise invalid("keypoints_W", f"{spec.keypoint_from!r} and {spec.keypoint_to!r} coincide, so the axis of "
                              f"{spec.name!r} is undefined; check the keypoint detections")
    specs = tuple(s for s in task.terms if geometry_W is not None or s.kind is not TermKind.GEOMETRY_HALF_SPACE)
    terms = [_term(spec, frames) for spec in specs]
    _check_point_targets(terms, specs)
    return terms, p_W


def _check_point_targets(terms: list[Term], specs: tuple[TermSpec, ...]) -> None:
    """Two point targets on one keypoint must agree within their tolerances."""
    seen: dict[int, tuple[PointTarget, TermSpec]] = {}
    for term, spec in zip(terms, specs):
        if isinstance(term, PointTarget):
            if term.index in seen:
                other, other_spec = seen[term.index]
                gap = np.linalg.norm(term.target_W - other.target_W)
                if gap > term.tolerance + other.tolerance:
                    raise invalid(f"{spec.path}.target", f"contradicts {other_spec.path} ({other.name!r}): both put "
                                  f"{spec.keypoints()[0]!r} on targets {gap:.4g} m apart; drop one or make it a keypoint_l2 cost")
            seen[term.index] = (term, spec)
