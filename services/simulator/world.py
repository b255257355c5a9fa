"""One MuJoCo world: lockstep stepping of the robot's joint-impedance servo (MuJoCo actuators), sensors, truth."""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from common.errors import ErrorCode, KpamError
from common.geometry import from_pos_quat, make_X, apply
from common.messages import (
    ControlMode,
    ObjectTruth,
    ResetReply,
    RobotState,
    SceneSpec,
    StepReply,
    StepRequest,
    StepStatus,
    WorldTruth,
)
from common.robot.model import (
    DQ_MAX,
    GRIPPER_SPEED,
    GRIPPER_WIDTH_MAX,
    Q_MAX,
    Q_MIN,
    TAU_MAX,
    TCP_SITE,
    ArmIndices,
)
from services.simulator.contact_log import ContactLog
from services.simulator.scene_builder import ARM_BODY, WRIST_SENSORS, build_model

UNSTABLE_WARNINGS = slice(mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQACC + 1)  # bad qpos, qvel, qacc
EXPECT_TOL = 1e-6  # [rad] StepRequest.expect_q_cmd match
GRIPPER_FORCE_DEFAULT = 40.0  # [N] per finger until a request sets another
FINGER_BLOCKED = 0.001  # [m] a finger this far outside its reached goal is held open by something
LIMIT_ROUNDING = 1e-3  # [rad], [rad/s] or [N m] beyond a limit that is rounding, not a request
NOISE_STREAM = 1  # spawn key of the sensor-noise generator, (seed, NOISE_STREAM)
WRENCH_FILTER_S = 0.03  # [s] the wrist F/T reads through a first-order low-pass of this time constant, as a
# sensor's driver filters (raw, contacts in the pads chatter: ~2 N spikes of a few ms on a held load)


class World:
    """A world built from a scene and a seed. Not thread-safe: the core serialises access."""

    def __init__(self, world_id: str, scene: SceneSpec, seed: int):
        self.world_id = world_id
        self.seed = seed
        self.noise_rng = np.random.default_rng([seed, NOISE_STREAM])  # sensor noise only: physics stays deterministic
        self.model, self.objects = build_model(scene)
        m = self.model
        d = self.data = mujoco.MjData(m)
        self.arm = arm = ArmIndices.of(m)
        if not all(isinstance(i, slice) for i in (arm.qpos, arm.dof, arm.actuator, arm.finger_actuator, arm.finger_qpos)):
            raise ValueError("the robot model must declare the arm's joints and actuators, and the fingers', in blocks")
        # views, read and written between physics steps
        self._qpos, self._q_arm, self._q_fingers = d.qpos, d.qpos[arm.qpos], d.qpos[arm.finger_qpos]
        self._dq_arm = d.qvel[arm.dof]
        self._ctrl_arm, self._ctrl_fingers = d.ctrl[arm.actuator], d.ctrl[arm.finger_actuator]
        self._unstable_counts = d.warning.number[UNSTABLE_WARNINGS]
        # the servo's gains as compiled (scene_builder): ctrl = q_ref + KD / KP dq_ff
        self._servo_gain = m.actuator_gainprm[arm.actuator, 0].copy()
        self._servo_bias = m.actuator_biasprm[arm.actuator, :3].copy()
        self._kd_kp = self._servo_bias[:, 2] / self._servo_bias[:, 1]
        self._torque_gains = False
        self._tcp = m.site(TCP_SITE).id
        f_adr, t_adr = m.sensor("wrist_force").adr[0], m.sensor("wrist_torque").adr[0]
        if t_adr != f_adr + 3:
            raise ValueError("the robot model must declare wrist_torque right after wrist_force")
        self._wrench_raw = d.sensordata[f_adr:f_adr + 6]  # a view: current after every physics step
        self._wrench_history = [_SensorHistory(m, d, name) for name in WRIST_SENSORS]
        if len({h.n for h in self._wrench_history}) != 1:
            raise ValueError(f"the sensors {WRIST_SENSORS} must keep histories of one length")
        self._wrench_weights = _LowPassWeights(m.opt.timestep / WRENCH_FILTER_S, self._wrench_history[0].n)
        self._bodies = {o.name: m.body(o.name).id for o in self.objects}
        fixture_bodies = {m.body(f.name).id for f in scene.fixtures}
        self._fixture_sites = [i for i in range(m.nsite) if m.site_bodyid[i] in fixture_bodies]
        self._limit_rows = mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT
        self.contacts = ContactLog(m, ARM_BODY, {o.name for o in self.objects})

        self._q_arm[:] = scene.q_init
        half = scene.gripper_width_init / 2.0
        self._q_fingers[:] = half
        self.q_ref = scene.q_init.copy()  # [rad] position-servo reference
        self.finger_ref = half  # [m] ramped finger target
        self.finger_goal = half  # [m]
        self.set_gripper_force(GRIPPER_FORCE_DEFAULT)
        self._ctrl_fingers[:] = half
        self._ctrl_arm[:] = self.q_ref  # the arm held, as it will be
        mujoco.mj_forward(m, d)
        for h, raw in zip(self._wrench_history, (self._wrench_raw[:3], self._wrench_raw[3:])):
            h.values[:] = raw  # the filtered reading starts on the held arm's raw one
        self.unstable = False

    # ---- commands
    def set_gripper_force(self, force: float) -> None:
        """Per-finger force limit [N] (the messages bound it by GRIPPER_FORCE_MAX)."""
        self.model.actuator_forcerange[self.arm.finger_actuator] = [-force, force]

    def step(self, req: StepRequest, after_target: Callable[[], None] | None = None) -> StepReply:
        """Hold each target for ``n_steps`` physics steps; the state returned is the final one.

        The servo is MuJoCo's actuators (scene_builder), acting on the current state inside every
        physics step. A target sets their setpoints once and MuJoCo runs its steps, unless a setpoint
        moves between them (the finger ramp, velocity mode): then Python moves it every step."""
        if self.unstable:
            raise KpamError(ErrorCode.UNSTABLE, f"world {self.world_id!r} diverged earlier: reset it")
        targets, clamped = _targets_within_limits(req)
        widths, clamped_w = (None, False) if req.gripper_width is None else _check_limits(
            req.gripper_width[:, None], np.zeros(1), np.full(1, GRIPPER_WIDTH_MAX), "StepRequest.gripper_width", req.clamp)
        if req.expect_q_cmd is not None and np.abs(req.expect_q_cmd - self.q_ref).max() > EXPECT_TOL:
            raise KpamError(ErrorCode.CONFLICT, f"servo reference is {np.round(self.q_ref, 4).tolist()}, "
                            f"not the expected {np.round(req.expect_q_cmd, 4).tolist()}; nothing was stepped")
        if req.gripper_force is not None:
            self.set_gripper_force(req.gripper_force)
        n = len(targets)
        q_trace, t_trace, w_trace = (np.empty((n, 7)), np.empty(n), np.empty(n)) if req.record else (None, None, None)
        m, d = self.model, self.data
        unstable_before = self._unstable_counts.tolist()
        status, message, tracking_err = StepStatus.OK, "", 0.0
        if req.abort_force is not None:
            force_ref_S = self._force_S() if req.force_ref_S is None else req.force_ref_S
        position, torque = req.mode is ControlMode.POSITION, req.mode is ControlMode.TORQUE
        self._use_torque_gains(torque)
        if position:
            ctrl = targets if req.dq_ff is None else targets + self._kd_kp * req.dq_ff
        elif torque:
            ctrl = targets  # added to the gravity compensation, the sum clamped to TAU_MAX
        else:
            ctrl = None
            self.q_ref = np.clip(self.q_ref, Q_MIN, Q_MAX)  # after torque mode, q may be a little beyond a limit
        for k in range(n):
            if widths is not None:
                self.finger_goal = float(widths[k, 0]) / 2.0
            dq_ref = None  # a velocity target: q_ref moves every physics step
            if position:
                self.q_ref = targets[k]
            if ctrl is not None:
                self._ctrl_arm[:] = ctrl[k]
            elif targets[k].any():
                dq_ref = targets[k]
            else:
                self._ctrl_arm[:] = self.q_ref
            ramping = self.finger_ref != self.finger_goal
            if not ramping:
                self._ctrl_fingers[:] = self.finger_ref - self._squeeze()
            if ramping or dq_ref is not None:
                self._step_moving_setpoints(req.n_steps, dq_ref)
            else:
                mujoco.mj_step(m, d, req.n_steps)
            if torque:
                self.q_ref = self._q_arm.copy()
            self.contacts.update(d)
            if after_target is not None:
                after_target()
            if req.record:
                q_trace[k], t_trace[k], w_trace[k] = self._q_arm, d.time, self._q_fingers.sum()
            # (a sum is not finite if an element is not, or beyond 1e308: far past MuJoCo's own bad-qpos bound)
            if self._unstable_counts.tolist() != unstable_before or not math.isfinite(self._qpos.sum()):
                self.unstable = True
                status, message = StepStatus.UNSTABLE, f"MuJoCo diverged at t = {d.time:.3f} s (target {k}); reset the world"
                break
            if position:
                err = float(np.abs(self._q_arm - targets[k]).max())
                tracking_err = max(tracking_err, err)
                if req.abort_tracking_err is not None and err > req.abort_tracking_err:
                    status, message = StepStatus.TRACKING, f"|q - target| = {err:.3f} rad at target {k} of {n}: stopped there"
                    break
            if req.abort_force is not None:
                delta_S = self._force_S() - force_ref_S
                change = float(np.linalg.norm(delta_S) if req.force_axis_S is None else abs(delta_S @ req.force_axis_S))
                if change > req.abort_force:
                    status, message = StepStatus.CONTACT, f"wrist force changed by {change:.2f} N at target {k} of {n}: stopped there"
                    break
            if (position and req.still_from is not None and k >= req.still_from and err <= req.still_err
                    and float(np.abs(self._dq_arm).max()) < req.still_dq):
                status = StepStatus.STILL
                break
        if req.record and k < n - 1:
            q_trace, t_trace, w_trace = q_trace[:k + 1], t_trace[:k + 1], w_trace[:k + 1]
        mujoco.mj_forward(m, d)  # poses, sensors and contact forces of the final state
        return StepReply(status, self.state(), clamped or clamped_w, tracking_err, q_trace, t_trace, w_trace, message, k + 1)

    def _use_torque_gains(self, torque: bool) -> None:
        """Torque mode: the arm actuators pass ctrl through (gain 1, no bias) on top of the gravity
        compensation; otherwise they are the joint-impedance servo."""
        if torque != self._torque_gains:
            a = self.arm.actuator
            self.model.actuator_gainprm[a, 0] = 1.0 if torque else self._servo_gain
            self.model.actuator_biasprm[a, :3] = 0.0 if torque else self._servo_bias
            self._torque_gains = torque

    def _step_moving_setpoints(self, n_steps: int, dq_ref: np.ndarray | None) -> None:
        """Physics steps one at a time, moving the finger target along its ramp (GRIPPER_SPEED) until
        it reaches its goal and, given ``dq_ref``, integrating the velocity-mode reference."""
        m, d, dt = self.model, self.data, self.model.opt.timestep
        ramp = GRIPPER_SPEED / 2.0 * dt  # [m] per finger and step
        for _ in range(n_steps):
            if dq_ref is not None:
                q_ref = self.q_ref + dq_ref * dt
                at_limit = (q_ref < Q_MIN) | (q_ref > Q_MAX)
                self.q_ref = np.clip(q_ref, Q_MIN, Q_MAX)
                self._ctrl_arm[:] = self.q_ref + self._kd_kp * np.where(at_limit, 0.0, dq_ref)
            if self.finger_ref != self.finger_goal:
                self.finger_ref += min(max(self.finger_goal - self.finger_ref, -ramp), ramp)
                self._ctrl_fingers[:] = self.finger_ref
            mujoco.mj_step(m, d)

    def _squeeze(self) -> np.ndarray | float:
        """[m] per finger below the reference, once the ramp has reached its goal: a finger held open by
        an object is commanded force / kp further in, so that it presses with the force limit (the
        position servo alone would press with kp × the few mm it is short of its goal). Set per target."""
        limit = self.finger_goal + FINGER_BLOCKED
        if max(self._q_fingers.tolist()) <= limit:
            return 0.0
        force = self.model.actuator_forcerange[self.arm.finger_actuator, 1]
        return np.where(self._q_fingers > limit, force / self.model.actuator_gainprm[self.arm.finger_actuator, 0], 0.0)

    # ---- observations
    @property
    def wrench_S(self) -> np.ndarray:
        """[N, N m] the wrist F/T reading: the raw sensor through a first-order low-pass of
        WRENCH_FILTER_S, updated every physics step (as an F/T driver filters: raw, the pad contacts
        of a held load chatter with ~2 N spikes of a few ms). It is evaluated when read, from MuJoCo's
        history of the raw readings: the filter's impulse response over the last n physics steps."""
        return np.concatenate([self._wrench_weights.at(h) for h in self._wrench_history])

    def _force_S(self) -> np.ndarray:
        """[N] the force part of wrench_S."""
        return self._wrench_weights.at(self._wrench_history[0])

    def state(self) -> RobotState:
        d = self.data
        X_WG = make_X(d.site_xmat[self._tcp].reshape(3, 3), d.site_xpos[self._tcp])
        return RobotState(
            time=float(d.time),
            q=self._q_arm.copy(),
            dq=d.qvel[self.arm.dof].copy(),
            q_cmd=np.array(self.q_ref, dtype=float),
            tau_ext=self._external_torques(),
            wrench_S=self.wrench_S,
            gripper_width=float(self._q_fingers.sum()),
            X_WG=X_WG,
        )

    def _external_torques(self) -> np.ndarray:
        """Generalised constraint forces on the arm joints without the joint-limit ones [N m]:
        what a joint torque sensor reads beyond the robot's own dynamics."""
        d = self.data
        force = d.efc_force.copy()
        force[d.efc_type == self._limit_rows] = 0.0
        tau = np.zeros(self.model.nv)
        mujoco.mj_mulJacTVec(self.model, d, tau, force)
        return tau[self.arm.dof]

    def truth(self) -> WorldTruth:
        objects = {}
        for i, o in enumerate(self.objects, start=1):
            b = self._bodies[o.name]
            X_WO = from_pos_quat(self.data.xpos[b], self.data.xquat[b])
            objects[o.name] = ObjectTruth(
                category=o.category,
                X_WO=X_WO,
                keypoints_W={k: apply(X_WO, p) for k, p in o.keypoints_O.items()},
                params={k: float(v) for k, v in vars(o.params).items() if isinstance(v, (int, float))},
                segmentation_id=i,
            )
        return WorldTruth(world_id=self.world_id, time=float(self.data.time), objects=objects, contacts=self.contacts.spans(),
                          contacts_dropped=self.contacts.dropped)

    def reset_reply(self) -> ResetReply:
        cams = [self.model.camera(i).name for i in range(self.model.ncam)]
        d = self.data
        frames = {self.model.site(i).name: make_X(d.site_xmat[i].reshape(3, 3), d.site_xpos[i]) for i in self._fixture_sites}
        return ResetReply(self.world_id, self.state(), [o.name for o in self.objects], cams, float(self.model.opt.timestep), frames)


class _SensorHistory:
    """Views on one sensor's history buffer in mjData.history (nsample > 0, no delay): MuJoCo writes
    [user, cursor, times (n), values (n, dim)], a ring with the newest sample at ``cursor``, once per
    physics step (engine_util_misc.c, mju_historyInsert); tests/test_actuator_servo.py checks the
    filtered reading against a recursive filter of the raw one, step by step."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, name: str):
        s = model.sensor(name)
        self.n = int(model.sensor_history[s.id, 0])
        if self.n == 0 or model.sensor_delay[s.id] != 0.0 or model.sensor_interval[s.id, 0] != 0.0:
            raise ValueError(f"sensor {name!r}: the world's filter needs a history buffer without delay or interval")
        dim = int(model.sensor_dim[s.id])
        buf = data.history[model.sensor_historyadr[s.id]:][:2 + self.n * (1 + dim)]
        self.cursor = buf[1:2]
        self.values = buf[2 + self.n:].reshape(self.n, dim)


class _LowPassWeights:
    """A first-order low-pass (gain g per step) as weights on the last n samples, sample i steps
    old weighing g (1 - g)^i: exact for the recursive filter up to (1 - g)^n (normalised so that a
    constant input reads as itself)."""

    def __init__(self, gain: float, n: int):
        decay = (1.0 - gain) ** np.arange(n)
        if decay[-1] * (1.0 - gain) > 1e-15:
            raise ValueError(f"a {n}-sample history is too short for a low-pass gain of {gain:.3g} per step")
        by_age = decay / decay.sum()
        self.n = n
        self._twice = np.concatenate([by_age[::-1], by_age[::-1]])  # slice [n-1-c, 2n-1-c): weights of the ring's slots

    def at(self, h: _SensorHistory) -> np.ndarray:
        c = int(h.cursor[0])
        return self._twice[self.n - 1 - c:2 * self.n - 1 - c] @ h.values


def _targets_within_limits(req: StepRequest) -> tuple[np.ndarray, bool]:
    if req.mode is ControlMode.POSITION:
        targets, clamped = _check_limits(req.targets, Q_MIN, Q_MAX, "StepRequest.targets (q)", req.clamp)
        if req.dq_ff is not None:
            _check_limits(req.dq_ff, -DQ_MAX, DQ_MAX, "StepRequest.dq_ff", clamp=False)
        return targets, clamped
    if req.mode is ControlMode.VELOCITY:
        return _check_limits(req.targets, -DQ_MAX, DQ_MAX, "StepRequest.targets (dq)", req.clamp)
    return _check_limits(req.targets, -TAU_MAX, TAU_MAX, "StepRequest.targets (tau)", req.clamp)


def _check_limits(values: np.ndarray, lo: np.ndarray, hi: np.ndarray, name: str, clamp: bool) -> tuple[np.ndarray, bool]:
    """Clamp into [lo, hi], or refuse with OUT_OF_LIMITS naming the first offending joint (values
    within LIMIT_ROUNDING outside are rounding, clamped silently)."""
    bad = (values < lo - LIMIT_ROUNDING) | (values > hi + LIMIT_ROUNDING)
    if not bad.any():
        return np.clip(values, lo, hi), False
    if clamp:
        return np.clip(values, lo, hi), True
    row, joint = np.argwhere(bad)[0]
    raise KpamError(
        ErrorCode.OUT_OF_LIMITS,
        f"{name}[{row}, {joint}] = {values[row, joint]:.4g} outside [{lo[joint]:.4g}, {hi[joint]:.4g}] "
        "(send clamp=true to clamp instead)",
    )
