"""Raw MuJoCo: the arm grasps a random mug by its rim, by friction alone, and lifts it 10 cm.

No services, welds or teleporting: the arm starts at a placo IK pre-grasp, then every motion is
joint-impedance PD + gravity compensation tracking IK waypoints, and the fingers are force-limited
position servos with ramped targets.
"""

import mujoco
import numpy as np
import pytest

from common.objects.fixtures import add_table
from common.objects.mug import add_mug, sample_mug_params
from common.objects.textures import TextureKind, TextureSpec
from common.robot.model import MJCF_PATH, TCP_SITE, ArmIndices, joint_impedance_torque
from services.planner.ik import IkSolver

GRIP_FORCE = 40.0  # [N] per finger
FINGER_SPEED = 0.1  # [m/s] finger target ramp (a light finger sent straight to 0 tunnels)
OPEN_PER_FINGER = 0.022  # [m] pre-grasp opening of each finger
PAD_DEPTH = 0.014  # [m] TCP (pad centre) below the rim
PREGRASP_HEIGHT = 0.10  # [m] above the grasp
LIFT = 0.10  # [m]
HOLD = 2.0  # [s]
SEEDS = range(10)


def _build(seed: int):
    rng = np.random.default_rng(seed)
    params = sample_mug_params(rng)
    spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
    add_table(spec.worldbody)
    yaw = rng.uniform(-np.pi, np.pi)  # [rad] handle direction in the world
    pos = np.array([rng.uniform(0.5, 0.65), rng.uniform(-0.15, 0.15), 0.0])
    add_mug(spec, spec.worldbody, "mug", params, TextureSpec(TextureKind.SOLID, (0.8, 0.8, 0.8)),
            pos=pos, quat=np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]))
    model = spec.compile()
    # Grasp the rim opposite the handle: G's z down, its opening axis y radial.
    radial = -np.array([np.cos(yaw), np.sin(yaw), 0.0])
    r_rim = params.outer_radius(params.height) - params.wall_thickness / 2.0  # [m] mid-wall
    X_WG = np.eye(4)
    X_WG[:3, :3] = np.stack([np.cross(radial, [0.0, 0.0, -1.0]), radial, [0.0, 0.0, -1.0]], axis=1)
    X_WG[:3, 3] = pos + r_rim * radial + [0.0, 0.0, params.height - PAD_DEPTH]
    return model, params, X_WG


def _line(ik: IkSolver, X_WG_from: np.ndarray, dz: float, q_seed: np.ndarray, n: int) -> list:
    """IK solutions along a vertical line of dz [m] from X_WG_from, each seeded by the last."""
    qs = []
    for s in np.linspace(0.0, 1.0, n + 1)[1:]:
        X = X_WG_from.copy()
        X[2, 3] += s * dz
        q_seed = ik.solve(X, q_seed=q_seed).q
        qs.append(q_seed)
    return qs


def _grasp_and_lift(seed: int) -> tuple[float, float]:
    """Run one trial; returns (rise of the mug [m] after the hold, worst mug-in-hand drift [m])."""
    model, params, X_WG_grasp = _build(seed)
    data = mujoco.MjData(model)
    arm = ArmIndices.of(model)
    ik = IkSolver()
    X_WG_pre = X_WG_grasp.copy()
    X_WG_pre[2, 3] += PREGRASP_HEIGHT
    q_pre = ik.solve(X_WG_pre, seed=seed).q
    descent = _line(ik, X_WG_pre, -PREGRASP_HEIGHT, q_pre, 10)
    lift = _line(ik, X_WG_grasp, LIFT, descent[-1], 10)

    data.qpos[arm.qpos] = q_pre
    finger_qpos = [model.joint(n).qposadr[0] for n in ("wsg_left", "wsg_right")]
    data.qpos[finger_qpos] = OPEN_PER_FINGER
    data.ctrl[arm.finger_actuator] = OPEN_PER_FINGER
    model.actuator_forcerange[arm.finger_actuator] = [-GRIP_FORCE, GRIP_FORCE]
    mujoco.mj_forward(model, data)
    dt = model.opt.timestep

    def track(waypoints: list, duration: float, fingers=None) -> None:
        """Track waypoints equally spaced in time; fingers(t) -> finger target [m]."""
        path = np.array([data.qpos[arm.qpos].copy(), *waypoints])
        steps = int(duration / dt)
        for k in range(steps):
            s = (len(path) - 1) * min(1.0, k / (0.8 * steps))  # last 20 %: settle at the end
            i = min(int(s), len(path) - 2)
            q_des = path[i] + (s - i) * (path[i + 1] - path[i])
            data.ctrl[arm.actuator] = joint_impedance_torque(data, arm, q_des)
            if fingers is not None:
                data.ctrl[arm.finger_actuator] = fingers(k * dt)
            mujoco.mj_step(model, data)

    track(descent, 1.5)
    track([descent[-1]], 1.0, fingers=lambda t: max(0.0, OPEN_PER_FINGER - FINGER_SPEED * t))
    z0 = data.body("mug").xpos[2]
    p_GM0 = _mug_in_gripper(model, data)
    track(lift, 1.5)
    drift = 0.0
    for _ in range(int(HOLD / dt)):
        data.ctrl[arm.actuator] = joint_impedance_torque(data, arm, lift[-1])
        mujoco.mj_step(model, data)
        drift = max(drift, np.linalg.norm(_mug_in_gripper(model, data) - p_GM0))
    return data.body("mug").xpos[2] - z0, drift


def _mug_in_gripper(model, data) -> np.ndarray:
    """Mug origin in the gripper frame G [m]."""
    site = data.site(TCP_SITE)
    return site.xmat.reshape(3, 3).T @ (data.body("mug").xpos - site.xpos)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_mug_grasped_by_the_rim_rises_9_cm_and_stays_in_hand_for_2_s(seed):
    rise, drift = _grasp_and_lift(seed)
    assert rise >= 0.09, f"seed {seed}: mug rose only {rise * 100:.1f} cm"
    assert drift < 0.01, f"seed {seed}: mug slipped {drift * 1000:.1f} mm in the hand"
