"""The iiwa 14 + WSG 50 robot model: file, published limits, camera intrinsics, joint impedance."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the constants are imported by the messages: keep MuJoCo and placo out of that import
    import mujoco
    import placo

MJCF_PATH = Path(__file__).with_name("iiwa14_wsg50.xml")

ARM_JOINTS: tuple[str, ...] = tuple(f"iiwa_joint_{i}" for i in range(1, 8))
FINGER_JOINTS: tuple[str, str] = ("wsg_left", "wsg_right")

# Joint limits, velocity and torque limits: KUKA LBR iiwa 14 R820 data sheet, as in Drake's
# iiwa14_no_collision.urdf.
Q_MAX = np.radians([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])  # [rad]
Q_MIN = -Q_MAX  # [rad]
DQ_MAX = np.radians([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])  # [rad/s]
TAU_MAX = np.array([320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0])  # [N m]
# Not published: conservative values for trajectory generation (our choice).
DDQ_MAX = np.full(7, 4.0)  # [rad/s^2]
DDDQ_MAX = np.full(7, 20.0)  # [rad/s^3]

# Gripper pointing straight down (G's +z = world -z) at X_WG.translation = (0.5, 0, 0.35) [m],
# opening axis along world y; solved in the arm's vertical plane (q1 = q3 = q5 = q7 = 0).
Q_HOME = np.array([0.0, 0.323445, 0.0, -1.659472, 0.0, 1.158676, 0.0])  # [rad]

# Schunk WSG 50 data sheet: stroke 110 mm (55 mm per finger), grip force up to 80 N; we cap it at
# the finger servos' force range.
GRIPPER_WIDTH_MAX = 0.110  # [m] between the pads
GRIPPER_FORCE_MAX = 60.0  # [N] per finger
# Finger target ramp (the WSG 50 moves at up to 0.42 m/s; slower here because a light finger sent
# straight to "closed" tunnels through thin walls, LIBRARIES.md).
GRIPPER_SPEED = 0.1  # [m/s] of the width

TCP_SITE = "tcp"
WRIST_CAMERA = "wrist_camera"

# Joint-impedance gains for the simulated KUKA controller (our tuning, not published).
KP_ARM = np.array([1500.0, 1500.0, 1000.0, 1000.0, 300.0, 150.0, 50.0])  # [N m/rad]
KD_ARM = np.array([80.0, 80.0, 55.0, 55.0, 25.0, 12.0, 6.0])  # [N m s/rad]


def camera_intrinsics(width: int, height: int, fovy_deg: float) -> np.ndarray:
    """Pinhole K (3, 3) [px] of a MuJoCo camera with vertical field of view `fovy_deg`.

    Square pixels; pixel (u, v) has its centre at (u, v), so the optical centre is at
    ((width - 1) / 2, (height - 1) / 2). At 640x480 and 49.134 deg this is the Primesense
    Carmine's fx = fy = 525, cx = 319.5, cy = 239.5.
    """
    f = 0.5 * height / np.tan(np.radians(fovy_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def load_placo_robot() -> placo.RobotWrapper:
    """The robot as a placo.RobotWrapper, collisions not loaded.

    placo adds a floating base: solver users must call `solver.mask_fbase(True)`. Its link frames
    and `tcp` match MuJoCo's to 1e-6 m (tests/test_robot_model.py). placo prints a line on loading.
    """
    import placo

    return placo.RobotWrapper(str(MJCF_PATH), placo.Flags.mjcf | placo.Flags.ignore_collisions)


@dataclass(frozen=True)
class ArmIndices:
    """Where the arm lives inside a (possibly larger) compiled MuJoCo model."""

    qpos: np.ndarray | slice  # qpos addresses of ARM_JOINTS
    dof: np.ndarray | slice  # qvel / qfrc addresses of ARM_JOINTS
    actuator: np.ndarray | slice  # actuator ids of the arm motors (named like the joints)
    finger_actuator: np.ndarray | slice  # actuator ids of wsg_left, wsg_right
    finger_qpos: np.ndarray | slice  # qpos addresses of FINGER_JOINTS

    @staticmethod
    def of(model: mujoco.MjModel) -> ArmIndices:
        joints = [model.joint(name) for name in ARM_JOINTS]
        return ArmIndices(
            qpos=_contiguous(np.array([j.qposadr[0] for j in joints])),
            dof=_contiguous(np.array([j.dofadr[0] for j in joints])),
            actuator=_contiguous(np.array([model.actuator(name).id for name in ARM_JOINTS])),
            finger_actuator=_contiguous(np.array([model.actuator(name).id for name in FINGER_JOINTS])),
            finger_qpos=_contiguous(np.array([model.joint(name).qposadr[0] for name in FINGER_JOINTS])),
        )


def _contiguous(index: np.ndarray) -> np.ndarray | slice:
    """A slice when the addresses are consecutive: views instead of copies in the physics loop."""
    if np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        return slice(int(index[0]), int(index[0]) + len(index))
    return index


def joint_impedance_torque(
    data: mujoco.MjData,
    arm: ArmIndices,
    q_des: np.ndarray,
    dq_des: np.ndarray | None = None,
    kp: np.ndarray = KP_ARM,
    kd: np.ndarray = KD_ARM,
) -> np.ndarray:
    """Arm torques [N m]: PD on joint error plus gravity/Coriolis compensation (`qfrc_bias`), for the
    MJCF's torque motors as loaded (tests/raw_grasp.py); the simulator's worlds run this servo as
    MuJoCo actuators instead (services/simulator/scene_builder.py).

    Needs `data.qfrc_bias` from the current state (any mj_step/mj_forward leaves it there);
    clipped to TAU_MAX.
    """
    if dq_des is None:
        dq_des = np.zeros(7)
    tau = kp * (q_des - data.qpos[arm.qpos]) + kd * (dq_des - data.qvel[arm.dof])
    return np.clip(tau + data.qfrc_bias[arm.dof], -TAU_MAX, TAU_MAX)
