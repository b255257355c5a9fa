"""The simulated robot's joint-impedance servo as MuJoCo actuators (services/simulator/scene_builder.py):
it tracks as the Python servo it replaced did, torque mode rides on its gravity compensation, the
torques are clamped to TAU_MAX, and the wrist F/T reading is the per-physics-step low-pass.

Bounds marked "was" come from the Python servo it replaced (tau = KP (q_ref - q) + KD (dq_ff - dq)
+ qfrc_bias, computed between mj_step1 and mj_step2 of every physics step; commit 4999e11), measured
on these same motions."""

import mujoco
import numpy as np
import pytest

from common.messages import ControlMode, StepRequest
from common.robot.model import ARM_JOINTS, KD_ARM, KP_ARM, Q_HOME, TAU_MAX, TCP_SITE
from common.scenes import single_object_scene
from services.controller.trajectory import plan_path
from services.simulator.world import WRENCH_FILTER_S, World

GOAL = Q_HOME + np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, 0.5])  # [rad] tests/test_controller.py's move
# [rad] per joint, the worst |q - q_ref| along that move at full speed (half speed is held to it too); was 3.91, 2.67, 2.92, 2.53, 0.98,
# 2.72, 9.22 mrad (now 3.93, 2.82, 3.11, 2.83, 1.05, 2.98, 9.86: no Coriolis compensation, implicit damping)
TRACKING_BOUND = 1.25 * np.array([3.91, 2.67, 2.92, 2.53, 0.98, 2.72, 9.22]) * 1e-3
SETTLED_BOUND = 6e-4  # [rad] |q - goal| after a 0.2 s settle; was 3.8e-4 (now 4.2e-4)
LOAD = 0.3  # [kg] held at the tcp
SAG_BOUND = 1.0e-3  # [m] the tcp's static sag under LOAD; was 0.88 mm (now the same: statics are KP's)


@pytest.fixture
def world():
    w = World("servo", single_object_scene("mug", 2), 2)
    w.step(StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=250))  # 0.5 s held
    return w


def test_the_servo_is_built_from_the_gains_and_limits_in_the_robot_model(world):
    m, a = world.model, world.arm.actuator
    np.testing.assert_array_equal(m.actuator_gainprm[a, 0], KP_ARM)
    np.testing.assert_array_equal(m.actuator_biasprm[a, :3], np.column_stack([np.zeros(7), -KP_ARM, -KD_ARM]))
    joints = [m.joint(name).id for name in ARM_JOINTS]
    np.testing.assert_array_equal(m.jnt_actfrcrange[joints], np.column_stack([-TAU_MAX, TAU_MAX]))
    assert m.jnt_actfrclimited[joints].all() and m.jnt_actgravcomp[joints].all()
    link_1 = m.body("iiwa_link_1").id
    carried = [b for b in range(m.nbody) if _below(m, b, link_1)]
    assert len(carried) == 10 and np.all(m.body_gravcomp[carried] == 1.0)  # 7 links, the hand, 2 fingers
    assert m.body_gravcomp.sum() == len(carried)  # and nothing else: objects are not compensated


def _below(m: mujoco.MjModel, body: int, root: int) -> bool:
    while body not in (root, 0):
        body = m.body_parentid[body]
    return body == root


@pytest.mark.parametrize("speed", [0.5, 1.0])
def test_a_joint_move_tracks_as_the_python_servo_did(world, speed):
    """The controller's stream: 250 Hz setpoints with feed-forward velocity, 2 physics steps each."""
    samples = plan_path(np.stack([Q_HOME, GOAL]), 0.004, speed)
    reply = world.step(StepRequest(ControlMode.POSITION, samples.q, dq_ff=samples.dq, n_steps=2, record=True))
    err = np.abs(reply.q_trace - samples.q).max(axis=0)
    assert np.all(err < TRACKING_BOUND), np.round(err * 1e3, 2)
    settled = world.step(StepRequest(ControlMode.POSITION, GOAL[None], n_steps=100)).state  # 0.2 s
    assert np.abs(settled.q - GOAL).max() < SETTLED_BOUND


def test_a_held_load_sags_the_tcp_as_the_python_servo_did(world):
    d, body = world.data, world.model.body("wsg_base").id
    p0 = d.site(TCP_SITE).xpos.copy()
    F = np.array([0.0, 0.0, -LOAD * 9.81])
    for _ in range(100):  # 4 s, the load's wrench re-aimed at the tcp every 40 ms
        d.xfrc_applied[body] = np.r_[F, np.cross(d.site(TCP_SITE).xpos - d.xipos[body], F)]
        world.step(StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=20))
    sag = p0[2] - d.site(TCP_SITE).xpos[2]
    assert 0.5 * SAG_BOUND < sag < SAG_BOUND


def test_zero_torque_targets_hold_the_arm_on_the_gravity_compensation(world):
    """Was exactly still (qfrc_bias); gravcomp only cancels gravity, which at rest is all there is."""
    q0 = world.state().q
    reply = world.step(StepRequest(ControlMode.TORQUE, np.zeros((50, 7)), n_steps=10))  # 1 s
    assert np.abs(reply.state.q - q0).max() < 1e-6 and np.abs(reply.state.dq).max() < 1e-6
    assert np.array_equal(reply.state.q_cmd, reply.state.q)  # the servo reference follows the arm
    back = world.step(StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=50)).state  # the servo's gains are back
    assert np.abs(back.q - Q_HOME).max() < 1e-5


def test_a_torque_target_is_a_torque(world):
    """2 N m on the wrist joint for 0.2 s: it spins up as it did (was dq7 = 2.470 rad/s)."""
    tau = np.zeros(7)
    tau[6] = 2.0
    reply = world.step(StepRequest(ControlMode.TORQUE, np.tile(tau, (10, 1)), n_steps=10))
    assert reply.state.dq[6] == pytest.approx(2.470, rel=0.01)


def test_the_torques_are_clamped_to_the_limits(world):
    """A 1 rad jump of two references saturates those joints: PD plus gravity compensation, clamped."""
    far = Q_HOME.copy()
    far[1] += 1.0
    far[5] -= 1.0
    peak = np.zeros(7)
    for _ in range(10):
        world.step(StepRequest(ControlMode.POSITION, far[None], n_steps=1))
        peak = np.maximum(peak, np.abs(world.data.qfrc_actuator[world.arm.dof]))
    assert np.all(peak <= TAU_MAX) and peak[1] == TAU_MAX[1] and peak[5] == TAU_MAX[5]
    # torque mode too: a target at the limit, against gravity's compensation on joint 2, is clamped
    world.step(StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=500))
    gravity = world.data.qfrc_gravcomp[world.arm.dof][1]
    target = np.zeros(7)
    target[1] = np.sign(gravity) * TAU_MAX[1]
    world.step(StepRequest(ControlMode.TORQUE, target[None], n_steps=1))
    assert world.data.qfrc_actuator[world.arm.dof][1] == np.sign(gravity) * TAU_MAX[1]


@pytest.mark.parametrize("n_steps", [1, 300, 2000])
def test_the_wrist_reading_is_the_recursive_low_pass_of_every_physics_step(world, n_steps):
    """The world evaluates the filter from MuJoCo's history of raw readings; a plain copy of the
    world's data stepped one physics step at a time, filtered recursively, must read the same
    (2000 steps: more than the history holds)."""
    far = Q_HOME.copy()
    far[5] += 0.5  # a jump of the reference: the raw reading swings by tens of N
    m, ref = world.model, mujoco.MjData(world.model)
    mujoco.mj_copyData(ref, m, world.data)
    start = reading = world.wrench_S
    gain = m.opt.timestep / WRENCH_FILTER_S
    world.step(StepRequest(ControlMode.POSITION, far[None], n_steps=n_steps))
    ref.ctrl[world.arm.actuator] = far
    f = m.sensor("wrist_force").adr[0]
    raw = ref.sensordata[f:f + 6]  # wrist_force, then wrist_torque
    for _ in range(n_steps):
        mujoco.mj_step(m, ref)
        reading = reading + gain * (raw - reading)
    np.testing.assert_array_equal(world.data.qpos, ref.qpos)  # the same physics
    np.testing.assert_allclose(world.wrench_S, reading, rtol=0, atol=1e-9)
    assert np.abs(reading - start).max() > 0.5  # and a reading that moved
