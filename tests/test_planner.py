"""Planner core: IK with restarts agrees with MuJoCo's FK, unreachable poses are typed failures."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import make_X, pose_error
from common.messages import IkRequest, PathKind, PlanRequest
from common.robot.model import MJCF_PATH, Q_HOME, Q_MAX, Q_MIN, TCP_SITE, ArmIndices
from services.planner.core import PlannerCore


@pytest.fixture(scope="module")
def planner():
    return PlannerCore()


@pytest.fixture(scope="module")
def mujoco_fk():
    model = mujoco.MjModel.from_xml_path(str(MJCF_PATH))
    data = mujoco.MjData(model)
    arm = ArmIndices.of(model)
    site = model.site(TCP_SITE).id

    def fk(q):
        data.qpos[arm.qpos] = q
        mujoco.mj_kinematics(model, data)
        return make_X(data.site_xmat[site].reshape(3, 3).copy(), data.site_xpos[site].copy())

    return fk


def test_ik_reaches_random_reachable_poses(planner, mujoco_fk):
    rng = np.random.default_rng(5)
    for i in range(20):
        X = mujoco_fk(rng.uniform(0.8 * Q_MIN, 0.8 * Q_MAX))
        reply = planner.solve_ik(IkRequest(X, Q_HOME, seed=i))
        dp, dr = pose_error(mujoco_fk(reply.q), X)
        assert dp < 1e-3 and dr < 5e-3
        assert np.all(reply.q >= Q_MIN) and np.all(reply.q <= Q_MAX)


def test_unreachable_pose_is_a_typed_failure(planner):
    with pytest.raises(KpamError) as err:
        planner.solve_ik(IkRequest(make_X(p=[2.0, 0.0, 0.5]), restarts=3))
    assert err.value.code is ErrorCode.UNREACHABLE and "workspace" in err.value.message


def test_cartesian_plan_keeps_the_gripper_on_the_line(planner, mujoco_fk):
    X0 = mujoco_fk(Q_HOME)
    goal = X0.copy()
    goal[:3, 3] += [0.05, -0.05, -0.12]
    reply = planner.plan(PlanRequest(Q_HOME, goal, PathKind.CARTESIAN, max_step=0.01))
    assert len(reply.path) >= 14
    a, b = X0[:3, 3], goal[:3, 3]
    for q in reply.path:
        p = mujoco_fk(q)[:3, 3]
        off_line = np.linalg.norm(np.cross(p - a, b - a)) / np.linalg.norm(b - a)
        assert off_line < 1e-3
    assert pose_error(mujoco_fk(reply.path[-1]), goal)[0] < 1e-3


def test_joint_plan_to_unreachable_pose_fails_typed(planner):
    with pytest.raises(KpamError) as err:
        planner.plan(PlanRequest(Q_HOME, make_X(p=[0.0, 0.0, 2.0]), PathKind.JOINT))
    assert err.value.code is ErrorCode.UNREACHABLE


@pytest.mark.parametrize("kind", [PathKind.JOINT, PathKind.CARTESIAN])
def test_every_waypoint_of_a_plan_is_within_the_joint_limits_even_from_a_measured_start_past_one(planner, kind):
    q_start = Q_HOME.copy()
    q_start[6] = Q_MIN[6] - 0.01  # the servo's deflection past the wrist's limit
    X_goal = planner.ik.fk(q_start) @ make_X(p=[0.0, 0.0, 0.02])
    path = planner.plan(PlanRequest(q_start, X_goal, kind)).path
    assert np.all(path >= Q_MIN) and np.all(path <= Q_MAX)  # what ExecuteRequest accepts
    assert path[0][6] == Q_MIN[6] and np.array_equal(path[0][:6], q_start[:6])
