"""Inverse kinematics of the gripper frame with placo, restarted from several seeds."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import placo

from common.errors import ErrorCode, KpamError
from common.geometry import pose_error
from common.robot.model import ARM_JOINTS, Q_HOME, Q_MAX, Q_MIN, TCP_SITE, load_placo_robot

MAX_ITERS = 200  # differential-IK iterations per start (about 15 us each)
CHECK_EVERY = 10  # [iterations] between convergence checks


@dataclass(frozen=True)
class IkSolution:
    q: np.ndarray  # [rad]
    pos_err: float  # [m]
    rot_err: float  # [rad]
    restarts_used: int  # 0 when the first start converged


class IkSolver:
    """placo differential IK on the tcp frame; one solver reused across requests (not thread-safe)."""

    def __init__(self):
        self.robot = load_placo_robot()
        self.solver = placo.KinematicsSolver(self.robot)
        self.solver.mask_fbase(True)
        self.task = self.solver.add_frame_task(TCP_SITE, np.eye(4))
        self.task.configure(TCP_SITE, "soft", 1.0, 1.0)
        self.solver.add_regularization_task(1e-6)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """X_WG of the tcp at joint configuration q."""
        self._set_q(q)
        return self.robot.get_T_world_frame(TCP_SITE).copy()

    def _set_q(self, q: np.ndarray) -> None:
        for name, v in zip(ARM_JOINTS, q):
            self.robot.set_joint(name, float(v))
        self.robot.update_kinematics()

    def _q(self) -> np.ndarray:
        return np.array([self.robot.get_joint(n) for n in ARM_JOINTS])

    def _descend(self, X_WG: np.ndarray, q0: np.ndarray, pos_tol: float, rot_tol: float) -> tuple[np.ndarray, float, float]:
        self._set_q(q0)
        self.task.T_world_frame = X_WG
        err = (np.inf, np.inf)
        for it in range(1, MAX_ITERS + 1):
            self.solver.solve(True)
            self.robot.update_kinematics()
            if it % CHECK_EVERY == 0:
                err = pose_error(self.robot.get_T_world_frame(TCP_SITE), X_WG)
                if err[0] <= pos_tol and err[1] <= rot_tol:
                    break
        return self._q(), *err

    def solve(self, X_WG: np.ndarray, q_seed: np.ndarray | None = None, restarts: int = 8, seed: int = 0,
              pos_tol: float = 5e-4, rot_tol: float = 2e-3) -> IkSolution:
        """Start from q_seed (or home), then from random configurations; UNREACHABLE if none converges."""
        rng = np.random.default_rng(seed)
        starts = [Q_HOME if q_seed is None else np.clip(q_seed, Q_MIN, Q_MAX)]
        best = None
        for attempt in range(restarts):
            q0 = starts[0] if attempt == 0 else rng.uniform(Q_MIN * 0.9, Q_MAX * 0.9)
            q, dp, dr = self._descend(X_WG, q0, pos_tol, rot_tol)
            if dp <= pos_tol and dr <= rot_tol and np.all(q >= Q_MIN - 1e-9) and np.all(q <= Q_MAX + 1e-9):
                return IkSolution(np.clip(q, Q_MIN, Q_MAX), dp, dr, attempt)
            if best is None or dp + 0.1 * dr < best[0]:
                best = (dp + 0.1 * dr, dp, dr)
        raise KpamError(
            ErrorCode.UNREACHABLE,
            f"no IK solution within {pos_tol * 1e3:.2g} mm / {np.degrees(rot_tol):.2g} deg after {restarts} starts "
            f"(closest: {best[1] * 1e3:.1f} mm, {np.degrees(best[2]):.1f} deg): is the pose inside the workspace?",
        )
