"""Shared by the raw-MuJoCo grasp tests: a scripted pick with no services, welds or teleporting
after the start. The arm starts at a placo IK pre-grasp; every motion is joint-impedance PD +
gravity compensation tracking IK waypoints; the fingers are force-limited position servos with
ramped targets."""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from common.robot.model import ArmIndices, joint_impedance_torque
from services.planner.ik import IkSolver

GRIP_FORCE = 40.0  # [N] per finger
FINGER_SPEED = 0.1  # [m/s] finger target ramp (a light finger sent straight to 0 tunnels)
PREGRASP_HEIGHT = 0.10  # [m] above the grasp
LIFT = 0.10  # [m]
HOLD = 2.0  # [s]


def vertical_line(ik: IkSolver, X_WG_from: np.ndarray, dz: float, q_seed: np.ndarray, n: int) -> list:
    """IK solutions along a vertical line of dz [m] from X_WG_from, each seeded by the last."""
    qs = []
    for s in np.linspace(0.0, 1.0, n + 1)[1:]:
        X = X_WG_from.copy()
        X[2, 3] += s * dz
        q_seed = ik.solve(X, q_seed=q_seed).q
        qs.append(q_seed)
    return qs


def grasp_lift_hold(model: mujoco.MjModel, data: mujoco.MjData, X_WG: np.ndarray, open_per_finger: float,
                    ik: IkSolver, seed: int, on_phase: Callable[[str], None]) -> None:
    """Descend onto X_WG, close, lift LIFT and hold HOLD seconds. ``on_phase`` is called with
    "grasped" (fingers closed), "lifted" (lift done) and "hold" (after every hold step)."""
    arm = ArmIndices.of(model)
    X_pre = X_WG.copy()
    X_pre[2, 3] += PREGRASP_HEIGHT
    q_pre = ik.solve(X_pre, seed=seed).q
    descent = vertical_line(ik, X_pre, -PREGRASP_HEIGHT, q_pre, 10)
    lift = vertical_line(ik, X_WG, LIFT, descent[-1], 10)
    finger_qpos = [model.joint(n).qposadr[0] for n in ("wsg_left", "wsg_right")]
    data.qpos[arm.qpos] = q_pre
    data.qpos[finger_qpos] = open_per_finger
    data.ctrl[arm.finger_actuator] = open_per_finger
    model.actuator_forcerange[arm.finger_actuator] = [-GRIP_FORCE, GRIP_FORCE]
    mujoco.mj_forward(model, data)
    dt = model.opt.timestep
    # a World's model runs the servo as MuJoCo actuators (ctrl = q_ref); the bare MJCF has torque motors
    servo = model.actuator_biastype[arm.actuator][0] == mujoco.mjtBias.mjBIAS_AFFINE

    def command(q_des: np.ndarray) -> None:
        data.ctrl[arm.actuator] = q_des if servo else joint_impedance_torque(data, arm, q_des)

    def track(waypoints: list, duration: float, fingers=None) -> None:
        """Track waypoints equally spaced in time, settling in the last 20 %; fingers(t) -> target [m]."""
        path = np.array([data.qpos[arm.qpos].copy(), *waypoints])
        steps = int(duration / dt)
        for k in range(steps):
            s = (len(path) - 1) * min(1.0, k / (0.8 * steps))
            i = min(int(s), len(path) - 2)
            command(path[i] + (s - i) * (path[i + 1] - path[i]))
            if fingers is not None:
                data.ctrl[arm.finger_actuator] = fingers(k * dt)
            mujoco.mj_step(model, data)

    track(descent, 1.5)
    track([descent[-1]], 1.0, fingers=lambda t: max(0.0, open_per_finger - FINGER_SPEED * t))
    on_phase("grasped")
    track(lift, 1.5)
    on_phase("lifted")
    for _ in range(int(HOLD / dt)):
        command(lift[-1])
        mujoco.mj_step(model, data)
        on_phase("hold")
