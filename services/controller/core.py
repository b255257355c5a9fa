"""The controller core: ruckig trajectories streamed to a world in lockstep, gripper moves, servo watchdog.

It reaches the simulator through a ``StepFn`` (in-process: the simulator core; networked: a
bus call), so the same core runs in both.
"""

from __future__ import annotations

import contextlib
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
    HoldReply,
    HoldRequest,
    ServoCommand,
    StepReply,
    StepRequest,
    StepStatus,
)
from common.robot.model import GRIPPER_SPEED, Q_MAX, Q_MIN
from common.robot.physics import PHYSICS_DT
from services.controller.trajectory import plan_path

StepFn = Callable[[str, str, StepRequest], StepReply]  # (sim instance, world id, request) -> reply

CONTROL_STEPS = 2  # physics steps per setpoint: a 250 Hz setpoint stream
CONTROL_DT = PHYSICS_DT * CONTROL_STEPS  # [s]
CHUNK = 1000  # setpoints per lockstep request (4 s of motion)
TRACKING_LIMIT = 0.2  # [rad] |q - q_ref| beyond which execution aborts (a collision, a stuck joint)
GRIPPER_TICK_STEPS = 10  # physics steps per recorded gripper sample
HOLD_TICK_STEPS = 10  # physics steps per target of a hold (20 ms)
GRIPPER_POLL_TARGETS = 10  # samples in the first lockstep request of a gripper move (0.2 s)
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
    def _hold(self, sim: str, world: str, q: np.ndarray | None, n_steps: int, targets: int = 1) -> StepReply:
        """Hold q for ``targets`` × n_steps; with q None, hold the servo's own reference (zero velocity targets)."""
        if q is None:
            return self._step(sim, world, StepRequest(ControlMode.VELOCITY, np.zeros((targets, 7)), n_steps=n_steps))
        return self._step(sim, world, StepRequest(ControlMode.POSITION, np.tile(q, (targets, 1)), n_steps=n_steps))

    # ---- hold
    def hold(self, req: HoldRequest) -> HoldReply:
        """The world runs ``duration`` with the arm held, in targets of HOLD_TICK_STEPS where the duration
        divides into them (a recording gets frames throughout)."""
        with self._command(req.sim, req.world_id):
            n = max(1, round(req.duration / PHYSICS_DT))  # [physics steps]
            ticks = n // HOLD_TICK_STEPS if n % HOLD_TICK_STEPS == 0 else 1
            reply = self._hold(req.sim, req.world_id, req.q, n // ticks, ticks)
            if reply.status is StepStatus.UNSTABLE:
                raise KpamError(ErrorCode.UNSTABLE, reply.message)
            self._set_status(progress=1.0)
            return HoldReply(reply.state)

    # ---- execute
    def execute(self, req: ExecuteRequest) -> ExecuteReply:
        with self._command(req.sim, req.world_id):
            reply = self._execute(req)
            self._set_status(progress=1.0, last_error=reply.message)
            return reply

    @contextlib.contextmanager
    def _command(self, sim: str, world_id: str):
        """One command at a time: it ends any servo stream, and the status returns to IDLE
        however the command ends (a failure is kept in ``last_error``)."""
        self._acquire()
        try:
            self._servo, self._hold_q = None, None
            self._set_status(mode=ControllerMode.EXECUTING, sim=sim, world_id=world_id, progress=0.0, last_error="")
            yield
        except Exception as exc:
            self._set_status(last_error=exc.message if isinstance(exc, KpamError) else f"{type(exc).__name__}: {exc}")
            raise
        finally:
            self._set_status(mode=ControllerMode.IDLE)
            self._lock.release()

    def _execute(self, req: ExecuteRequest) -> ExecuteReply:
        """Start optimistically from path[0]: the first chunk asks the simulator to confirm that the
        servo reference is there (CONFLICT otherwise, before anything moves); only then is the
        state read and the path prefixed with the actual reference."""
        # a guarded move's reference: the wrist force before it starts (one physics step holding the servo reference)
        force_ref_S = None if req.abort_force is None else self._hold(req.sim, req.world_id, None, 1).state.wrench_S[:3]
        try:
            return self._stream(req, req.path, force_ref_S)
        except KpamError as exc:
            if exc.code is not ErrorCode.CONFLICT:
                raise
        q_cmd = self._hold(req.sim, req.world_id, None, 1).state.q_cmd
        return self._stream(req, np.vstack([q_cmd, req.path]), force_ref_S)

    def _stream(self, req: ExecuteRequest, path: np.ndarray, force_ref_S: np.ndarray | None) -> ExecuteReply:
        if len(path) == 1:  # already there: the settle hold is all there is to do
            path = np.vstack([path, path])
        samples = plan_path(path, CONTROL_DT, req.speed)  # the reference starts at rest
        n_settle = round(req.settle_s / CONTROL_DT)  # the settle hold rides in the last chunk
        # waypoints are within the limits; the spline between them may pass one by a few mrad (seen: 2 mrad)
        q_all = np.clip(np.vstack([samples.q, np.tile(path[-1], (n_settle, 1))]), Q_MIN, Q_MAX)
        dq_all = np.vstack([samples.dq, np.zeros((n_settle, 7))])
        # the settle hold ends early once the arm is at rest on the goal, but not a guarded one: the wrist's
        # filtered force lags a contact at the end of the line by tens of ms
        settle_from = len(samples.q) if req.abort_force is None else len(q_all)
        max_err = 0.0
        for k0 in range(0, len(q_all), CHUNK):
            q, dq = q_all[k0:k0 + CHUNK], dq_all[k0:k0 + CHUNK]
            still_from = max(settle_from - k0, 0) if settle_from < k0 + len(q) else None
            reply = self._step(req.sim, req.world_id, StepRequest(ControlMode.POSITION, q, dq_ff=dq, n_steps=CONTROL_STEPS,
                                                                  expect_q_cmd=path[0] if k0 == 0 else None,
                                                                  abort_tracking_err=TRACKING_LIMIT,
                                                                  abort_force=req.abort_force, force_ref_S=force_ref_S,
                                                                  force_axis_S=req.force_axis_S,
                                                                  still_from=still_from))
            duration = (k0 + reply.n_done) * CONTROL_DT
            if reply.status is StepStatus.UNSTABLE:
                return ExecuteReply(ExecStatus.UNSTABLE, reply.state, duration, max_err, reply.message)
            max_err = max(max_err, reply.tracking_err)
            self._set_status(progress=min(1.0, (k0 + len(q)) / len(q_all)))
            if reply.status is StepStatus.STILL:
                break
            if reply.status in (StepStatus.TRACKING, StepStatus.CONTACT):  # stopped at the first setpoint beyond a limit:
                # held where the arm is: it no longer presses on (a held load then sags by the servo's deflection, 2-3 mm)
                held = self._hold(req.sim, req.world_id, np.clip(reply.state.q, Q_MIN, Q_MAX), 1).state
                if reply.status is StepStatus.CONTACT:
                    return ExecuteReply(ExecStatus.CONTACT, held, duration, max_err,
                                        f"{reply.message} (limit {req.abort_force} N, t = {reply.state.time:.2f} s)")
                return ExecuteReply(ExecStatus.TRACKING, held, duration, max_err,
                                    f"tracking error {reply.tracking_err:.3f} rad > {TRACKING_LIMIT} rad at t = {reply.state.time:.2f} s: stopped (contact?)")
        return ExecuteReply(ExecStatus.DONE, reply.state, duration, max_err, "")

    # ---- gripper
    def gripper(self, req: GripperRequest) -> GripperReply:
        with self._command(req.sim, req.world_id):
            # Zero velocity targets hold the arm's servo reference, whatever it is: no state read. After
            # the first poll, each lasts as long as the rest of the ramp should take, plus the still window.
            times, widths, t0, n = [], [], None, GRIPPER_POLL_TARGETS
            while True:
                poll = StepRequest(ControlMode.VELOCITY, np.zeros((n, 7)), n_steps=GRIPPER_TICK_STEPS, record=True,
                                   gripper_width=np.full(n, req.width), gripper_force=req.force)
                reply = self._step(req.sim, req.world_id, poll)
                state = reply.state
                if reply.status is StepStatus.UNSTABLE:
                    raise KpamError(ErrorCode.UNSTABLE, reply.message)
                if t0 is None:
                    t0 = reply.time_trace[0] - GRIPPER_TICK_STEPS * PHYSICS_DT
                times.extend(reply.time_trace)
                widths.extend(reply.width_trace)
                if abs(state.gripper_width - req.width) < GRIPPER_TOL:
                    stalled = False
                    break
                window = np.searchsorted(times, state.time - GRIPPER_STILL_S, side="right") - 1
                if window >= 0 and abs(widths[window] - state.gripper_width) < GRIPPER_STILL or state.time - t0 > req.timeout:
                    stalled = True
                    break
                rest_s = abs(state.gripper_width - req.width) / GRIPPER_SPEED + GRIPPER_STILL_S
                n = max(GRIPPER_POLL_TARGETS, int(np.ceil(rest_s / (GRIPPER_TICK_STEPS * PHYSICS_DT))))
            self._set_status(progress=1.0)
            return GripperReply(state, stalled)

    # ---- servo stream and watchdog
    def servo(self, cmd: ServoCommand) -> None:
        """Take a streamed setpoint; ``tick`` applies it. Refused while a command executes."""
        if not self._lock.acquire(blocking=False):
            raise KpamError(ErrorCode.BUSY, f"servo command while {self._status.mode.value}")
        try:
            self._servo, self._servo_wall = cmd, time.monotonic()
            self._set_status(mode=ControllerMode.SERVO, sim=cmd.sim, world_id=cmd.world_id, last_error="")
        finally:
            self._lock.release()

    def tick(self) -> None:
        """Advance a servoed world by ``servo_tick_s``: to the latest setpoint, or, once commands
        have stopped for ``watchdog_s``, holding the arm where it is."""
        if self._servo is None or not self._lock.acquire(blocking=False):
            return
        try:
            cmd = self._servo
            if cmd is None or self._status.mode not in (ControllerMode.SERVO, ControllerMode.HELD):
                return
            n = max(1, round(self.servo_tick_s / PHYSICS_DT))
            if self._status.mode is ControllerMode.SERVO and time.monotonic() - self._servo_wall > self.watchdog_s:
                self._hold_q = self._hold(cmd.sim, cmd.world_id, None, 1).state.q
                self._set_status(mode=ControllerMode.HELD, last_error=f"no servo command for {self.watchdog_s} s: holding")
            q = self._hold_q if self._status.mode is ControllerMode.HELD else cmd.q
            self._hold(cmd.sim, cmd.world_id, q, n)
        finally:
            self._lock.release()
