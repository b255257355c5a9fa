"""The kPAM optimisation (3.4): min f(T) s.t. g(T) = 0, h(T) <= 0 over T_action in SE(3), by SLSQP.

SLSQP keeps the constraints as constraints (equalities met to ~1e-9 m, inequalities exactly
feasible) where a penalised least-squares fit would trade them against the costs; with six
variables and analytic Jacobians each iteration is a tiny QP. The start is a weighted Wahba /
Kabsch fit of the terms' point and direction pairs (or an oriented target's exact transform),
so that a 180 degree turn (a mug upside down) starts aligned rather than at a saddle.
Equality rows are reduced at the start to an independent set (two point targets on two
keypoints leave the rotation about their line free: 6 rows, rank 5), which SLSQP requires.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from common.errors import ErrorCode, KpamError
from common.geometry import apply, make_X
from services.planner.kpam.pose import Parametrisation, PoseEval
from services.planner.kpam.terms import Term

FTOL = 1e-10  # SLSQP's tolerance on the cost [m^2] (about 10 um of keypoint error) and on the constraint violation
MAX_ITERATIONS = 100
RANK_TOL = 1e-8  # relative singular value below which an equality row is dependent


@dataclass(frozen=True)
class KpamSolution:
    """T_action (4x4, in W: X_WO_goal = T_action X_WO), every term's residuals [m or rad], whether
    each constraint holds within its tolerance, the total cost and SLSQP's iterations and message."""

    T_action: np.ndarray
    residuals: dict[str, float]
    satisfied: dict[str, bool]
    cost: float
    iterations: int
    solve_time_s: float
    message: str


@dataclass(frozen=True)
class _Values:
    cost: float
    grad: np.ndarray
    eq: np.ndarray
    eq_jac: np.ndarray
    ineq: np.ndarray
    ineq_jac: np.ndarray


class _Problem:
    """Every term evaluated once per x (SLSQP asks for cost, gradient and constraints separately)."""

    def __init__(self, terms: list[Term], p_W: np.ndarray, pose: Parametrisation):
        self.terms, self.p_W, self.pose = terms, p_W, pose
        self._key, self._values = None, None  # the last x (its bytes) and its values
        self.reduce = None  # (k, m) projection onto independent equality rows
        A = self.at(np.zeros(6)).eq_jac
        if len(A):
            U, S, _ = np.linalg.svd(A, full_matrices=False)
            self.reduce = U[:, : int(np.sum(S > RANK_TOL * S[0]))].T if S[0] > 0 else np.zeros((0, len(A)))
            self._key = None  # the cached values hold the unreduced rows

    def eval(self, x: np.ndarray) -> PoseEval:
        return self.pose.evaluate(x, self.p_W)

    def at(self, x: np.ndarray) -> _Values:
        key = np.asarray(x, float).tobytes()
        if key == self._key:
            return self._values
        ev = self.eval(x)
        cost, grad = 0.0, np.zeros(6)
        eqs, ineqs = [], []
        for term in self.terms:
            c, g = term.cost(ev)
            cost, grad = cost + c, grad + g
            eqs.append(term.equality(ev))
            ineqs.append(term.inequality(ev))
        eq, eq_jac = np.concatenate([e[0] for e in eqs]), np.vstack([e[1] for e in eqs])
        if self.reduce is not None:
            eq, eq_jac = self.reduce @ eq, self.reduce @ eq_jac
        self._key = key
        self._values = _Values(cost, grad, eq, eq_jac, np.concatenate([i[0] for i in ineqs]), np.vstack([i[1] for i in ineqs]))
        return self._values


def initial_guess(terms: list[Term], p_W: np.ndarray) -> np.ndarray:
    """T_action fitting the terms' anchors: weighted Wahba rotation, then centroid translation."""
    anchors = [term.anchors(p_W) for term in terms]
    for a in anchors:
        if a.T_action is not None:
            return a.T_action
    src, dst, w = (np.concatenate([getattr(a, f) for a in anchors]) for f in ("p_W", "target_W", "point_weights"))
    v, v_dst, wv = (np.concatenate([getattr(a, f) for a in anchors]) for f in ("v_W", "target_v_W", "direction_weights"))
    src_c = w @ src / w.sum() if w.sum() > 0 else p_W.mean(axis=0)
    dst_c = w @ dst / w.sum() if w.sum() > 0 else src_c
    B = (v_dst.T * wv) @ v + ((dst - dst_c).T * w) @ (src - src_c)
    R = np.eye(3)
    if np.abs(B).max() > 0:
        U, _, Vt = np.linalg.svd(B)
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    return make_X(R, dst_c - R @ src_c)


def solve(terms: list[Term], p_W: np.ndarray, allow_infeasible: bool = False) -> KpamSolution:
    """The optimal T_action for the terms on keypoints p_W (N, 3) [m].

    Raises ``UNREACHABLE`` naming the violated constraints unless ``allow_infeasible``.
    """
    start = time.perf_counter()
    X_0 = initial_guess(terms, p_W)
    problem = _Problem(terms, p_W, Parametrisation(X_0, apply(X_0, p_W).mean(axis=0)))
    constraints = []
    v0 = problem.at(np.zeros(6))
    if len(v0.eq):
        constraints.append({"type": "eq", "fun": lambda x: problem.at(x).eq, "jac": lambda x: problem.at(x).eq_jac})
    if len(v0.ineq):
        constraints.append({"type": "ineq", "fun": lambda x: problem.at(x).ineq, "jac": lambda x: problem.at(x).ineq_jac})
    result = minimize(lambda x: problem.at(x).cost, np.zeros(6), jac=lambda x: problem.at(x).grad, method="SLSQP",
                      constraints=constraints, options={"maxiter": MAX_ITERATIONS, "ftol": FTOL})
    ev = problem.eval(result.x)
    residuals: dict[str, float] = {}
    satisfied: dict[str, bool] = {}
    for term in terms:
        residuals.update(term.residuals(ev))
        ok = term.satisfied(ev)
        if ok is not None:
            satisfied[term.name] = ok
    solution = KpamSolution(problem.pose.transform(result.x), residuals, satisfied, float(problem.at(result.x).cost),
                            int(result.nit), time.perf_counter() - start, str(result.message))
    violated = [t for t in terms if satisfied.get(t.name) is False]
    if violated and not allow_infeasible:
        detail = "; ".join(f"{t.name}: " + ", ".join(f"{k} = {v:.3g}" for k, v in t.residuals(ev).items()) + f" (tolerance {_tolerances(t)})"
                           for t in violated)
        raise KpamError(ErrorCode.UNREACHABLE, f"no T_action meets every constraint ({detail}; SLSQP: {result.message}); "
                        "the keypoints cannot satisfy the task as specified: relax a tolerance or make a constraint a cost")
    return solution


def _tolerances(term: Term) -> str:
    return ", ".join(f"{getattr(term, k):.3g}" for k in ("tolerance", "rot_tolerance") if hasattr(term, k))
