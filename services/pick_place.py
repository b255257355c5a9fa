"""The kPAM pick-and-place episode (thesis ch. 3), a client of the services.

1. reset a held-out instance (``split_object_scene``), let it settle;
2. look: the wrist camera over the table finds the object, then three views aimed at it, as the
   training views were taken (``services.perception.datagen``), give keypoints and the local cloud,
   fused (perception sees only RGB-D and calibration); a lying object's end keypoints then refit to
   the fused cloud (``services.perception.lying_axis``);
3. plan: T_action from the kPAM optimisation on the keypoints (planner), keypoint-guided grasps (planner);
4. pick: pre-grasp, grasp, close, lift; place: the gripper goes to T_action X_WG (the object is held
   rigidly), over a carry height to the task's approach pose, then straight to the place pose;
   release, retreat;
5. score on the ground truth: the task's success checks, keypoint and placement errors.

``method="pose"`` is the 6-DoF pose baseline (thesis 3.4): the detected keypoints are replaced by
those of the category template fitted to the cloud, and the same task is solved on them.
Failures are categorised: perception, planning, grasp, execution.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.errors import ErrorCode, KpamError
from common.geometry import apply, inv, make_X, rot_axis_angle
from common.messages import ControlMode, DetectReply, DetectRequest, ExecStatus, FitTemplateRequest, GraspRequest, KpamRequest, PathKind, StepRequest, StepStatus
from common.objects.mug import is_small
from common.objects.registry import get_category
from common.robot.model import GRIPPER_WIDTH_MAX, Q_HOME, WRIST_CAMERA
from common.scenes import look_at, split_object_scene
from services.controller.core import PHYSICS_DT
from services.episode import GRIP_FORCE, LIFT_HEIGHT, Clock, PhaseFailed, Recorder, executed
from services.perception.lying_axis import refit_lying_ends
from services.planner.grasp import gripper_corners_G
from services.stack import Stack
from services.task_episode import EpisodeSpec, load_episode

LOOK_RAISE = 0.2  # [m] the overview: the wrist camera's home pose raised this much (the whole region in view)
VIEW_DISTANCE = 0.5  # [m] aimed view: camera to the object's keypoint centroid (inside datagen's range)
# Aimed views (inside datagen's ranges), tried in turn until IK reaches one: elevation above the
# horizontal, azimuth (the side facing the object's most telling keypoint first), roll about the optical axis.
VIEW_ELEVATIONS = np.radians([60.0, 75.0])  # [rad]
VIEW_AZIMUTHS = np.radians(np.arange(0.0, 360.0, 45.0))  # [rad] in W
VIEW_ROLLS = np.radians([0.0, 45.0, -45.0, 90.0, -90.0])  # [rad]
N_VIEWS = 3  # aimed views fused
MAX_GRASPS = 24  # grasp candidates asked for (each with IK); the first that `_placeable` accepts is used (a lying
# mug's first 8 can all be body grasps low enough to set the hand on the shelf at the place)
DROOP_MAX = 0.01  # [m] a larger static tcp error at the approach is not droop (a contact?): not compensated
FACING = {"mug": "handle_center", "shoe": "heel_top"}  # the keypoint whose side the views favour
IMAGE_SIZE = (320, 240)  # [px] perception frames
SETTLE_S = 1.0  # [s] simulated, before looking (a lying object rolls to rest) and after release
PLACE_SPEED = 0.15  # fraction of the limits on the approach-to-place and retreat lines
GUARDED_SPEED = 0.05  # fraction of the limits on a guarded line (the wrist feels the load's inertia, m a, as a force)
CARRY_SPEED = 0.15  # fraction of the limits while the object hangs in the gripper
CARRY_RAISES = (0.20, 0.12, 0.06)  # [m] the carry height: this much above the higher of the lift and the approach
# poses, the first whose two carry poses have IK (a high approach pose leaves little reach above it). Not the first
# with straight lines: a low carry with a straight line can knock the load on the fixture it is carried to.
RETREATS = (0.10, 0.05)  # [m] back along the gripper's approach axis after release, the first with a straight path
# (5 cm already takes the pads, at most 3 cm deep, off what they held)
SEARCH_BACKOFF = 0.015  # [m] a blocked insertion backs off this much along the approach before its next try
RELEASE_MARGIN = 0.02  # [m] opening beyond the grasp width on release
LIFTED_MIN = 0.05  # [m] the object must rise this much with the gripper, else the grasp failed
SUPPORT_CLEARANCE = 0.01  # [m] the gripper's boxes at the place pose stay this far above the task's support surface
PERCEPTION_TOL = 0.02  # [m] a failed episode whose worst keypoint error exceeds this is a perception failure
CATEGORIES = ("perception", "planning", "grasp", "execution")


@dataclass
class PickPlaceResult:
    task: str
    seed: int
    method: str
    lying: bool
    instance_seed: int = 0
    subset: str = ""  # mugs: "small" (handle opening under 2 cm, common.objects.mug.is_small) or "regular"
    success: bool = False
    failure: str = ""  # one of CATEGORIES when not a success
    reason: str = ""
    keypoint_errors: dict[str, float] = field(default_factory=dict)  # [m] planned-on (detected, or the fitted template's) vs true
    placement_errors: dict[str, float] = field(default_factory=dict)  # [m] final true keypoints vs task targets
    failed_checks: list[str] = field(default_factory=list)
    perception_latency_s: float = 0.0  # [s]
    kpam_solve_s: float = 0.0  # [s]
    place_yaw_deg: float = 0.0  # [deg] the yaw search's turn of the place (0: kPAM's T_action)
    ends_refit: bool = False  # the detected end keypoints were refit to the cloud (a lying object)
    sim_time: float = 0.0  # [s]
    wall_time: float = 0.0  # [s]
    timings: dict[str, float] = field(default_factory=dict)  # [s] wall per phase

    def to_dict(self) -> dict:
        return asdict(self)


class _Failed(Exception):
    def __init__(self, category: str, reason: str):
        super().__init__(reason)
        self.category, self.reason = category, reason


def _phase(category: str, call, *args, **kw):
    """``call(*args, **kw)``; a typed error or a failed motion becomes a ``_Failed`` of ``category``."""
    try:
        return call(*args, **kw)
    except KpamError as exc:
        raise _Failed(category, f"{exc.code.value}: {exc.message}") from None
    except PhaseFailed as exc:
        raise _Failed(category, str(exc)) from None


class _Episode:
    """The state an episode's phases share: the commanded configuration, the measured grasp."""

    def __init__(self, stack: Stack, spec: EpisodeSpec, world_id: str, seed: int):
        self.stack, self.spec, self.world_id, self.seed = stack, spec, world_id, seed
        self.q = Q_HOME.copy()  # [rad] commanded arm configuration
        self.X_WG_grasp = np.eye(4)  # the gripper once closed on the object (measured)
        self.X_WG_lifted = np.eye(4)  # the lift's goal

    def hold(self, duration: float):
        reply = self.stack.step(self.world_id, StepRequest(ControlMode.POSITION, self.q[None], n_steps=round(duration / PHYSICS_DT)))
        if reply.status is StepStatus.UNSTABLE:
            raise _Failed("execution", reply.message)
        return reply

    def plan(self, X_WG: np.ndarray, kind: PathKind, phase: str) -> np.ndarray:
        """A path from the commanded configuration to X_WG; a planning failure names ``phase``."""
        try:
            return _phase("planning", self.stack.plan, self.q, X_WG, kind, seed=self.seed).path
        except _Failed as exc:
            raise _Failed(exc.category, f"{phase}: {exc.reason}") from None

    def move(self, X_WG: np.ndarray, kind: PathKind, phase: str, category: str, speed: float = 0.5):
        return self.follow(self.plan(X_WG, kind, phase), phase, category, speed)

    def follow(self, path: np.ndarray, phase: str, category: str, speed: float = 0.5):
        done = _phase(category, lambda: executed(self.stack.execute(self.world_id, path, speed=speed), phase))
        self.q = done.state.q_cmd
        return done

    def guarded(self, X_WG: np.ndarray, axis_W: np.ndarray, force: float, phase: str):
        """A straight line to X_WG that stops where the wrist force along the unit ``axis_W`` changes by
        more than ``force`` [N] (a load coming to rest across the axis does not stop it): the reply,
        DONE or CONTACT."""
        path = self.plan(X_WG, PathKind.CARTESIAN, phase)
        axis_S = X_WG[:3, :3].T @ axis_W  # a line keeps the orientation, and the sensor frame S is aligned with G
        reply = _phase("execution", self.stack.execute, self.world_id, path, speed=GUARDED_SPEED, abort_force=force,
                       force_axis_S=axis_S)
        if reply.status is not ExecStatus.CONTACT:
            _phase("execution", executed, reply, phase)
        self.q = reply.state.q_cmd  # on a contact, the controller holds the arm where it stopped
        return reply

    def carry(self, X_WG: np.ndarray, phase: str):
        """A straight line to X_WG at CARRY_SPEED, or a joint move where the line has no IK: a joint
        move may swing the load low, into the fixtures."""
        try:
            return self.move(X_WG, PathKind.CARTESIAN, phase, "execution", speed=CARRY_SPEED)
        except _Failed as exc:
            if exc.category != "planning":
                raise
        return self.move(X_WG, PathKind.JOINT, phase, "execution", speed=CARRY_SPEED)

    def reachable(self, X_GC: np.ndarray, views_WC: list[np.ndarray]) -> np.ndarray | None:
        """A joint path to the first of ``views_WC`` the planner reaches, or None."""
        for X_WC in views_WC:
            try:
                return self.stack.plan(self.q, X_WC @ inv(X_GC), PathKind.JOINT, seed=self.seed).path
            except KpamError:
                continue
        return None

    def look(self, path: np.ndarray, phase: str) -> DetectReply:
        """Move the wrist camera along a joint path, render and detect."""
        self.follow(path, phase, "planning")
        frame = self.stack.render(self.world_id, WRIST_CAMERA, *IMAGE_SIZE)
        req = DetectRequest(self.spec.category, frame.rgb, frame.depth, frame.K, frame.X_WC)
        return _phase("perception", self.stack.detect, req)

    def look_around(self, X_GC: np.ndarray, coarse_W: dict[str, np.ndarray]) -> DetectReply:
        """N_VIEWS aimed views at the coarse keypoints' centroid (the first reachable roll of each
        direction, the category's FACING keypoint's side first), fused: the per-axis median of each
        keypoint across the views, the clouds together."""
        aim_W = np.mean(list(coarse_W.values()), axis=0)
        facing_W = coarse_W[FACING[self.spec.category]] - aim_W if self.spec.category in FACING else -aim_W
        replies = []
        for group in aimed_views(aim_W, facing_W):
            path = self.reachable(X_GC, group)
            if path is not None:
                replies.append(self.look(path, f"view {len(replies) + 1}"))
            if len(replies) == N_VIEWS:
                break
        if not replies:
            raise _Failed("planning", "no aimed wrist-camera view of the object is reachable")
        names = replies[0].keypoints_W
        return DetectReply({k: np.median([r.keypoints_W[k] for r in replies], axis=0) for k in names},
                           {k: replies[-1].keypoints_uvz[k] for k in names},
                           float(np.mean([r.latency_s for r in replies])), replies[-1].mask_area,
                           np.vstack([r.points_W for r in replies]))


def aimed_views(aim_W: np.ndarray, facing_W: np.ndarray) -> list[list[np.ndarray]]:
    """X_WC looking at ``aim_W`` from VIEW_DISTANCE, one group per direction, the directions whose
    azimuth is nearest ``facing_W`` (horizontal: where the camera should be) first; per group one
    pose per roll in VIEW_ROLLS."""
    facing = np.arctan2(facing_W[1], facing_W[0])
    azimuths = sorted(VIEW_AZIMUTHS, key=lambda a: abs(np.angle(np.exp(1j * (a - facing)))))
    groups = []
    for azimuth in azimuths:
        for elevation in VIEW_ELEVATIONS:
            direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
            X_WC = look_at(aim_W + VIEW_DISTANCE * direction, aim_W)
            groups.append([X_WC @ make_X(rot_axis_angle([0, 0, 1], roll)) for roll in VIEW_ROLLS])
    return groups


def run_pick_place(stack: Stack, task: str, seed: int, split: str = "test", method: str = "kpam", lying: bool = False,
                   world_id: str = "eval", video: Path | None = None) -> PickPlaceResult:
    """One physical pick-and-place episode; never raises for a failed episode, only for a broken stack."""
    if method not in ("kpam", "pose"):
        raise ValueError(f"method {method!r}: one of 'kpam', 'pose'")
    t0, clock = time.perf_counter(), Clock()
    spec = load_episode(task)
    scene = split_object_scene(spec.category, split, seed, lying)
    instance_seed = scene.objects[0].instance_seed
    result = PickPlaceResult(task, seed, method, lying, instance_seed, subset_of(spec.category, instance_seed))
    reset = stack.reset(world_id, scene, seed)
    X_WF = reset.fixture_frames
    recorder = Recorder(stack, world_id) if video else None
    ep = _Episode(stack, spec, world_id, seed)
    name = scene.objects[0].name
    try:
        ep.hold(SETTLE_S)
        X_WC_home = stack.render(world_id, WRIST_CAMERA, 8, 8, depth=False).X_WC
        X_GC = inv(reset.state.X_WG) @ X_WC_home
        clock.lap("reset")
        X_WC_overview = X_WC_home @ make_X(p=inv(X_WC_home)[:3, :3] @ [0.0, 0.0, LOOK_RAISE])
        first = ep.look(_phase("planning", stack.plan, ep.q, X_WC_overview @ inv(X_GC), PathKind.JOINT, seed=seed).path,
                        "overview")
        found = ep.look_around(X_GC, first.keypoints_W)
        keypoints_W, result.ends_refit = refit_lying_ends(spec.category, found.keypoints_W, found.points_W)
        truth = stack.truth(world_id).objects[name]
        result.perception_latency_s = found.latency_s
        if method == "pose":
            fit = _phase("perception", stack.fit_template, FitTemplateRequest(spec.category, found.points_W, keypoints_W, seed))
            keypoints_W = fit.keypoints_W
        result.keypoint_errors = {k: float(np.linalg.norm(p - truth.keypoints_W[k])) for k, p in keypoints_W.items()}
        clock.lap("perception")
        sol = _phase("planning", stack.kpam, KpamRequest(task, keypoints_W={k: keypoints_W[k] for k in spec.kpam.keypoints},
                                                         fixture_frames=X_WF))
        result.kpam_solve_s = sol.solve_time_s
        grasps = _phase("planning", stack.grasp, GraspRequest(spec.category, found.points_W, keypoints_W, q_seed=ep.q,
                                                              seed=seed, max_candidates=MAX_GRASPS,
                                                              precise_keypoint=spec.precise_keypoint))
        chosen, T_action, turn = _placeable(ep, grasps, sol.T_action, X_WF, keypoints_W)
        result.place_yaw_deg = float(np.degrees(turn))
        clock.lap("plan")
        _pick(ep, grasps, chosen, truth.X_WO[2, 3], name)
        clock.lap("pick")
        _place(ep, T_action, X_WF, grasps.width_open[chosen])
        clock.lap("place")
        final = stack.truth(world_id)
        result.sim_time = final.time
        keypoints_final = final.objects[name].keypoints_W
        result.placement_errors = spec.placement_errors(keypoints_final, X_WF)
        result.failed_checks = spec.failed_checks(keypoints_final, X_WF)
        result.success = not result.failed_checks
        result.reason = "placed" if result.success else "not placed: " + ", ".join(result.failed_checks)
        if not result.success:
            result.failure = _blame(result, "execution")
    except _Failed as exc:
        result.failure, result.reason = _blame(result, exc.category), exc.reason
    finally:
        result.timings = clock.timings
        result.wall_time = time.perf_counter() - t0
        if recorder:
            recorder.save(video)
    return result


def subset_of(category: str, instance_seed: int) -> str:
    """The documented subset an instance belongs to: for mugs "small" or "regular", else ""."""
    if category != "mug":
        return ""
    return "small" if is_small(get_category("mug").sample_params(np.random.default_rng(instance_seed))) else "regular"


def _blame(result: PickPlaceResult, category: str) -> str:
    """Bad keypoints explain any later failure; otherwise the phase that failed."""
    errors = result.keypoint_errors
    return "perception" if errors and max(errors.values()) > PERCEPTION_TOL else category


def _placeable(ep: _Episode, grasps, T_action: np.ndarray, X_WF: dict[str, np.ndarray],
               keypoints_W: dict[str, np.ndarray]) -> tuple[int, np.ndarray, float]:
    """The first grasp candidate whose gripper, at the place pose T_action X_WG, stays SUPPORT_CLEARANCE
    above the task's support surface (a mug held low on its body would set the hand on the shelf), whose
    approach pose (the place pose shifted) has IK and whose place and retreat lines have Cartesian paths
    from there; where none has at kPAM's T_action, the same at the turns of the task's yaw search, in
    turn. Returns (the candidate, its T_action, the turn [rad]). Approximations: the fingers are taken
    at the candidate's opening width (conservative: they close on the object), the carry may reach the
    approach in another arm configuration, and the droop shift is not known yet."""
    turns = [(T_action, 0.0)]
    search = ep.spec.yaw_search
    if search is not None:
        turns += list(zip(search.turned(T_action, keypoints_W[search.keypoint], X_WF), search.angles))
    corners_G = [gripper_corners_G(float(w)) for w in grasps.width_open]
    reason = ""
    for T, angle in turns:
        for i, X_WG in enumerate(grasps.X_WG):
            X_WG_place = T @ X_WG
            clearance = ep.spec.height_over_support(X_WF, apply(X_WG_place, corners_G[i]))
            if clearance < SUPPORT_CLEARANCE:
                reason = f"the gripper would reach {clearance * 100:.1f} cm above the {ep.spec.support_frame} at the place"
                continue
            X_WG_approach = _approach_pose(ep.spec, X_WG_place, X_WF)
            try:
                q = ep.stack.ik(X_WG_approach, q_seed=grasps.q[i], seed=ep.seed).q
                q = ep.stack.plan(q, X_WG_place, PathKind.CARTESIAN, seed=ep.seed).path[-1]
                ep.stack.plan(q, _retreat(X_WG_place, RETREATS[-1]), PathKind.CARTESIAN, seed=ep.seed)
            except KpamError as exc:
                if exc.code is not ErrorCode.UNREACHABLE:
                    raise
                reason = exc.message
                continue
            return i, T, angle
    yaws = f" at {len(turns)} yaws" if search is not None else ""
    raise _Failed("planning", f"none of the {len(grasps.X_WG)} grasp candidates reaches its approach pose with "
                              f"straight place and retreat lines{yaws} (last: {reason})")


def _approach_pose(spec: EpisodeSpec, X_WG_place: np.ndarray, X_WF: dict[str, np.ndarray]) -> np.ndarray:
    """X_WG_approach: the place pose shifted by the task's approach offset."""
    return _shifted(X_WG_place, spec.approach_shift_W(X_WF))


def _shifted(X: np.ndarray, p_W: np.ndarray) -> np.ndarray:
    """A copy of pose X translated by p_W [m] in W."""
    out = X.copy()
    out[:3, 3] += p_W
    return out


def _retreat(X_WG_place: np.ndarray, distance: float) -> np.ndarray:
    """``distance`` [m] back along the gripper's approach axis from the place pose."""
    return X_WG_place @ make_X(p=[0.0, 0.0, -distance])


def _pick(ep: _Episode, grasps, i: int, z0: float, name: str) -> None:
    """Grasp candidate i: open, pre-grasp, straight to the grasp, close, lift LIFT_HEIGHT."""
    X_WG, X_WG_pre, width = grasps.X_WG[i], grasps.X_WG_pre[i], float(grasps.width_open[i])
    _phase("grasp", ep.stack.gripper, ep.world_id, width)
    ep.move(X_WG_pre, PathKind.JOINT, "pre-grasp", "execution")
    ep.move(X_WG, PathKind.CARTESIAN, "grasp approach", "grasp", speed=0.2)
    grip = _phase("grasp", ep.stack.gripper, ep.world_id, 0.0, GRIP_FORCE)
    if not grip.stalled:
        raise _Failed("grasp", "the gripper closed on nothing")
    ep.X_WG_grasp = grip.state.X_WG  # measured: the object is held rigidly from here
    ep.X_WG_lifted = make_X(X_WG[:3, :3], X_WG[:3, 3] + [0.0, 0.0, LIFT_HEIGHT])
    ep.move(ep.X_WG_lifted, PathKind.CARTESIAN, "lift", "grasp", speed=0.2)
    rise = ep.stack.truth(ep.world_id).objects[name].X_WO[2, 3] - z0
    if rise < LIFTED_MIN:
        raise _Failed("grasp", f"the object rose {rise * 100:.1f} cm with the gripper (slipped)")


def _place(ep: _Episode, T_action: np.ndarray, X_WF: dict[str, np.ndarray], width_grasp: float) -> None:
    """Up to the carry height, over to above the approach pose, down to it; a droop correction; place,
    release, retreat (10 cm, else 5 cm), settle. No planner sees the fixtures before kPAM-SC: the carry
    height and straight lines keep the load clear of them."""
    X_WG_place = T_action @ ep.X_WG_grasp
    X_WG_approach = _approach_pose(ep.spec, X_WG_place, X_WF)
    up, over = _carry_poses(ep, X_WG_approach)
    ep.carry(up, "carry up")
    ep.carry(over, "transport")
    arrived = ep.carry(X_WG_approach, "approach")
    # The servos hold the load a few mm low (no payload in the gravity model): a correction move, and
    # the place line, commanded shifted by the tcp's measured static error at the approach pose.
    droop_W = arrived.state.X_WG[:3, 3] - X_WG_approach[:3, 3]
    if np.linalg.norm(droop_W) < DROOP_MAX:
        X_WG_approach, X_WG_place = _shifted(X_WG_approach, -droop_W), _shifted(X_WG_place, -droop_W)
        ep.move(X_WG_approach, PathKind.CARTESIAN, "approach correction", "execution", speed=PLACE_SPEED)
    if ep.spec.insertion is not None:
        X_WG_place = _insert(ep, X_WG_place, X_WG_approach[:3, 3] - X_WG_place[:3, 3], ep.spec.insertion_offsets_W(X_WF),
                             ep.spec.insertion_probe_W(X_WF))
    else:
        ep.move(X_WG_place, PathKind.CARTESIAN, "place", "execution", speed=PLACE_SPEED)
    _phase("execution", ep.stack.gripper, ep.world_id, min(width_grasp + RELEASE_MARGIN, GRIPPER_WIDTH_MAX))
    for distance in RETREATS:
        try:
            ep.move(_retreat(X_WG_place, distance), PathKind.CARTESIAN, "retreat", "execution", speed=PLACE_SPEED)
            break
        except _Failed as exc:
            if exc.category != "planning" or distance == RETREATS[-1]:
                raise
    ep.hold(SETTLE_S)


def _carry_poses(ep: _Episode, X_WG_approach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The carry's two poses, straight up from the lift and above the approach pose, at the first of
    CARRY_RAISES where both have IK (the second seeded by the first); a planning failure where none has."""
    base_z = max(ep.X_WG_lifted[2, 3], X_WG_approach[2, 3])
    reason = ""
    for raise_ in CARRY_RAISES:
        up, over = ep.X_WG_lifted.copy(), X_WG_approach.copy()
        up[2, 3] = over[2, 3] = base_z + raise_
        try:
            q_up = ep.stack.ik(up, q_seed=ep.q, seed=ep.seed).q
            ep.stack.ik(over, q_seed=q_up, seed=ep.seed)
        except KpamError as exc:
            if exc.code is not ErrorCode.UNREACHABLE:
                raise _Failed("planning", f"carry height: {exc.code.value}: {exc.message}") from None
            reason = exc.message
            continue
        return up, over
    raise _Failed("planning", f"carry: no height of {[f'{r:.2f}' for r in CARRY_RAISES]} m above the approach has IK "
                              f"for both carry poses (last: {reason})")


def _insert(ep: _Episode, X_WG_place: np.ndarray, back_W: np.ndarray, offsets_W: list[np.ndarray],
            probe_W: np.ndarray) -> np.ndarray:
    """A guarded place line, and where it arrives a guarded probe by ``probe_W``: a contact on the
    probe (the object engaged, resting on the fixture) ends the insertion there. A line blocked by a
    contact backs off SEARCH_BACKOFF along ``back_W`` (place to approach); a free probe (a miss: the
    line passed beside) goes back the whole way; either then tries the line shifted by the next of
    ``offsets_W``. An offset whose moves have no straight path is skipped. Returns the pose reached;
    an execution failure once every offset was tried."""
    d_W = back_W / np.linalg.norm(back_W)
    force = ep.spec.insertion.force
    counts = {"blocked": 0, "passed beside": 0, "unreachable": 0}
    back = None  # [m] the arm is this far back along the approach from the last line's goal (None: at the approach)
    for offset_W in offsets_W:
        goal = _shifted(X_WG_place, offset_W)
        try:
            if back is not None:  # back along the approach, onto this offset's line
                ep.move(_shifted(goal, back * d_W), PathKind.CARTESIAN, "insertion search", "execution", speed=PLACE_SPEED)
            line = ep.guarded(goal, -d_W, force, "place")
        except _Failed as exc:
            if exc.category != "planning":
                raise
            counts["unreachable"] += 1
            continue
        if line.status is ExecStatus.DONE:
            try:
                probe = ep.guarded(_shifted(goal, probe_W), probe_W / np.linalg.norm(probe_W), force, "engagement probe")
            except _Failed as exc:
                if exc.category != "planning":
                    raise
                return goal  # the probe has no straight path here: released where the line arrived, unverified
            if probe.status is ExecStatus.CONTACT:
                return probe.state.X_WG
            counts["passed beside"] += 1
            back = float(np.linalg.norm(back_W))  # [m] the whole line
        else:
            counts["blocked"] += 1
            back = float(d_W @ (line.state.X_WG[:3, 3] - goal[:3, 3])) + SEARCH_BACKOFF  # [m] from the contact
    category = "planning" if counts["unreachable"] == len(offsets_W) else "execution"
    raise _Failed(category, f"place: no insertion at any of {len(offsets_W)} offsets of the search ("
                            + ", ".join(f"{n} {what}" for what, n in counts.items()) + ")")
