"""One MuJoCo world: the robot's joint-impedance servo, lockstep stepping, sensors, truth."""

from __future__ import annotations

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
    joint_impedance_torque,
)
from services.simulator.scene_builder import build_model

UNSTABLE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)
ZERO7 = np.zeros(7)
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
        _check_limits(scene.q_init[None], Q_MIN, Q_MAX, "SceneSpec.q_init", clamp=False)
        self.world_id = world_id
        self.seed = seed
        self.noise_rng = np.random.default_rng([seed, NOISE_STREAM])  # sensor noise only: physics stays deterministic
        self.model, self.objects = build_model(scene)
        self.data = mujoco.MjData(self.model)
        self.arm = ArmIndices.of(self.model)
        self._finger_qpos = np.array([self.model.joint(f"wsg_{s}").qposadr[0] for s in ("left", "right")])
        self._tcp = self.model.site(TCP_SITE).id
        f_adr, t_adr = self.model.sensor("wrist_force").adr[0], self.model.sensor("wrist_torque").adr[0]
        if t_adr != f_adr + 3:
            raise ValueError("the robot model must declare wrist_torque right after wrist_force")
        self._wrench_raw = self.data.sensordata[f_adr:f_adr + 6]  # a view: current after every mj_step2
        self._bodies = {o.name: self.model.body(o.name).id for o in self.objects}
        fixture_bodies = {self.model.body(f.name).id for f in scene.fixtures}
        self._fixture_sites = [i for i in range(self.model.nsite) if self.model.site_bodyid[i] in fixture_bodies]
        self._limit_rows = mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT

        self.data.qpos[self.arm.qpos] = scene.q_init
        half = scene.gripper_width_init / 2.0
        self.data.qpos[self._finger_qpos] = half
        self.q_ref = scene.q_init.copy()  # [rad] position-servo reference
        self.finger_ref = half  # [m] ramped finger target
        self.finger_goal = half  # [m]
        self.set_gripper_force(GRIPPER_FORCE_DEFAULT)
        self.data.ctrl[self.arm.finger_actuator] = half
        mujoco.mj_forward(self.model, self.data)
        self._servo(ControlMode.POSITION, self.q_ref, ZERO7, self.model.opt.timestep)  # the arm held, as it will be
        mujoco.mj_forward(self.model, self.data)
        self.wrench_S = self._wrench_raw.copy()  # [N, N m] the filtered wrist F/T reading, from the held arm's
        self.unstable = False

    # ---- commands
    def set_gripper_force(self, force: float) -> None:
        """Per-finger force limit [N] (the messages bound it by GRIPPER_FORCE_MAX)."""
        self.model.actuator_forcerange[self.arm.finger_actuator] = [-force, force]

    def step(self, req: StepRequest, after_target: Callable[[], None] | None = None) -> StepReply:
        """Hold each target for ``n_steps`` physics steps; the state returned is the final one.

        Each physics step is mj_step1 (kinematics and bias forces of the current state), the
        servo, then mj_step2: the servo never acts on a stale state."""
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
        m, d, dt = self.model, self.data, self.model.opt.timestep
        warnings_before = self._instability_warnings()
        status, message, tracking_err = StepStatus.OK, "", 0.0
        if req.abort_force is not None:
            force_ref_S = self.wrench_S[:3].copy() if req.force_ref_S is None else req.force_ref_S
        gain = dt / WRENCH_FILTER_S
        for k, target in enumerate(targets):
            if widths is not None:
                self.finger_goal = float(widths[k, 0]) / 2.0
            dq_ff = ZERO7 if req.dq_ff is None else req.dq_ff[k]
            if req.mode is ControlMode.POSITION:
                self.q_ref = target
            for _ in range(req.n_steps):
                mujoco.mj_step1(m, d)
                self._servo(req.mode, target, dq_ff, dt)
                mujoco.mj_step2(m, d)
                self.wrench_S += gain * (self._wrench_raw - self.wrench_S)
            if after_target is not None:
                after_target()
            if req.record:
                q_trace[k], t_trace[k], w_trace[k] = d.qpos[self.arm.qpos], d.time, d.qpos[self._finger_qpos].sum()
            if self._instability_warnings() > warnings_before or not np.isfinite(d.qpos).all():
                self.unstable = True
                status, message = StepStatus.UNSTABLE, f"MuJoCo diverged at t = {d.time:.3f} s (target {k}); reset the world"
                break
            if req.mode is ControlMode.POSITION:
                err = float(np.abs(d.qpos[self.arm.qpos] - target).max())
                tracking_err = max(tracking_err, err)
                if req.abort_tracking_err is not None and err > req.abort_tracking_err:
                    status, message = StepStatus.TRACKING, f"|q - target| = {err:.3f} rad at target {k} of {n}: stopped there"
                    break
            if req.abort_force is not None:
                delta_S = self.wrench_S[:3] - force_ref_S
                change = float(np.linalg.norm(delta_S) if req.force_axis_S is None else abs(delta_S @ req.force_axis_S))
                if change > req.abort_force:
                    status, message = StepStatus.CONTACT, f"wrist force changed by {change:.2f} N at target {k} of {n}: stopped there"
                    break
        if req.record and k < n - 1:
            q_trace, t_trace, w_trace = q_trace[:k + 1], t_trace[:k + 1], w_trace[:k + 1]
        mujoco.mj_forward(m, d)  # poses, sensors and contact forces of the final state
        return StepReply(status, self.state(), clamped or clamped_w, tracking_err, q_trace, t_trace, w_trace, message)

    def _instability_warnings(self) -> int:
        """How often MuJoCo found a bad qpos/qvel/qacc (it then resets the data itself)."""
        return sum(int(self.data.warning[w].number) for w in UNSTABLE_WARNINGS)

    def _servo(self, mode: ControlMode, target: np.ndarray, dq_ff: np.ndarray, dt: float) -> None:
        """The robot's joint controller for one physics step (after mj_step1)."""
        d, arm = self.data, self.arm
        if mode is ControlMode.POSITION:
            tau = joint_impedance_torque(d, arm, target, dq_ff)
        elif mode is ControlMode.VELOCITY:
            q_ref = self.q_ref + target * dt
            at_limit = (q_ref < Q_MIN) | (q_ref > Q_MAX)
            self.q_ref = np.clip(q_ref, Q_MIN, Q_MAX)
            tau = joint_impedance_torque(d, arm, self.q_ref, np.where(at_limit, 0.0, target))
        else:
            self.q_ref = d.qpos[arm.qpos].copy()
            tau = np.clip(target + d.qfrc_bias[arm.dof], -TAU_MAX, TAU_MAX)
        d.ctrl[arm.actuator] = tau
        if self.finger_ref != self.finger_goal:
            step = GRIPPER_SPEED / 2.0 * dt  # per finger
            self.finger_ref += min(max(self.finger_goal - self.finger_ref, -step), step)
        d.ctrl[arm.finger_actuator] = self.finger_ref - self._squeeze()

    def _squeeze(self) -> np.ndarray | float:
        """[m] per finger below the reference: once the ramp has reached its goal, a finger held open
        by an object is commanded force / kp further in, so that it presses with the force limit (the
        position servo alone would press with kp × the few mm it is short of its goal)."""
        if self.finger_ref != self.finger_goal:
            return 0.0
        blocked = self.data.qpos[self._finger_qpos] > self.finger_goal + FINGER_BLOCKED
        if not blocked.any():
            return 0.0
        force = self.model.actuator_forcerange[self.arm.finger_actuator, 1]
        return np.where(blocked, force / self.model.actuator_gainprm[self.arm.finger_actuator, 0], 0.0)

    # ---- observations
    def state(self) -> RobotState:
        d = self.data
        X_WG = make_X(d.site_xmat[self._tcp].reshape(3, 3), d.site_xpos[self._tcp])
        return RobotState(
            time=float(d.time),
            q=d.qpos[self.arm.qpos].copy(),
            dq=d.qvel[self.arm.dof].copy(),
            q_cmd=np.array(self.q_ref, dtype=float),
            tau_ext=self._external_torques(),
            wrench_S=self.wrench_S.copy(),
            gripper_width=float(d.qpos[self._finger_qpos].sum()),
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
        return WorldTruth(world_id=self.world_id, time=float(self.data.time), objects=objects)

    def reset_reply(self) -> ResetReply:
        cams = [self.model.camera(i).name for i in range(self.model.ncam)]
        d = self.data
        frames = {self.model.site(i).name: make_X(d.site_xmat[i].reshape(3, 3), d.site_xpos[i]) for i in self._fixture_sites}
        return ResetReply(self.world_id, self.state(), [o.name for o in self.objects], cams, float(self.model.opt.timestep), frames)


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
