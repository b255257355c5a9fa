"""The controller core: ruckig trajectories streamed to a world in lockstep, gripper moves, servo watchdog.

It reaches the simulator through a ``StepFn`` (in-process: the simulator core; networked: a
bus call), so the same core runs in both.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np

from common.errors import ErrorCode, KpamError
from common.messages import (
    ControllerMode,
    ControllerStatus,
    ControlMode,
    ExecStatus,
    ExecuteReply,
    ExecuteRequest,
    GripperReply,
    GripperRequest,
    RobotState,
    ServoCommand,
    StepReply,
    StepRequest,
    StepStatus,
)
from common.robot.model import Q_MAX, Q_MIN
from services.controller.trajectory import plan_path

StepFn = Callable[[str, str, StepRequest], StepReply]  # (sim instance, world id, request) -> reply

PHYSICS_DT = 0.002  # [s] the robot model's timestep
CONTROL_STEPS = 2  # physics steps per setpoint: a 250 Hz setpoint stream
CONTROL_DT = PHYSICS_DT * CONTROL_STEPS  # [s]
CHUNK = 250  # setpoints per lockstep request (1 s of motion)
TRACKING_LIMIT = 0.2  # [rad] |q - q_ref| beyond which execution aborts (a collision, a stuck joint)
GRIPPER_TICK_STEPS = 10  # physics steps per recorded gripper sample
GRIPPER_POLL_TARGETS = 5  # samples per lockstep request while the gripper moves (0.1 s)
GRIPPER_TOL = 5e-4  # [m] reached when this close to the commanded width
GRIPPER_STILL = 2e-4  # [m] width change over GRIPPER_STILL_S that counts as stopped
GRIPPER_STILL_S = 0.1  # [s]
BUSY_WAIT = 0.5  # [s] a request waits this long for the controller before BUSY


class ControllerCore:
    def __init__(self, instance: str, step: StepFn, on_status: Callable[[ControllerStatus], None] | None = None,
                 watchdog_s: float = 0.25, servo_tick_s: float = 0.01):
        self.instance = instance
        self._step = step
        self._on_status = on_status or (lambda _s: None)
        self.watchdog_s = watchdog_s  # [s] without a servo command before the arm is held
        self.servo_tick_s = servo_tick_s  # [s] simulated per servo tick
        self._lock = threading.Lock()
        self._status = ControllerStatus(instance, ControllerMode.IDLE)
        self._servo: ServoCommand | None = None
        self._servo_wall = 0.0
        self._hold_q: np.ndarray | None = None

    # ---- status
    def status(self) -> ControllerStatus:
        return self._status

    def _set_status(self, **changes) -> None:
        new = self._status.replace(**changes)
        if new != self._status:
            self._status = new
            self._on_status(new)

    def _acquire(self) -> None:
        if not self._lock.acquire(timeout=BUSY_WAIT):
            raise KpamError(ErrorCode.BUSY, f"controller {self.instance} is {self._status.mode.value} on {self._status.world_id!r}")

    # ---- lockstep helpers
    def _hold(self, sim: str, world: str, q: np.ndarray | None, n_steps: int, **gripper) -> StepReply:
        if q is None:  # read the state without moving: hold the servo's own reference
            reply = self._step(sim, world, StepRequest(ControlMode.VELOCITY, np.zeros((1, 7)), n_steps=1))
            return reply
        return self._step(sim, world, StepRequest(ControlMode.POSITION, q[None], n_steps=n_steps, **gripper))

    # ---- execute
    def execute(self, req: ExecuteRequest) -> ExecuteReply:
        self._acquire()
        try:
            self._servo = None
            self._set_status(mode=ControllerMode.EXECUTING, sim=req.sim, world_id=req.world_id, progress=0.0, last_error="")
            reply = self._execute(req)
            self._set_status(mode=ControllerMode.IDLE, progress=1.0, last_error=reply.message)
            return reply
        except KpamError as exc:
            self._set_status(mode=ControllerMode.IDLE, last_error=exc.message)
            raise
        finally:
            self._lock.release()

    def _execute(self, req: ExecuteRequest) -> ExecuteReply:
        bad = np.argwhere((req.path < Q_MIN) | (req.path > Q_MAX))
        if len(bad):
            i, j = bad[0]
            raise KpamError(ErrorCode.OUT_OF_LIMITS, f"ExecuteRequest.path waypoint {i}, joint {j}: {req.path[i, j]:.4g} rad "
                            f"outside [{Q_MIN[j]:.4g}, {Q_MAX[j]:.4g}]; nothing was executed")
        start = self._hold(req.sim, req.world_id, None, 1).state
        path = req.path if np.abs(req.path[0] - start.q_cmd).max() < 1e-6 else np.vstack([start.q_cmd, req.path])
        samples = plan_path(path, CONTROL_DT, req.speed)  # the reference starts at rest
        max_err, state = 0.0, start
        for k0 in range(0, len(samples.q), CHUNK):
            q, dq = samples.q[k0:k0 + CHUNK], samples.dq[k0:k0 + CHUNK]
            reply = self._step(req.sim, req.world_id, StepRequest(ControlMode.POSITION, q, dq_ff=dq, n_steps=CONTROL_STEPS))
            state = reply.state
            if reply.status is StepStatus.UNSTABLE:
                return self._reply(ExecStatus.UNSTABLE, state, start, max_err, reply.message)
            err = float(np.abs(state.q - q[-1]).max())
            max_err = max(max_err, err)
            self._set_status(progress=min(1.0, (k0 + len(q)) / len(samples.q)))
            if err > TRACKING_LIMIT:
                self._hold(req.sim, req.world_id, state.q, 1)
                return self._reply(ExecStatus.TRACKING, state, start, max_err,
                                   f"tracking error {err:.3f} rad > {TRACKING_LIMIT} rad at t = {state.time:.2f} s: stopped (contact?)")
        if req.settle_s > 0:
            reply = self._hold(req.sim, req.world_id, path[-1], max(1, round(req.settle_s / PHYSICS_DT)))
            state = reply.state
            if reply.status is StepStatus.UNSTABLE:
                return self._reply(ExecStatus.UNSTABLE, state, start, max_err, reply.message)
        return self._reply(ExecStatus.DONE, state, start, max_err, "")

    @staticmethod
    def _reply(status, state: RobotState, start: RobotState, max_err: float, message: str) -> ExecuteReply:
        return ExecuteReply(status, state, state.time - start.time, max_err, message)

    # ---- gripper
    def gripper(self, req: GripperRequest) -> GripperReply:
        self._acquire()
        try:
            self._set_status(mode=ControllerMode.EXECUTING, sim=req.sim, world_id=req.world_id, progress=0.0)
            state = self._hold(req.sim, req.world_id, None, 1).state
            q, t0 = state.q_cmd, state.time
            times, widths = [state.time], [state.gripper_width]
            poll = StepRequest(ControlMode.POSITION, np.tile(q, (GRIPPER_POLL_TARGETS, 1)), n_steps=GRIPPER_TICK_STEPS, record=True,
                               gripper_width=np.full(GRIPPER_POLL_TARGETS, req.width), gripper_force=req.force)
            while True:
                reply = self._step(req.sim, req.world_id, poll)
                state = reply.state
                if reply.status is StepStatus.UNSTABLE:
                    raise KpamError(ErrorCode.UNSTABLE, reply.message)
                times.extend(reply.time_trace)
                widths.extend(reply.width_trace)
                if abs(state.gripper_width - req.width) < GRIPPER_TOL:
                    stalled = False
                    break
                window = np.searchsorted(times, state.time - GRIPPER_STILL_S, side="right") - 1
                if window >= 0 and abs(widths[window] - state.gripper_width) < GRIPPER_STILL or state.time - t0 > req.timeout:
                    stalled = True
                    break
            self._set_status(mode=ControllerMode.IDLE, progress=1.0)
            return GripperReply(state, stalled)
        finally:
            self._lock.release()

    # ---- servo stream and watchdog
    def servo(self, cmd: ServoCommand) -> None:
        """Take a streamed setpoint; ``tick`` applies it. Refused while a trajectory executes."""
        if self._status.mode is ControllerMode.EXECUTING:
            raise KpamError(ErrorCode.BUSY, "servo command while executing a trajectory")
        self._servo, self._servo_wall = cmd, time.monotonic()
        self._set_status(mode=ControllerMode.SERVO, sim=cmd.sim, world_id=cmd.world_id)

    def tick(self) -> None:
        """Advance a servoed world by ``servo_tick_s``: to the latest setpoint, or, once commands
        have stopped for ``watchdog_s``, holding the arm where it is."""
        cmd = self._servo
        if cmd is None or not self._lock.acquire(blocking=False):
            return
        try:
            n = max(1, round(self.servo_tick_s / PHYSICS_DT))
            if self._status.mode is ControllerMode.SERVO and time.monotonic() - self._servo_wall > self.watchdog_s:
                self._hold_q = self._hold(cmd.sim, cmd.world_id, None, 1).state.q
                self._set_status(mode=ControllerMode.HELD, last_error=f"no servo command for {self.watchdog_s} s: holding")
            q = self._hold_q if self._status.mode is ControllerMode.HELD else cmd.q
            self._hold(cmd.sim, cmd.world_id, q, n)
        finally:
            self._lock.release()
