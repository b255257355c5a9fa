"""Controller core against in-process simulator and planner cores (the same code the services run)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common import keys
from common.errors import ErrorCode, KpamError
from common.geometry import pose_error
from common.messages import (
    ControllerMode,
    ControllerStatus,
    ControlMode,
    ExecStatus,
    ExecuteRequest,
    GripperRequest,
    PathKind,
    ServoCommand,
    StatusRequest,
    StepRequest,
)
from common.robot.model import Q_HOME
from common.scenes import single_object_scene
from services.stacks import local_stack


@pytest.fixture
def stack():
    s, bus = local_stack()
    s.reset("w", single_object_scene("mug", 2), 2)
    yield s
    bus.close()


def test_execute_reaches_the_goal_and_reports_completion(stack):
    goal = Q_HOME + np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, 0.5])
    reply = stack.execute("w", np.stack([Q_HOME, goal]), speed=0.5)
    assert reply.status is ExecStatus.DONE
    assert np.abs(reply.state.q - goal).max() < 2e-3
    assert reply.duration > 0.5 and reply.max_tracking_err < 0.05
    status = stack.bus.call(keys.ctrl_status("ctrl0"), StatusRequest(), ControllerStatus)
    assert status.mode is ControllerMode.IDLE and status.progress == 1.0


def test_execute_reaches_a_gripper_pose_within_2mm_and_half_a_degree(stack):
    X = _home_pose(stack)
    X[:3, 3] += [0.08, -0.1, -0.1]
    plan = stack.plan(Q_HOME, X)
    reply = stack.execute("w", plan.path)
    dp, dr = pose_error(reply.state.X_WG, X)
    assert dp < 2e-3 and np.degrees(dr) < 0.5


def test_execute_from_a_stale_start_plans_from_the_actual_reference(stack):
    elsewhere = Q_HOME + 0.2
    stack.execute("w", np.stack([Q_HOME, elsewhere]))
    reply = stack.execute("w", np.stack([Q_HOME, Q_HOME - 0.1]))  # path[0] is not where the arm is
    assert reply.status is ExecStatus.DONE and np.abs(reply.state.q - (Q_HOME - 0.1)).max() < 2e-3


def _home_pose(stack):
    return stack.execute("w", np.stack([Q_HOME, Q_HOME]), settle_s=0.0).state.X_WG.copy()


def test_gripper_closes_fully_on_nothing_and_opens(stack):
    closed = stack.gripper("w", 0.0)
    assert not closed.stalled and closed.state.gripper_width < 1e-3
    opened = stack.gripper("w", 0.08)
    assert not opened.stalled and abs(opened.state.gripper_width - 0.08) < 1e-3


def test_watchdog_holds_the_arm_when_servo_commands_stop(stack):
    from services.controller.core import ControllerCore

    steps = []
    core = ControllerCore("c", step=lambda sim, w, req: steps.append(req) or stack.step(w, req), watchdog_s=0.05)
    target = Q_HOME + 0.05
    core.servo(ServoCommand("sim0", "w", target))
    core.tick()
    assert core.status().mode is ControllerMode.SERVO and np.allclose(steps[-1].targets[0], target)
    time.sleep(0.1)
    core.tick()
    assert core.status().mode is ControllerMode.HELD and "holding" in core.status().last_error
    held = steps[-1].targets[0]
    assert not np.allclose(held, target)  # it holds where the arm was, not the stale setpoint
    core.tick()
    assert np.array_equal(steps[-1].targets[0], held)


def test_execute_refuses_out_of_limit_paths(stack):
    bad = Q_HOME.copy()
    bad[1] = 3.0
    before = stack.execute("w", np.stack([Q_HOME, Q_HOME]), settle_s=0.0).state
    with pytest.raises(KpamError) as err:
        stack.execute("w", np.stack([Q_HOME, bad]))
    assert err.value.code is ErrorCode.OUT_OF_LIMITS and "path[1, 1]" in err.value.message
    after = stack.execute("w", np.stack([Q_HOME, Q_HOME]), settle_s=0.0).state
    assert after.time - before.time < 0.01  # refused before anything moved


def test_a_failed_command_leaves_the_controller_idle_and_servoable(stack):
    with pytest.raises(KpamError) as err:
        stack.gripper("no-such-world", 0.05)
    assert err.value.code is ErrorCode.UNKNOWN_WORLD
    status = stack.bus.call(keys.ctrl_status("ctrl0"), StatusRequest(), ControllerStatus)
    assert status.mode is ControllerMode.IDLE and "no-such-world" in status.last_error


def test_a_gripper_move_ends_a_servo_stream(stack):
    from services.controller.core import ControllerCore

    core = ControllerCore("c", step=lambda sim, w, req: stack.step(w, req), watchdog_s=10.0)
    core.servo(ServoCommand("sim0", "w", Q_HOME + 0.05))
    core.tick()
    core.gripper(GripperRequest("sim0", "w", 0.05))
    t = stack.step("w", StepRequest(ControlMode.VELOCITY, np.zeros((1, 7)))).state.time
    core.tick()  # no servo stream any more: the tick does nothing
    assert stack.step("w", StepRequest(ControlMode.VELOCITY, np.zeros((1, 7)))).state.time == pytest.approx(t + 0.002)


def test_out_of_limit_servo_setpoints_are_refused(stack):
    from services.controller.core import ControllerCore

    core = ControllerCore("c", step=lambda sim, w, req: stack.step(w, req))
    bad = Q_HOME.copy()
    bad[3] = 5.0
    with pytest.raises(KpamError) as err:
        core.servo(ServoCommand("sim0", "w", bad))
    assert err.value.code is ErrorCode.OUT_OF_LIMITS and core.status().mode is ControllerMode.IDLE


def test_an_unguarded_settle_ends_once_the_arm_rests_and_a_guarded_one_holds_its_length(stack):
    goal = Q_HOME + np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, 0.5])
    path = np.stack([Q_HOME, goal])
    free = stack.execute("w", path, speed=0.5, settle_s=2.0)
    assert free.status is ExecStatus.DONE and np.abs(free.state.dq).max() < 0.01 and np.abs(free.state.q - goal).max() < 5e-3
    back = stack.execute("w", path[::-1], speed=0.5, settle_s=2.0, abort_force=50.0)  # guarded, nothing to touch
    assert back.status is ExecStatus.DONE
    # the same motion (reversed), the guarded one with its whole 2 s hold, the free one's ending within 0.2 s
    assert 1.8 < back.duration - free.duration <= 2.0 + 1e-9


def test_a_single_waypoint_path_holds(stack):
    reply = stack.execute("w", Q_HOME[None], settle_s=0.1)
    assert reply.status is ExecStatus.DONE and np.abs(reply.state.q - Q_HOME).max() < 1e-3


def _down_to_the_table(stack):
    """A straight line from home to the gripper 2 cm into the table (top at z = 0)."""
    X = _home_pose(stack)
    X[:3, 3] += [0.0, 0.25, 0.0]  # beside the mug
    X[2, 3] = -0.02
    return X, stack.plan(stack.execute("w", np.stack([Q_HOME, Q_HOME]), settle_s=0.3).state.q, X, PathKind.CARTESIAN).path


def test_a_guarded_move_stops_at_the_first_contact_and_holds_there(stack):
    X, path = _down_to_the_table(stack)
    reply = stack.execute("w", path, speed=0.1, abort_force=5.0)
    assert reply.status is ExecStatus.CONTACT and "wrist force changed" in reply.message
    z = reply.state.X_WG[2, 3]  # the fingertips (3 cm beyond the tcp at most) met the table
    assert X[2, 3] + 0.01 < z < 0.06
    assert np.abs(reply.state.q_cmd - reply.state.q).max() < 1e-3  # held where it stopped: no pressing on
    later = stack.execute("w", np.stack([reply.state.q_cmd, reply.state.q_cmd]), settle_s=0.5).state
    assert abs(later.X_WG[2, 3] - z) < 2e-3


@pytest.mark.parametrize("guard, says", [
    (dict(abort_force=1.0, force_axis_S=np.array([0.0, 0.0, 2.0])), "a unit vector"),
    (dict(force_axis_S=np.array([0.0, 0.0, 1.0])), "without abort_force"),
    (dict(abort_force=0.0), "abort_force"),
    (dict(abort_force=float("nan")), "abort_force"),
])
def test_a_bad_guard_is_a_typed_error(guard, says):
    with pytest.raises(KpamError) as err:
        ExecuteRequest("sim0", "w", np.zeros((2, 7)), **guard)
    assert err.value.code in (ErrorCode.INVALID_FIELD, ErrorCode.OUT_OF_LIMITS, ErrorCode.NOT_FINITE) and says in err.value.message
