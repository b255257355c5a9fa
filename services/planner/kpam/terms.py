"""Costs and constraints on keypoints under T_action (thesis eqs. 3.1-3.7 and 5.4-5.6).

A term is built for one request: it holds indices into the request's keypoint stack and its
targets in the world frame W. At a ``PoseEval`` it gives its cost and gradient, its equality
rows (= 0) and inequality rows (>= 0) with their Jacobians (d/dx, x the 6-vector of ``pose``),
the residuals it reports [m or rad] and whether it holds within its tolerance (None: a pure cost).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from common.geometry import inv, make_X
from services.planner.kpam.pose import PoseEval, log_so3, right_jacobian_inv

_NONE = (np.zeros(0), np.zeros((0, 6)))
CONSTRAINT_WEIGHT = 100.0  # weight of a constraint's points and axes in the initial guess


@dataclass(frozen=True)
class Anchors:
    """What a term says about the initial guess: point pairs (p_W -> target), direction pairs, or a whole pose."""

    p_W: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    target_W: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    point_weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    v_W: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    target_v_W: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    direction_weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    T_action: np.ndarray | None = None  # a transform that meets the term exactly


class Term:
    """Base class: a term contributes nothing unless it overrides a method."""

    name: str

    def cost(self, ev: PoseEval) -> tuple[float, np.ndarray]:
        return 0.0, np.zeros(6)

    def equality(self, ev: PoseEval) -> tuple[np.ndarray, np.ndarray]:
        return _NONE

    def inequality(self, ev: PoseEval) -> tuple[np.ndarray, np.ndarray]:
        return _NONE

    def residuals(self, ev: PoseEval) -> dict[str, float]:
        raise NotImplementedError

    def satisfied(self, ev: PoseEval) -> bool | None:
        return None

    def anchors(self, p_W: np.ndarray) -> Anchors:
        return Anchors()


@dataclass(frozen=True)
class PointTarget(Term):
    """(3.1) T p_i = target, an equality within ``tolerance`` [m]; residual |T p_i - target| [m]."""

    name: str
    index: int
    target_W: np.ndarray
    tolerance: float

    def equality(self, ev):
        return ev.q_W[self.index] - self.target_W, ev.J[self.index]

    def residuals(self, ev):
        return {self.name: float(np.linalg.norm(ev.q_W[self.index] - self.target_W))}

    def satisfied(self, ev):
        return self.residuals(ev)[self.name] <= self.tolerance

    def anchors(self, p_W):
        return Anchors(p_W[[self.index]], self.target_W[None], np.array([CONSTRAINT_WEIGHT]))


@dataclass(frozen=True)
class AxisAlignment(Term):
    """(3.2, 3.3) the axis v = (p_to - p_from)/|p_to - p_from| turned onto ``axis_W``.

    Cost weight (1 - <axis, R v>)^2; with a ``tolerance`` [rad] also the equality (5.5) that R v has
    no component across the axis. Residual: the angle between R v and the axis [rad].
    """

    name: str
    index_from: int
    index_to: int
    axis_W: np.ndarray  # unit
    weight: float
    tolerance: float | None

    def _axis(self, ev):
        d = ev.q_W[self.index_to] - ev.q_W[self.index_from]
        length = np.linalg.norm(d)
        v = d / length
        Jv = (np.eye(3) - np.outer(v, v)) / length @ (ev.J[self.index_to] - ev.J[self.index_from])
        return v, Jv

    def cost(self, ev):
        v, Jv = self._axis(ev)
        gap = 1.0 - self.axis_W @ v
        return self.weight * gap**2, -2.0 * self.weight * gap * (self.axis_W @ Jv)

    def equality(self, ev):
        if self.tolerance is None:
            return _NONE
        v, Jv = self._axis(ev)
        return self._across @ v, self._across @ Jv

    @cached_property
    def _across(self) -> np.ndarray:
        """(2, 3): two unit rows orthogonal to the axis and to each other."""
        helper = np.eye(3)[int(np.argmin(np.abs(self.axis_W)))]
        e1 = np.cross(self.axis_W, helper)
        e1 /= np.linalg.norm(e1)
        return np.stack([e1, np.cross(self.axis_W, e1)])

    def residuals(self, ev):
        v, _ = self._axis(ev)
        return {self.name: float(np.arccos(np.clip(self.axis_W @ v, -1.0, 1.0)))}

    def satisfied(self, ev):
        return None if self.tolerance is None else self.residuals(ev)[self.name] <= self.tolerance

    def anchors(self, p_W):
        d = p_W[self.index_to] - p_W[self.index_from]
        return Anchors(v_W=(d / np.linalg.norm(d))[None], target_v_W=self.axis_W[None],
                       direction_weights=np.array([CONSTRAINT_WEIGHT if self.tolerance is not None else self.weight]))


@dataclass(frozen=True)
class KeypointL2(Term):
    """(3.5) weight * sum_i |T p_i - target_i|^2; residual: the largest |T p_i - target_i| [m]."""

    name: str
    indices: np.ndarray  # (k,)
    targets_W: np.ndarray  # (k, 3)
    weight: float

    def cost(self, ev):
        e = ev.q_W[self.indices] - self.targets_W
        return self.weight * float(np.sum(e * e)), 2.0 * self.weight * np.einsum("ki,kij->j", e, ev.J[self.indices])

    def residuals(self, ev):
        return {self.name: float(np.linalg.norm(ev.q_W[self.indices] - self.targets_W, axis=1).max())}

    def anchors(self, p_W):
        return Anchors(p_W[self.indices], self.targets_W, np.full(len(self.indices), self.weight))


@dataclass(frozen=True)
class HalfSpace(Term):
    """(3.6) <n, T p_i> <= b for every listed keypoint; residual: the largest violation [m] (0 inside)."""

    name: str
    indices: np.ndarray
    normal_W: np.ndarray  # unit
    offset: float  # [m] b in W
    tolerance: float

    def inequality(self, ev):
        return self.offset - ev.q_W[self.indices] @ self.normal_W, -np.einsum("i,kij->kj", self.normal_W, ev.J[self.indices])

    def residuals(self, ev):
        return {self.name: max(0.0, float((ev.q_W[self.indices] @ self.normal_W - self.offset).max()))}

    def satisfied(self, ev):
        return self.residuals(ev)[self.name] <= self.tolerance


@dataclass(frozen=True)
class PointToPlane(Term):
    """(3.7) weight * sum_i (<n, T p_i> - b)^2; residual: the largest |<n, T p_i> - b| [m]."""

    name: str
    indices: np.ndarray
    normal_W: np.ndarray  # unit
    offset: float  # [m]
    weight: float

    def cost(self, ev):
        d = ev.q_W[self.indices] @ self.normal_W - self.offset
        return self.weight * float(d @ d), 2.0 * self.weight * (d @ np.einsum("i,kij->kj", self.normal_W, ev.J[self.indices]))

    def residuals(self, ev):
        return {self.name: float(np.abs(ev.q_W[self.indices] @ self.normal_W - self.offset).max())}


@dataclass(frozen=True)
class OrientedTarget(Term):
    """(5.4-5.6) an oriented keypoint frame K reaches the target frame: T X_WK = X_WT.

    Equalities: T p_K - p_T (3) and Log(R_T^T R_action R_WK) (3). Residuals: ``name`` the position
    error [m] and ``name.rotation`` the angle [rad], each within its tolerance.
    """

    name: str
    index: int  # of the frame's origin in the keypoint stack
    R_WK: np.ndarray
    X_WT: np.ndarray
    tolerance: float  # [m]
    rot_tolerance: float  # [rad]

    def _rotation(self, ev):
        M = ev.R_action @ self.R_WK
        r = log_so3(self.X_WT[:3, :3].T @ M)
        J = np.zeros((3, 6))
        J[:, 3:] = right_jacobian_inv(r) @ M.T @ ev.Jl
        return r, J

    def equality(self, ev):
        r, Jr = self._rotation(ev)
        return np.concatenate([ev.q_W[self.index] - self.X_WT[:3, 3], r]), np.vstack([ev.J[self.index], Jr])

    def residuals(self, ev):
        r, _ = self._rotation(ev)
        return {self.name: float(np.linalg.norm(ev.q_W[self.index] - self.X_WT[:3, 3])),
                f"{self.name}.rotation": float(np.linalg.norm(r))}

    def satisfied(self, ev):
        res = self.residuals(ev)
        return res[self.name] <= self.tolerance and res[f"{self.name}.rotation"] <= self.rot_tolerance

    def anchors(self, p_W):
        return Anchors(T_action=self.X_WT @ inv(make_X(self.R_WK, p_W[self.index])))
