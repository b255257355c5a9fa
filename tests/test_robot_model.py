"""The robot MJCF: MuJoCo and placo agree, limits match the constants, the camera matches K."""

import json
import os
import subprocess
import sys
import textwrap

import mujoco
import numpy as np
import pytest

from common.robot.model import (
    ARM_JOINTS,
    MJCF_PATH,
    Q_HOME,
    Q_MAX,
    Q_MIN,
    TAU_MAX,
    TCP_SITE,
    WRIST_CAMERA,
    camera_intrinsics,
    load_placo_robot,
)
from common.robot.physics import PHYSICS_DT

SEED = 20261214
FRAMES = [f"iiwa_link_{i}" for i in range(8)] + ["wsg_base"]


@pytest.fixture(scope="module")
def mj():
    model = mujoco.MjModel.from_xml_path(str(MJCF_PATH))
    return model, mujoco.MjData(model)


def test_the_shared_physics_step_is_the_models(mj):
    assert mj[0].opt.timestep == PHYSICS_DT


def _mujoco_pose(model, data, name: str, is_site: bool) -> np.ndarray:
    obj = data.site(name) if is_site else data.body(name)
    X = np.eye(4)
    X[:3, :3] = obj.xmat.reshape(3, 3)
    X[:3, 3] = obj.xpos
    return X


def test_mujoco_and_placo_forward_kinematics_agree_to_1e6_m(mj):
    model, data = mj
    robot = load_placo_robot()
    rng = np.random.default_rng(SEED)
    for _ in range(50):
        q = rng.uniform(Q_MIN, Q_MAX)
        data.qpos[:7] = q
        mujoco.mj_kinematics(model, data)
        for name, value in zip(ARM_JOINTS, q):
            robot.set_joint(name, value)
        robot.update_kinematics()
        for frame, is_site in [(f, False) for f in FRAMES] + [(TCP_SITE, True)]:
            X_mj = _mujoco_pose(model, data, frame, is_site)
            X_placo = robot.get_T_world_frame(frame)
            np.testing.assert_allclose(X_placo[:3, 3], X_mj[:3, 3], atol=1e-6, err_msg=frame)
            np.testing.assert_allclose(X_placo[:3, :3], X_mj[:3, :3], atol=1e-6, err_msg=frame)


def test_mjcf_joint_ranges_and_torque_limits_equal_the_constants(mj):
    model, _ = mj
    ranges = np.array([model.joint(name).range for name in ARM_JOINTS])
    np.testing.assert_allclose(ranges[:, 0], Q_MIN, atol=1e-12)
    np.testing.assert_allclose(ranges[:, 1], Q_MAX, atol=1e-12)
    ctrl = np.array([model.actuator(name).ctrlrange for name in ARM_JOINTS])
    np.testing.assert_array_equal(ctrl[:, 1], TAU_MAX)
    np.testing.assert_array_equal(ctrl[:, 0], -TAU_MAX)


def test_q_home_points_the_gripper_down_at_half_a_metre(mj):
    model, data = mj
    data.qpos[:7] = Q_HOME
    mujoco.mj_kinematics(model, data)
    X_WG = _mujoco_pose(model, data, TCP_SITE, True)
    np.testing.assert_allclose(X_WG[:3, 3], [0.5, 0.0, 0.35], atol=1e-4)
    np.testing.assert_allclose(X_WG[:3, 2], [0.0, 0.0, -1.0], atol=1e-4)
    assert np.all(Q_HOME > Q_MIN) and np.all(Q_HOME < Q_MAX)


def test_wrist_camera_looks_along_the_approach_axis(mj):
    model, data = mj
    mujoco.mj_forward(model, data)  # mj_kinematics leaves camera poses untouched
    view_W = -data.cam(WRIST_CAMERA).xmat.reshape(3, 3)[:, 2]  # a MuJoCo camera looks along -z
    approach_W = data.site(TCP_SITE).xmat.reshape(3, 3)[:, 2]
    assert view_W @ approach_W > np.cos(np.radians(15.0))
    # Points 20-40 cm ahead of the gripper along its approach axis are inside the image.
    cam = data.cam(WRIST_CAMERA)
    K = camera_intrinsics(640, 480, float(model.cam_fovy[cam.id]))
    for ahead in (0.2, 0.3, 0.4):  # [m]
        p_C = cam.xmat.reshape(3, 3).T @ (data.site(TCP_SITE).xpos + ahead * approach_W - cam.xpos)
        u, v, w = K @ np.array([p_C[0], -p_C[1], -p_C[2]])
        assert w > 0 and 0 <= u / w < 640 and 0 <= v / w < 480, ahead


def test_camera_intrinsics_give_primesense_values():
    K = camera_intrinsics(640, 480, float(mujoco.MjModel.from_xml_path(str(MJCF_PATH)).cam_fovy[0]))
    np.testing.assert_allclose(K, [[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]], atol=1e-3)


# Rendering needs MUJOCO_GL set before mujoco is imported, so it runs in its own interpreter.
_RENDER_SPHERE = textwrap.dedent(
    """
    import json, sys
    import mujoco, numpy as np
    spec = mujoco.MjSpec.from_file(sys.argv[1])
    spec.worldbody.add_geom(name="target", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.004, 0, 0],
                            pos=json.loads(sys.argv[3]))
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:7] = json.loads(sys.argv[2])
    mujoco.mj_forward(model, data)
    renderer = mujoco.Renderer(model, 480, 640)
    renderer.enable_segmentation_rendering()
    renderer.update_scene(data, camera=sys.argv[4])
    seg = renderer.render()[..., 0]
    v, u = np.nonzero(seg == model.geom("target").id)
    cam = data.cam(sys.argv[4])
    print(json.dumps({"uv": [u.mean(), v.mean()], "n": int(u.size), "pos": cam.xpos.tolist(),
                      "mat": cam.xmat.tolist(), "fovy": float(model.cam_fovy[cam.id])}))
    """
)


def test_camera_intrinsics_reproduce_mujoco_rendered_projection():
    q = Q_HOME.tolist()
    point_W = [0.53, 0.03, 0.02]  # [m] ahead of the gripper, off-centre in the image
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    args = [str(MJCF_PATH), json.dumps(q), json.dumps(point_W), WRIST_CAMERA]
    out = subprocess.run([sys.executable, "-c", _RENDER_SPHERE, *args], env=env, check=True,
                         capture_output=True, text=True, timeout=120)
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    assert seen["n"] > 20, "target sphere not visible in the wrist camera"
    R_WC = np.array(seen["mat"]).reshape(3, 3)
    p_C = R_WC.T @ (np.array(point_W) - np.array(seen["pos"]))
    # MuJoCo camera: x right, y up, looking along -z; image rows go down.
    K = camera_intrinsics(640, 480, seen["fovy"])
    uv = K @ np.array([p_C[0], -p_C[1], -p_C[2]])
    np.testing.assert_allclose(uv[:2] / uv[2], seen["uv"], atol=0.5)
