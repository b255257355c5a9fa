"""The kPAM pick-and-place episode (thesis ch. 3), a client of the services.

``run_pick_place(stack, task, scene, seed, options)`` runs one episode of a task file on a scene given
as data (``common.scenes.SceneSample``):
1. reset the scene;
2. look: the wrist camera over the table holds until its depth stops changing (at most 1 s after the
   move there: a dropped lying mug rolls on after it lands) and finds the object there, then three views aimed at it give
   keypoints and the local cloud, fused by perception (a lying object's end keypoints refit to the
   cloud); perception sees only RGB-D and calibration. With ``options.keypoints = "given"`` the
   keypoints come from the caller instead (``scoring.given_keypoints``) and the same aimed views give the cloud;
3. plan: T_action from the kPAM optimisation on the keypoints (planner), keypoint-guided grasps (planner);
   with ``options.regrasp``, a mug whose detected axis lies is first stood up on the table (task
   REGRASP_TASK: the same plan, pick and place; turned where it lies first, TURN_TASK, where no grasp can stand it
   up) and looked at again; where no stand-up has a plan, the task is planned on the mug as it lies;
4. pick: pre-grasp, grasp, close, lift; the wrist F/T and the gripper width say whether it holds the
   object; place: the gripper goes to T_action X_WG (the object is held rigidly), over a carry height
   to the task's approach pose, then straight to the place pose; release, retreat;
5. believe: a wrist-camera look at the place checks that the depth shows the object where the
   episode put it (``belief.py``); an attempt the episode knows failed (a raised failure, or a place it
   does not believe) is retried from step 2 up to ``options.retries`` times (``retry_on="truth"``: an
   oracle that retries what the truth says failed, a baseline for risk studies);
6. score on the ground truth (``scoring.py``, the only reader of truth): the task's success checks,
   keypoint and placement errors.

``method="pose"`` is the 6-DoF pose baseline (thesis 3.4): the detected keypoints are replaced by
those of the category template fitted to the cloud, and the same task is solved on them.
Failures are categorised: perception, planning, grasp, execution.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import trimesh

from common.camera import depth_points_W
from common.errors import INFRASTRUCTURE, ErrorCode, KpamError
from common.geometry import apply, inv, make_X, rot_axis_angle
from common.messages import (CollisionScene, CompleteRequest, DetectReply, DetectRequest, ExecStatus, FitTemplateRequest,
                             FixtureKind, FixtureSpec, FuseRequest, GraspReply, GraspRequest, KpamRequest, PathKind,
                             TriangleMesh)
from common.objects.fixtures import near_fixtures
from common.objects.mug import is_small
from common.objects.registry import get_category
from common.robot.gripper import GRIP_FORCE, gripper_corners_G
from common.robot.model import GRIPPER_WIDTH_MAX, Q_HOME, Q_MAX, Q_MIN, WRIST_CAMERA
from common.scenes import SceneSample, look_at, scene_spec
from common.tasks.episode_spec import GEOMETRIES
from services.episodes.belief import LOOK_LIFT, Belief, believe_placed
from services.episodes.client import Stack
from services.episodes.scoring import Scorer
from services.episodes.task import BoundTask, episode_task
from services.episodes.toolkit import (IMAGE_SIZE, LIFT_HEIGHT, Clock, EpisodeFailed, EpisodeResult, Recorder, executed, phase,
                                       unless_unreachable)

LOOK_RAISE = 0.2  # [m] the overview: the wrist camera's home pose raised this much (the whole region in view)
VIEW_DISTANCE = 0.5  # [m] aimed view: camera to the object's keypoint centroid (inside the training views' range)
# Aimed views (inside the training views' ranges, services/datagen/views.py), tried in turn until IK reaches one:
# elevation above the horizontal, azimuth (the side facing the object's most telling keypoint first), roll about
# the optical axis.
VIEW_ELEVATIONS = np.radians([60.0, 75.0])  # [rad]
VIEW_AZIMUTHS = np.radians(np.arange(0.0, 360.0, 45.0))  # [rad] in W
VIEW_ROLLS = np.radians([0.0, 45.0, -45.0, 90.0, -90.0])  # [rad]
N_VIEWS = 3  # aimed views fused
MAX_GRASPS = 24  # grasp candidates asked for (each with IK); the first that `_placeable` accepts is used (a lying
# mug's first 8 can all be body grasps low enough to set the hand on the shelf at the place)
DROOP_MAX = 0.01  # [m] a larger static tcp error at the approach is not droop (a contact?): not compensated
FIXTURE_MARGIN = 0.01  # [m] depth this near a known fixture is hidden from perception (val trial 0 of seed 1, lying:
# a lying mug against the shelf's side took 271 of its points, 8 cm of them beyond its end, into the lying refit)
FACING = {"mug": "handle_center", "shoe": "heel_top"}  # the keypoint whose side the views favour
SETTLE_MAX_S = 1.0  # [s] simulated: the longest hold before looking (a dropped lying object comes to rest) and after the
# release (a placed object tips or swings)
SETTLE_CHECK_S = 0.1  # [s] simulated between the settle checks' depth frames
SETTLE_DEPTH_TOL = 0.01  # [m] a pixel whose depth changes by more between two frames is moving
SETTLE_MOVING_MAX = 0.002  # [-] at rest when at most this fraction of the pixels with depth in both frames move
FREE_SPEED = 1.0  # fraction of the arm's limits on moves with nothing in the hand (to the views, the pre-grasp)
PLACE_SPEED = 0.15  # fraction of the limits on the approach-to-place and retreat lines
GUARDED_SPEED = 0.10  # fraction of the limits on a guarded line (the wrist feels the load's inertia, m a, as a force;
# dev rack trials, test split seed 101: 29 of 30 placed at 0.05 and at 0.10, median simulated 49.1 -> 44.7 s)
CARRY_SPEED = 0.15  # fraction of the limits while the object hangs in the gripper (0.3 kept the dev trials' outcomes,
# rack 29, shelf 28, shoe 20, but lost the demo's trial, rack seed 3, as did 0.3 with 0.15's accelerations: not kept)
CARRY_RAISES = (0.20, 0.12, 0.06)  # [m] the carry height: this much above the higher of the lift and the approach
# poses, the first whose two carry poses have IK (a high approach pose leaves little reach above it). Not the first
# with straight lines: a low carry with a straight line can knock the load on the fixture it is carried to.
RETREATS = (0.10, 0.05)  # [m] back along the gripper's approach axis after release, the first with a straight path
# (5 cm already takes the pads, at most 3 cm deep, off what they held); where neither has, a joint move to the last
# (the insertion search can end where the planned retreat's straight line has no IK)
SEARCH_BACKOFF = 0.015  # [m] a blocked insertion backs off this much along the approach before its next try
RELEASE_MARGIN = 0.02  # [m] opening beyond the grasp width on release
HELD_LOAD_MIN = 0.5  # [N] the wrist must feel at least this much more weight after the lift (a third of the lightest
# mug's, 0.15 kg), else the grasp failed
HELD_WIDTH_MIN = 0.002  # [m] pads closer than this hold nothing
LIFT_HEIGHTS = (LIFT_HEIGHT, 0.06, 0.04)  # [m] the lift after closing, the first with a straight path (val lying seed 1:
# 4 of 40 stand-up lifts broke at 70-100 % of LIFT_HEIGHT); the weight check and a collision-aware transfer need no more
APPROACH_TRIES = 4  # collision-aware: arm configurations at a grasp's approach pose (seeded by the grasp's own, then
# random ones) whose place and retreat lines are tried, in turn (the first IK solution of a turned place can put the
# wrist camera in the table)
REACH_SPARE = 0.005  # [m] a placeable's approach pose is preferred where the arm also reaches it this much nearer to
# and farther from its base's axis: the hold as measured after the lift moves the transfer's goal by a few mm
# (test container seed 1393656116: 2 of 50 transfer goals 1.1-1.3 mm beyond reach; val container seed 21, 40 lying:
# 34 -> 37 placed, the rack's seeds 11-13 115 -> 115)
PRE_GRASP_TRIES = 8  # placeable grasps whose collision-aware pre-grasp is planned, in turn, before the episode fails
SUPPORT_CLEARANCE = 0.01  # [m] the gripper's boxes at the place pose stay this far above the task's support surface
PERCEPTION_TOL = 0.02  # [m] a failed episode whose worst keypoint error exceeds this is a perception failure
METHODS = ("kpam", "pose")
KEYPOINT_SOURCES = ("perception", "given")
RETRY_ON = ("belief", "truth")
REGRASP_TASK = "mug_upright_on_table"  # where options.regrasp stands a lying mug up before the task
TURN_TASK = "mug_turned_on_table"  # where options.regrasp first turns a lying mug that no grasp can stand up as it lies
STAND_UP_TRIES = 2  # stand-ups of one attempt (val lying seed 1: of 40, 2 stood up fell back over, 3 grasps closed
# on nothing or slipped, the mug still lying where it could be tried again)
TURN_TRIES = 2  # turns of one stand-up while the stand-up after it has no plan
TURN_APART = np.radians(30.0)  # [rad] a turn after one whose stand-up had no plan heads the mug at least this far
# from where that one left it
HELD_SWING = np.radians(10.0)  # [rad] a lying mug, held (by its rim, to stand it up), turns in the pads on the lift
# by up to this about their axis, unmeasured (val rack seed 11, 10 stand-ups: 1.5-10.8 deg, its bottom 3.5-8.8 mm off;
# a test stand-up's 14 mm drove its transfer 10 mm into the table): the carry plans around the mesh swept so far
REGRASP_TILT = np.radians(45.0)  # [rad] a mug whose detected axis (bottom to top) is farther than this from +z lies


@dataclass(frozen=True)
class EpisodeOptions:
    method: str = "kpam"  # "kpam", or "pose": the 6-DoF pose baseline
    geometry: str | None = None  # what the planner knows of the object (GEOMETRIES; "template", the pose baseline's
    # fitted template mesh, with method "pose" only); None: the task's (``[episode] geometry``)
    keypoints: str = "perception"  # where the keypoints come from: "perception", or "given" (``keypoint_offsets_W``)
    keypoint_offsets_W: tuple[dict[str, np.ndarray], ...] | None = None  # [m] "given": per attempt (the last repeats),
    # added to the settled true keypoints
    video: Path | None = None  # write the episode's video here (None: no recording)
    retries: int = 0  # attempts after one that failed
    retry_on: str = "belief"  # what says an attempt failed: "belief", the episode's own sensing (a raised failure,
    # or a place it does not believe), or "truth", a ground-truth oracle (a baseline for risk studies only)
    world_id: str = "eval"
    regrasp: bool = False  # a mug that lies is stood up on the table first (REGRASP_TASK), then picked again

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method {self.method!r}: one of {METHODS}")
        if self.geometry is not None and self.geometry not in GEOMETRIES:
            raise ValueError(f"geometry {self.geometry!r}: one of {GEOMETRIES}")
        if self.geometry == "template" and self.method != "pose":
            raise ValueError("geometry 'template' is the pose baseline's fitted template mesh: method 'pose' only")
        if self.keypoints not in KEYPOINT_SOURCES:
            raise ValueError(f"keypoints {self.keypoints!r}: one of {KEYPOINT_SOURCES}")
        if (self.keypoints == "given") != (self.keypoint_offsets_W is not None):
            raise ValueError("keypoint_offsets_W is given exactly when keypoints = 'given'")
        if self.keypoint_offsets_W is not None and not self.keypoint_offsets_W:
            raise ValueError("keypoint_offsets_W: at least the first attempt's offsets")
        if self.retries < 0:
            raise ValueError(f"retries {self.retries}: >= 0")
        if self.retry_on not in RETRY_ON:
            raise ValueError(f"retry_on {self.retry_on!r}: one of {RETRY_ON}")

    def offsets_W(self, attempt: int) -> dict[str, np.ndarray]:
        """The given keypoints' offsets [m] of attempt ``attempt`` (0-based)."""
        return self.keypoint_offsets_W[min(attempt, len(self.keypoint_offsets_W) - 1)]


@dataclass
class PickPlaceResult(EpisodeResult):
    task: str = ""
    method: str = "kpam"
    geometry: str = "none"
    keypoint_source: str = "perception"
    scene: dict = field(default_factory=dict)  # the SceneSample
    lying: bool = False
    instance_seed: int = 0
    subset: str = ""  # mugs: "small" (handle opening under 2 cm, common.objects.mug.is_small) or "regular"
    keypoint_errors: dict[str, float] = field(default_factory=dict)  # [m] planned-on (detected, or the fitted template's) vs true
    placement_errors: dict[str, float] = field(default_factory=dict)  # [m] final true keypoints vs task targets
    failed_checks: list[str] = field(default_factory=list)
    believed_success: bool = False  # what the episode's own sensing says of its last attempt (belief.py)
    belief: str = ""  # why
    attempts: int = 0
    perception_latency_s: float = 0.0  # [s]
    kpam_solve_s: float = 0.0  # [s]
    completion_latency_s: float = 0.0  # [s] of the shape completion (geometry "completed")
    planning_s: list[dict] = field(default_factory=list)  # per collision-aware plan: what, wall time [s]
    claimed_moves: list[dict] = field(default_factory=list)  # per executed move the pipeline claims collision-free
    # (pre-grasp to release, the grasp approach, lift and an insertion search aside): what, t_start, t_end [s sim],
    # and on a place line its task's place_contacts
    collisions: list[dict] = field(default_factory=list)  # contacts in those moves (the truth's, Scorer.collisions)
    place_yaw_deg: float = 0.0  # [deg] the yaw search's turn of the place (0: kPAM's T_action)
    ends_refit: bool = False  # the detected end keypoints were refit to the cloud (a lying object)
    retreat_reopened: bool = False  # a retreat (of any attempt) stopped on contact and went out again with the gripper fully open
    regrasped: int = 0  # times the object was stood up before the task's pick (options.regrasp)
    turned: int = 0  # times a lying object was turned before it could be stood up (options.regrasp)
    as_it_lies: bool = False  # options.regrasp: in some attempt no stand-up of the lying mug had a plan, so the task was
    # planned on it lying
    infra_faults: list[str] = field(default_factory=list)  # infrastructure faults that stopped earlier runs of this trial
    attempt_outcomes: list[dict] = field(default_factory=list)  # per attempt, scored on the truth after it
    # (``Scorer.outcome``) with what the episode believed: the outcome had the episode stopped there


class _Episode:
    """The state an episode's phases share: the commanded configuration, the measured grasp."""

    def __init__(self, stack: Stack, task: BoundTask, world_id: str, seed: int):
        self.stack, self.task, self.world_id, self.seed = stack, task, world_id, seed
        self.category = task.episode.category
        self.q = Q_HOME.copy()  # [rad] commanded arm configuration
        self.X_WG_held = np.eye(4)  # the gripper that holds the object where it was perceived: measured at the close,
        # less the grasp's settle_G (the object as it hangs in the pads once lifted)
        self.held_swing = 0.0  # [rad] how far the held object may turn either way in the pads on the carry, unmeasured
        self.X_WG_lifted = np.eye(4)  # the lift's goal
        self.X_WC_home = np.eye(4)  # the wrist camera at the home configuration
        self.X_GC = np.eye(4)  # the wrist camera in the gripper frame (its calibration)
        self.X_WG = np.eye(4)  # the gripper where the last motion ended (measured)
        self.width_held = 0.0  # [m] the pads' width once closed on the object (measured)
        self.fixtures: list[FixtureSpec] = []  # the workcell's calibration: what collision-aware moves keep clear of
        self.planning_s: list[dict] = []  # per collision-aware plan: what, wall time [s]
        self.claimed_moves: list[dict] = []  # per executed move claimed collision-free: what, t_start, t_end [s sim]
        # (a place line: and its task's place_contacts)

    def calibrate(self) -> None:
        """The wrist camera's pose at home and in the gripper frame (the arm starts at home)."""
        self.X_WC_home = self.stack.render(self.world_id, WRIST_CAMERA, *IMAGE_SIZE, depth=False).X_WC
        self.X_GC = inv(self.X_WG) @ self.X_WC_home

    def hold(self, duration: float):
        """The world runs ``duration`` [s] with the arm held at the commanded configuration (by the controller)."""
        try:
            return self.stack.hold(self.world_id, duration, np.clip(self.q, Q_MIN, Q_MAX))
        except KpamError as exc:
            if exc.code is ErrorCode.UNSTABLE:
                raise EpisodeFailed("execution", exc.message) from None
            raise

    def settle(self):
        """Hold until two wrist-camera frames SETTLE_CHECK_S apart agree (at most SETTLE_MOVING_MAX of the
        pixels with depth in both change by more than SETTLE_DEPTH_TOL), at most SETTLE_MAX_S: the last frame."""
        previous = self.stack.render(self.world_id, WRIST_CAMERA, *IMAGE_SIZE)
        for _ in range(round(SETTLE_MAX_S / SETTLE_CHECK_S)):
            self.hold(SETTLE_CHECK_S)
            frame = self.stack.render(self.world_id, WRIST_CAMERA, *IMAGE_SIZE)
            both = (frame.depth > 0) & (previous.depth > 0)
            moving = np.abs(frame.depth[both] - previous.depth[both]) > SETTLE_DEPTH_TOL
            if both.any() and np.mean(moving) <= SETTLE_MOVING_MAX:
                break
            previous = frame
        return frame

    def plan(self, X_WG: np.ndarray, kind: PathKind, what: str, collision: CollisionScene | None = None,
             q_seed_goal: np.ndarray | None = None) -> np.ndarray:
        """A path from the commanded configuration to X_WG (checked against, or with FREE around, ``collision``); a
        planning failure names ``what``."""
        started = time.perf_counter()
        try:
            return phase("planning", self.stack.plan, self.q, X_WG, kind, seed=self.seed, collision=collision,
                         q_seed_goal=q_seed_goal).path
        except EpisodeFailed as exc:
            raise EpisodeFailed(exc.category, f"{what}: {exc.reason}") from None
        finally:
            if collision is not None:
                self.planning_s.append({"what": what, "s": round(time.perf_counter() - started, 4)})

    def move(self, X_WG: np.ndarray, kind: PathKind, what: str, category: str, speed: float = FREE_SPEED,
             collision: CollisionScene | None = None, q_seed_goal: np.ndarray | None = None, claim: bool = False):
        """Plan (against ``collision``, where given) and follow; ``claim``: see ``follow``."""
        return self.follow(self.plan(X_WG, kind, what, collision, q_seed_goal), what, category, speed, claim=claim)

    def collision_scene(self, obstacles_W: list[TriangleMesh] = (), held_W: TriangleMesh | None = None,
                        gripper_width: float = GRIPPER_WIDTH_MAX) -> CollisionScene:
        """The fixtures and ``obstacles_W``, the fingers at ``gripper_width`` [m]; with ``held_W`` (the held object's
        mesh in W as perceived), that mesh carried in the gripper as it hangs there (``X_WG_held``), at the measured
        width, free to turn ``held_swing`` either way in the pads."""
        if held_W is None:
            return CollisionScene(self.fixtures, list(obstacles_W), None, gripper_width)
        held_G = TriangleMesh(apply(inv(self.X_WG_held), held_W.vertices), held_W.faces)
        return CollisionScene(self.fixtures, list(obstacles_W), held_G, self.width_held, self.held_swing)

    def robot_scene(self, gripper_width: float, table: bool = True) -> CollisionScene:
        """The fixtures alone (but the table, where not ``table``), the fingers at ``gripper_width`` [m]: what the
        robot's own moves keep clear of."""
        fixtures = self.fixtures if table else [f for f in self.fixtures if f.kind is not FixtureKind.TABLE]
        return CollisionScene(fixtures, [], None, gripper_width)

    def follow(self, path: np.ndarray, what: str, category: str, speed: float = FREE_SPEED, claim: bool = False):
        """Execute ``path``; ``claim``: the pipeline sends it as collision-free, whatever it checked (thesis 4.4.5: the
        moves from the pre-grasp to the release, the grasp approach, lift and an insertion search aside, which touch
        by design); the scorer looks for contacts in it."""
        reply = phase(category, self.stack.execute, self.world_id, path, speed=speed)
        self.q, self.X_WG = reply.state.q_cmd, reply.state.X_WG  # a motion that stopped holds the arm where it stopped
        if claim:
            move = {"what": what, "t_start": round(reply.state.time - reply.duration, 6), "t_end": round(reply.state.time, 6)}
            if what == "place":
                move["place_contacts"] = list(self.task.episode.place_contacts)  # the task's (a regrasp's is the table)
            self.claimed_moves.append(move)
        return executed(reply, what, category)

    def guarded(self, X_WG: np.ndarray, axis_W: np.ndarray, force: float, what: str):
        """A straight line to X_WG that stops where the wrist force along the unit ``axis_W`` changes by
        more than ``force`` [N] (a load coming to rest across the axis does not stop it): the reply,
        DONE or CONTACT."""
        path = self.plan(X_WG, PathKind.CARTESIAN, what)
        axis_S = X_WG[:3, :3].T @ axis_W  # a line keeps the orientation, and the sensor frame S is aligned with G
        reply = phase("execution", self.stack.execute, self.world_id, path, speed=GUARDED_SPEED, abort_force=force,
                      force_axis_S=axis_S)
        if reply.status is not ExecStatus.CONTACT:
            executed(reply, what)
        self.q, self.X_WG = reply.state.q_cmd, reply.state.X_WG  # on a contact, the controller holds the arm where it stopped
        return reply

    def carry(self, X_WG: np.ndarray, what: str):
        """A straight line to X_WG at CARRY_SPEED, or a joint move where the line has no IK: a joint
        move may swing the load low, into the fixtures. Claimed collision-free (``follow``)."""
        line = unless_unreachable(self.move, X_WG, PathKind.CARTESIAN, what, "execution", speed=CARRY_SPEED, claim=True)
        return line if line is not None else self.move(X_WG, PathKind.JOINT, what, "execution", speed=CARRY_SPEED, claim=True)

    def reachable(self, views_WC: list[np.ndarray]) -> np.ndarray | None:
        """A joint path to the first of ``views_WC`` the planner reaches, or None."""
        for X_WC in views_WC:
            try:
                return self.stack.plan(self.q, X_WC @ inv(self.X_GC), PathKind.JOINT, seed=self.seed).path
            except KpamError as exc:
                if exc.code in INFRASTRUCTURE:
                    raise
                continue
        return None

    def view(self, path: np.ndarray, what: str):
        """Move the wrist camera along a joint path and render there."""
        self.follow(path, what, "planning")
        return self.stack.render(self.world_id, WRIST_CAMERA, *IMAGE_SIZE)

    def detect(self, frame, keypoints: bool = True) -> DetectReply:
        """The perception's instance and keypoints (or, ``keypoints=False``, its cloud alone) in a wrist-camera frame;
        where the instance's cloud reaches within FIXTURE_MARGIN of a known fixture (the table aside), again with the
        frame's depth missing there: an object against a shelf's side or the bin's wall is then segmented apart
        from it, and its keypoints come from its own pixels (a frame whose instance is clear is sent as it is: the
        keypoint network was trained on whole depth images)."""
        reply = self._detect(frame, frame.depth, keypoints)
        if not near_fixtures(reply.points_W, self.fixtures, FIXTURE_MARGIN).any():
            return reply
        points_W, pixels = depth_points_W(frame.depth, frame.K, frame.X_WC)
        depth = frame.depth.copy()
        depth[tuple(pixels[near_fixtures(points_W, self.fixtures, FIXTURE_MARGIN)].T)] = 0.0
        return self._detect(frame, depth, keypoints)

    def _detect(self, frame, depth: np.ndarray, keypoints: bool) -> DetectReply:
        req = DetectRequest(self.category, frame.rgb, depth, frame.K, frame.X_WC, keypoints=keypoints)
        return phase("perception", self.stack.detect, req)

    def aimed_looks(self, coarse_W: dict[str, np.ndarray], keypoints: bool = True) -> list[DetectReply]:
        """Perception's replies at the N_VIEWS aimed views of ``aimed_paths``; a planning failure where none is reachable."""
        replies = [self.detect(self.view(path, f"view {i + 1}"), keypoints)
                   for i, path in enumerate(self.aimed_paths(coarse_W, N_VIEWS))]
        if not replies:
            raise EpisodeFailed("planning", "no aimed wrist-camera view of the object is reachable")
        return replies

    def aimed_paths(self, coarse_W: dict[str, np.ndarray], n: int):
        """Joint paths to up to ``n`` aimed views at the coarse keypoints' centroid (the first reachable
        roll of each direction, the category's FACING keypoint's side first; a mug that lies: from beyond each end
        of its axis in turn, then from its handle's side, one view per side), as they are reached: each path
        starts where the last one ends."""
        aim_W = np.mean(list(coarse_W.values()), axis=0)
        facing_W = coarse_W[FACING[self.category]] - aim_W if self.category in FACING else -aim_W
        if self.category == "mug" and _lies(coarse_W):  # the ends' faces tell the closed one (lying_axis.end_faces)
            groups = aimed_views(aim_W, [coarse_W["bottom_center"] - aim_W, coarse_W["top_center"] - aim_W, facing_W],
                                 per_elevation=False)
        else:
            groups = aimed_views(aim_W, [facing_W])
        found = 0
        for group in groups:
            path = self.reachable(group)
            if path is not None:
                found += 1
                yield path
            if found == n:
                return

    def look_around(self, coarse_W: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray, float, bool]:
        """N_VIEWS aimed views, fused by perception: (keypoints, the clouds together, mean latency [s], ends refit)."""
        replies = self.aimed_looks(coarse_W)
        points_W = np.vstack([r.points_W for r in replies])
        fused = phase("perception", self.stack.fuse, FuseRequest(
            self.category, {k: np.stack([r.keypoints_W[k] for r in replies]) for k in replies[0].keypoints_W}, points_W))
        return fused.keypoints_W, points_W, float(np.mean([r.latency_s for r in replies])), fused.ends_refit


def aimed_views(aim_W: np.ndarray, facings_W: list[np.ndarray], per_elevation: bool = True) -> list[list[np.ndarray]]:
    """X_WC looking at ``aim_W`` from VIEW_DISTANCE, in groups: the azimuth nearest each of ``facings_W`` in turn
    (horizontal: where the camera should be), then the rest nearest the first; per azimuth a group per elevation
    (``per_elevation``) or one for all; per group one pose per roll in VIEW_ROLLS (elevations in turn)."""
    def off(a: float, facing_W: np.ndarray) -> float:
        return abs(np.angle(np.exp(1j * (a - np.arctan2(facing_W[1], facing_W[0])))))

    azimuths: list[float] = []
    for facing_W in facings_W:
        azimuths.append(min((a for a in VIEW_AZIMUTHS if a not in azimuths), key=lambda a: off(a, facing_W)))
    azimuths += sorted((a for a in VIEW_AZIMUTHS if a not in azimuths), key=lambda a: off(a, facings_W[0]))
    groups = []
    for azimuth in azimuths:
        poses = []
        for elevation in VIEW_ELEVATIONS:
            direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
            X_WC = look_at(aim_W + VIEW_DISTANCE * direction, aim_W)
            poses.append([X_WC @ make_X(rot_axis_angle([0, 0, 1], roll)) for roll in VIEW_ROLLS])
        groups += poses if per_elevation else [[X for rolls in poses for X in rolls]]
    return groups


def run_pick_place(stack: Stack, task: str, scene: SceneSample, seed: int,
                   options: EpisodeOptions = EpisodeOptions()) -> PickPlaceResult:
    """One physical pick-and-place episode of ``task`` on ``scene``; ``seed`` seeds the world (sensor
    noise) and the planners. Never raises for a failed episode, only for a broken stack (a ``KpamError``
    of ``common.errors.INFRASTRUCTURE``: retry it) or a wrong call."""
    clock = Clock()
    world_id = options.world_id
    if options.geometry is None:
        options = dataclasses.replace(options, geometry=episode_task(task).episode.geometry)
    result = PickPlaceResult(seed=seed, task=task, method=options.method, geometry=options.geometry, keypoint_source=options.keypoints,
                             scene=scene.to_dict(), lying=scene.lying, instance_seed=scene.instance_seed,
                             subset=subset_of(scene.category, scene.instance_seed))
    ep, scorer = _begin(stack, task, scene, seed, world_id)
    result.planning_s, result.claimed_moves = ep.planning_s, ep.claimed_moves  # filled as the episode goes
    recorder = Recorder(stack, world_id) if options.video else None
    try:
        ep.calibrate()
        clock.lap("reset")
        for attempt in range(options.retries + 1):
            result.attempts, last = attempt + 1, attempt == options.retries
            try:
                belief = _attempt(ep, options, scorer, result, clock, attempt)
            except EpisodeFailed as exc:
                if last:
                    raise
                belief = Belief(False, f"attempt {attempt + 1}: {exc.category}: {exc.reason}")
            result.believed_success, result.belief = belief.success, belief.reason
            if last or (options.retry_on == "belief" and belief.success):
                break
            outcome = {**scorer.outcome(belief.success), "reason": belief.reason}
            if options.retry_on == "truth" and outcome["success"]:
                break
            _recover(ep)  # where it fails, the final score is this attempt's outcome
            result.attempt_outcomes.append(outcome)  # the last attempt's is the final score's
        scorer.score(result)
        result.success = not result.failed_checks
        result.reason = "placed" if result.success else "not placed: " + ", ".join(result.failed_checks)
        if not result.success:
            result.failure = _blame(result, "execution")
    except EpisodeFailed as exc:
        result.believed_success = False
        scorer.score(result)
        result.failure, result.reason = _blame(result, exc.category), exc.reason
    finally:
        result.timings = clock.timings
        result.wall_time = clock.elapsed()
        if recorder:
            recorder.save(options.video)
    return result


@dataclass(frozen=True)
class Look:
    """An episode's first look at its object."""

    keypoints_W: dict[str, np.ndarray]  # [m] fused
    offsets_W: dict[str, np.ndarray]  # [m] detected minus the truth snapshot's, per keypoint
    latency_s: float  # [s] mean perception latency per view
    points_W: np.ndarray  # [m] the instance's cloud, every aimed view's


def perceive_scene(stack: Stack, task: str, scene: SceneSample, seed: int, world_id: str = "eval") -> Look:
    """Only an episode's first look (reset, overview, settle, detect, look-around): the keypoint-error data of the
    factorised pipeline (thesis 8.2.2) and shape completion's held-out input. Raises EpisodeFailed where the look
    fails."""
    ep, scorer = _begin(stack, task, scene, seed, world_id)
    ep.calibrate()
    result = PickPlaceResult()
    keypoints_W, points_W = _perceive(ep, EpisodeOptions(geometry="none", world_id=world_id), scorer, result, 0)
    return Look(keypoints_W, scorer.offsets_W(keypoints_W), result.perception_latency_s, points_W)


def _begin(stack: Stack, task: str, scene: SceneSample, seed: int, world_id: str) -> tuple[_Episode, Scorer]:
    """Reset the world to ``scene``: the episode's state and its scorer."""
    spec = episode_task(task)
    if scene.category != spec.episode.category:
        raise ValueError(f"task {task!r} is for a {spec.episode.category}, the scene holds a {scene.category}")
    spec_of_scene = scene_spec(scene)
    reset = stack.reset(world_id, spec_of_scene, seed)
    bound = BoundTask(spec, reset.fixture_frames)
    ep = _Episode(stack, bound, world_id, seed)
    ep.X_WG = reset.state.X_WG
    ep.fixtures = spec_of_scene.fixtures
    return ep, Scorer(stack, world_id, bound, scene.category)


def _attempt(ep: _Episode, options: EpisodeOptions, scorer: Scorer, result: PickPlaceResult, clock: Clock,
             attempt: int) -> Belief:
    """Perceive (a lying mug, with ``options.regrasp``: stand it up and perceive again; where no stand-up has a plan,
    even after turns, the task is planned on it as it lies), plan, pick and place once; what the episode's own sensing
    then believes of the place."""
    keypoints_W, points_W = _perceive(ep, options, scorer, result, attempt)
    unplanned = None
    if options.regrasp and ep.category == "mug" and _lies(keypoints_W):
        try:
            keypoints_W, points_W = _stand_up(ep, options, scorer, result, clock, keypoints_W, points_W, attempt)
        except StandUpUnplanned as exc:
            unplanned, keypoints_W, points_W = exc, exc.keypoints_W, exc.points_W
            result.as_it_lies = True
    try:
        plan = _plan(ep, options, scorer, result, clock, keypoints_W, points_W)
    except EpisodeFailed as exc:
        if unplanned is None:
            raise
        raise EpisodeFailed(exc.category, f"{unplanned.reason}; the task as it lies: {exc.reason}", exc.stopped) from None
    X_WG_released = _execute(ep, plan, result, clock)
    belief = believe_placed(ep, X_WG_released @ inv(ep.X_WG_held), keypoints_W, points_W)
    clock.lap("belief")
    return belief


def _stand_up(ep: _Episode, options: EpisodeOptions, scorer: Scorer, result: PickPlaceResult, clock: Clock,
              keypoints_W: dict[str, np.ndarray], points_W: np.ndarray, attempt: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """REGRASP_TASK on a lying mug, then a look again: the keypoints and cloud of the mug standing. Up to
    STAND_UP_TRIES times while the episode's own sensing says it failed and the mug is where it can be tried again:
    the look shows it still lying, or the gripper closed on nothing or lost it on the lift (it is let go, and looked
    at anew)."""
    for k in range(STAND_UP_TRIES):
        last = k == STAND_UP_TRIES - 1
        try:
            keypoints_W, points_W = _stand_up_once(ep, options, scorer, result, clock, keypoints_W, points_W, attempt)
        except EpisodeFailed as exc:
            if last or exc.category != "grasp":
                raise
            _recover(ep)
            keypoints_W, points_W = _look_again(ep, options, scorer, result, attempt)
        if not _lies(keypoints_W):
            return keypoints_W, points_W
    raise EpisodeFailed("execution", f"regrasp ({REGRASP_TASK}): the mug still lies after it was stood up "
                                     f"{STAND_UP_TRIES} times")


def _stand_up_once(ep: _Episode, options: EpisodeOptions, scorer: Scorer, result: PickPlaceResult, clock: Clock,
                   keypoints_W: dict[str, np.ndarray], points_W: np.ndarray,
                   attempt: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """One stand-up (REGRASP_TASK) and a look again: the keypoints and cloud then. Where no grasp can stand it up as
    it lies (a planning failure: nothing was touched), it is first turned where it lies (``_turn``)."""
    try:
        plan = _sub_plan(ep, REGRASP_TASK, options, scorer, result, clock, keypoints_W, points_W)
    except EpisodeFailed as exc:
        if exc.category != "planning":
            raise
        plan, keypoints_W, points_W = _turn(ep, options, scorer, result, clock, keypoints_W, points_W, exc.reason, attempt)
        if plan is None:  # it tipped onto its base when set down: what the stand-up was for
            return keypoints_W, points_W
    _sub_execute(ep, REGRASP_TASK, plan, result, clock)
    result.regrasped += 1
    return _look_again(ep, options, scorer, result, attempt)


def _turn(ep: _Episode, options: EpisodeOptions, scorer: Scorer, result: PickPlaceResult, clock: Clock,
          keypoints_W: dict[str, np.ndarray], points_W: np.ndarray, why: str,
          attempt: int) -> tuple[_Plan | None, dict[str, np.ndarray], np.ndarray]:
    """TURN_TASK on a lying mug no grasp can stand up (``why``), a look again, and the stand-up's plan on the mug
    as it was left (None: it stands): up to TURN_TRIES turns while that plan fails. Each turn is the first of the
    task's yaw search from which the stand-up plans on the mug as the turn would leave it, heading TURN_APART from
    where the turns before left it (the prediction misses how the mug rolls when set down), else its first.
    StandUpUnplanned where the turn has no plan or the stand-up still has none after the last turn (a lying mug whose
    handle points up has no rim grasp a reachable hand can tilt onto, and a turn about the vertical keeps it up)."""
    headings: list[float] = []  # [rad] the mug's bottom-to-top direction about the vertical after each turn
    while True:
        stands = functools.partial(_stands_up_after, ep, options, scorer, clock, keypoints_W, points_W, headings)
        try:
            turn = _sub_plan(ep, TURN_TASK, options, scorer, result, clock, keypoints_W, points_W, f"; before it, {why}",
                             stands)
        except EpisodeFailed as exc:
            raise StandUpUnplanned.of(exc, keypoints_W, points_W) from None
        _sub_execute(ep, TURN_TASK, turn, result, clock)
        result.turned += 1
        keypoints_W, points_W = _look_again(ep, options, scorer, result, attempt)
        if not _lies(keypoints_W):
            return None, keypoints_W, points_W
        try:
            return (_sub_plan(ep, REGRASP_TASK, options, scorer, result, clock, keypoints_W, points_W, ", after the turn"),
                    keypoints_W, points_W)
        except EpisodeFailed as exc:
            if exc.category != "planning" or len(headings) == TURN_TRIES - 1:
                raise StandUpUnplanned.of(exc, keypoints_W, points_W) from None
            why = exc.reason
            headings.append(_heading(keypoints_W))


class StandUpUnplanned(EpisodeFailed):
    """A planning failure of a lying mug's stand-up or of the turn before it: nothing is held, and the mug lies at
    rest where the episode last looked (its keypoints and cloud then)."""

    def __init__(self, reason: str, keypoints_W: dict[str, np.ndarray], points_W: np.ndarray):
        super().__init__("planning", reason)
        self.keypoints_W, self.points_W = keypoints_W, points_W

    @staticmethod
    def of(exc: EpisodeFailed, keypoints_W: dict[str, np.ndarray], points_W: np.ndarray) -> EpisodeFailed:
        """``exc`` as a StandUpUnplanned where it is a planning failure, else itself."""
        return StandUpUnplanned(exc.reason, keypoints_W, points_W) if exc.category == "planning" else exc


def _heading(keypoints_W: dict[str, np.ndarray]) -> float:
    """[rad] a mug's bottom-to-top direction about W's vertical."""
    axis_W = keypoints_W["top_center"] - keypoints_W["bottom_center"]
    return float(np.arctan2(axis_W[1], axis_W[0]))


def _stands_up_after(ep: _Episode, options: EpisodeOptions, scorer: Scorer, clock: Clock,
                     keypoints_W: dict[str, np.ndarray], points_W: np.ndarray, headings: list[float],
                     T_turn: np.ndarray) -> bool:
    """Whether the turn T_turn leaves the mug heading TURN_APART from every one of ``headings`` [rad] and
    REGRASP_TASK plans on it as T_turn would leave it (its keypoints and cloud moved by T_turn); nothing moves, and
    the episode's result is left as it is."""
    turned_W = {k: apply(T_turn, p) for k, p in keypoints_W.items()}
    if any(abs(np.angle(np.exp(1j * (_heading(turned_W) - h)))) < TURN_APART for h in headings):
        return False
    try:
        _sub_plan(ep, REGRASP_TASK, options, scorer, PickPlaceResult(), clock, turned_W, apply(T_turn, points_W))
    except EpisodeFailed:
        return False
    return True


def _look_again(ep: _Episode, options: EpisodeOptions, scorer: Scorer, result: PickPlaceResult,
                attempt: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """After a sub-task's retreat, which left the hand beside the mug: clear of it, then perceive."""
    result.kpam_solve_s = result.completion_latency_s = result.place_yaw_deg = 0.0  # the task's own from here
    unless_unreachable(ep.move, _shifted(ep.X_WG, [0.0, 0.0, LOOK_LIFT]), PathKind.CARTESIAN, "regrasp lift", "execution")
    keypoints_W, points_W = _perceive(ep, options, scorer, result, attempt)
    result.keypoint_errors = scorer.keypoint_errors(keypoints_W)
    return keypoints_W, points_W


def _sub_plan(ep: _Episode, name: str, options: EpisodeOptions, scorer: Scorer, result: PickPlaceResult, clock: Clock,
              keypoints_W: dict[str, np.ndarray], points_W: np.ndarray, why: str = "",
              accept: Accept | None = None) -> _Plan:
    """``_plan`` of task ``name`` in place of the episode's (``why``: what led to it, for a failure's reason)."""
    with _as_task(ep, name, why):
        return _plan(ep, options, scorer, result, clock, keypoints_W, points_W, accept)


def _sub_execute(ep: _Episode, name: str, plan: _Plan, result: PickPlaceResult, clock: Clock) -> None:
    with _as_task(ep, name):
        _execute(ep, plan, result, clock)


@contextmanager
def _as_task(ep: _Episode, name: str, why: str = "") -> Iterator[None]:
    """``ep.task`` is task ``name`` (in the same workcell) within; a failure there names it."""
    task = ep.task
    ep.task = BoundTask(episode_task(name), task.X_WF)
    try:
        yield
    except EpisodeFailed as exc:
        label = "turn" if name == TURN_TASK else "regrasp"
        raise EpisodeFailed(exc.category, f"{label} ({name}{why}): {exc.reason}", exc.stopped) from None
    finally:
        ep.task = task


def _lies(keypoints_W: dict[str, np.ndarray]) -> bool:
    """Whether detected keypoints show a mug whose axis is more than REGRASP_TILT from vertical (False for objects
    without a bottom-to-top axis)."""
    if not {"bottom_center", "top_center"} <= set(keypoints_W):
        return False
    axis_W = keypoints_W["top_center"] - keypoints_W["bottom_center"]
    return bool(axis_W[2] < np.cos(REGRASP_TILT) * np.linalg.norm(axis_W))


@dataclass(frozen=True)
class _Plan:
    """A pick and place of ``ep.task`` as planned, before anything moved."""

    grasps: GraspReply
    placeable: Placeable  # the chosen grasp candidate, its place yaw and approach configuration
    pre_grasp: np.ndarray | None  # the collision-aware path to the pre-grasp (None: a joint move)
    aware: bool  # collision-aware (the options' geometry is not "none")
    mesh_W: TriangleMesh | None  # the object's geometry the planner knows (None: none)
    held_swing: float  # [rad] how far it may turn in the pads on the carry (``_Episode.held_swing``)


def _plan(ep: _Episode, options: EpisodeOptions, scorer: Scorer, result: PickPlaceResult, clock: Clock,
          keypoints_W: dict[str, np.ndarray], points_W: np.ndarray, accept: Accept | None = None) -> _Plan:
    """Plan ``ep.task`` on the perceived keypoints and cloud: T_action, the grasp, the pre-grasp (``accept``: see
    ``_first_accepted``); nothing moves."""
    mesh_W = None
    if options.method == "pose":
        fit = phase("perception", ep.stack.fit_template, FitTemplateRequest(ep.category, points_W, keypoints_W, ep.seed))
        keypoints_W = fit.keypoints_W
        if options.geometry == "template":
            mesh_W = fit.mesh_W
    result.keypoint_errors = scorer.keypoint_errors(keypoints_W)
    if options.geometry == "completed":
        model = phase("perception", ep.stack.complete, CompleteRequest(ep.category, "target", points_W, keypoints_W))
        mesh_W, result.completion_latency_s = model.mesh_W, model.latency_s
    clock.lap("perception")
    kpam = ep.task.task.kpam
    hull_W = None if mesh_W is None else np.asarray(trimesh.Trimesh(mesh_W.vertices, mesh_W.faces).convex_hull.vertices)
    sol = phase("planning", ep.stack.kpam, KpamRequest(ep.task.name, keypoints_W={k: keypoints_W[k] for k in kpam.keypoints},
                                                       fixture_frames=ep.task.X_WF, geometry_W=hull_W))
    result.kpam_solve_s = sol.solve_time_s
    grasps = phase("planning", ep.stack.grasp, GraspRequest(ep.category, points_W, keypoints_W, q_seed=ep.q, seed=ep.seed,
                                                            max_candidates=MAX_GRASPS,
                                                            precise_keypoint=ep.task.episode.precise_keypoint,
                                                            lying_grasp=ep.task.episode.lying_grasp))
    grasps = dataclasses.replace(grasps, width_open=grasps.width_open.copy())  # _grasp_lines_blocked may narrow them
    aware = options.geometry != "none"
    if aware:
        placeable, pre_grasp = _free_pre_grasp(ep, grasps, sol.T_action, keypoints_W, [mesh_W] if mesh_W is not None else [],
                                               accept)
    else:
        placeable, pre_grasp = _placeable(ep, grasps, sol.T_action, keypoints_W, accept=accept), None
    result.place_yaw_deg = float(np.degrees(placeable.turn))
    clock.lap("plan")
    return _Plan(grasps, placeable, pre_grasp, aware, mesh_W, HELD_SWING if _lies(keypoints_W) else 0.0)


def _execute(ep: _Episode, plan: _Plan, result: PickPlaceResult, clock: Clock) -> np.ndarray:
    """Pick and place as planned: the gripper's measured pose at release."""
    chosen = plan.placeable.chosen
    ep.held_swing = plan.held_swing
    _pick(ep, plan.grasps, chosen, plan.pre_grasp, plan.mesh_W)
    clock.lap("pick")
    X_WG_released = _place(ep, plan.placeable.T_action, plan.grasps.width_open[chosen], plan.placeable.q_approach, result,
                           plan.aware, plan.mesh_W)
    clock.lap("place")
    return X_WG_released


def _perceive(ep: _Episode, options: EpisodeOptions, scorer: Scorer, result: PickPlaceResult,
              attempt: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The keypoints [m] in W and the instance's cloud the attempt plans on."""
    # the overview has the whole object region in view: hold there until what was dropped (a lying mug
    # rolls on after it lands) or bumped is at rest, and take the truth of the keypoints then
    # collision-aware, around the fixtures (from the home pose, the straight joint line where it is free); a joint
    # move where that has no path (a stand-up can leave the arm within the padding of a fixture)
    X_WG_overview, path = _overview_pose(ep), None
    if options.geometry != "none":
        path = unless_unreachable(ep.plan, X_WG_overview, PathKind.FREE, "overview", ep.robot_scene(GRIPPER_WIDTH_MAX))
    ep.follow(ep.plan(X_WG_overview, PathKind.JOINT, "overview") if path is None else path, "overview", "planning")
    overview = ep.settle()
    scorer.snapshot()
    if options.keypoints == "given":
        keypoints_W = scorer.given_keypoints(options.offsets_W(attempt))
        return keypoints_W, _cloud(ep, keypoints_W)
    first = ep.detect(overview)
    keypoints_W, points_W, result.perception_latency_s, result.ends_refit = ep.look_around(first.keypoints_W)
    return keypoints_W, points_W


def _overview_pose(ep: _Episode) -> np.ndarray:
    """X_WG that puts the wrist camera LOOK_RAISE above its home pose (the whole object region in view)."""
    X_WC_overview = ep.X_WC_home @ make_X(p=inv(ep.X_WC_home)[:3, :3] @ [0.0, 0.0, LOOK_RAISE])
    return X_WC_overview @ inv(ep.X_GC)


def _cloud(ep: _Episode, keypoints_W: dict[str, np.ndarray]) -> np.ndarray:
    """The instance's cloud from the N_VIEWS aimed views at ``keypoints_W`` that perception would take,
    segmented without its keypoint network: what the grasp planner needs when the keypoints are given."""
    return np.vstack([r.points_W for r in ep.aimed_looks(keypoints_W, keypoints=False)])


def _weight_felt(state) -> float:
    """[N] the weight hanging from the wrist: the sensor's force (frame S, aligned with G) along +z_W, which a held
    load's weight raises (the gripper alone reads ~10.6 N)."""
    return float((state.X_WG[:3, :3] @ state.wrench_S[:3])[2])


def _recover(ep: _Episode) -> None:
    """After a believed failure: open fully and back off LIFT_HEIGHT along the approach (the next attempt
    holds at the overview until what was dropped is at rest)."""
    state = phase("execution", ep.stack.gripper, ep.world_id, GRIPPER_WIDTH_MAX).state
    unless_unreachable(ep.move, _retreat(state.X_WG, LIFT_HEIGHT), PathKind.CARTESIAN, "recover", "execution", speed=PLACE_SPEED)


def subset_of(category: str, instance_seed: int) -> str:
    """The documented subset an instance belongs to: for mugs "small" or "regular", else ""."""
    if category != "mug":
        return ""
    return "small" if is_small(get_category("mug").sample_params(np.random.default_rng(instance_seed))) else "regular"


def _blame(result: PickPlaceResult, category: str) -> str:
    """Bad keypoints explain any later failure; otherwise the phase that failed."""
    errors = result.keypoint_errors
    return "perception" if errors and max(errors.values()) > PERCEPTION_TOL else category


class Placeable(NamedTuple):
    """A grasp candidate that can be placed, as ``_placeables`` found it."""

    chosen: int  # the grasp candidate
    T_action: np.ndarray  # (4, 4) in W, at the place yaw
    turn: float  # [rad] the yaw search's turn of kPAM's T_action
    q_approach: np.ndarray  # [rad] the arm at the approach pose, from which the place and retreat lines have paths


Accept = Callable[[np.ndarray], bool]  # whether a turn of the place, T_action at that yaw, is wanted


def _first_accepted(candidates: Iterator[tuple[Placeable, np.ndarray | None]],
                    accept: Accept | None) -> tuple[Placeable, np.ndarray | None]:
    """The first of ``candidates`` (placeables and what goes with them); with ``accept``, asked once per turn of the
    place, the first whose turn it accepts, else the first."""
    candidates = iter(candidates)
    first = next(candidates)  # an empty search raises its failure
    if accept is None:
        return first
    verdicts: dict[float, bool] = {}  # turn [rad] -> accepted
    for candidate in itertools.chain([first], candidates):
        turn = candidate[0].turn
        if turn not in verdicts:
            verdicts[turn] = accept(candidate[0].T_action)
        if verdicts[turn]:
            return candidate
    return first


def _placeable(ep: _Episode, grasps, T_action: np.ndarray, keypoints_W: dict[str, np.ndarray],
               aware: bool = False, accept: Accept | None = None) -> Placeable:
    """The first of ``_placeables`` (``accept``: see ``_first_accepted``)."""
    return _first_accepted(((p, None) for p in _placeables(ep, grasps, T_action, keypoints_W, aware)), accept)[0]


def _placeables(ep: _Episode, grasps, T_action: np.ndarray, keypoints_W: dict[str, np.ndarray],
                aware: bool = False) -> Iterator[Placeable]:
    """The grasp candidates whose own straight lines have paths (``_grasp_lines_blocked``; ``aware``: clear of the
    fixtures but the table), whose gripper, at the place pose T_action X_WG, stays SUPPORT_CLEARANCE above the task's
    support surface (a mug held low on its body would set the hand on the shelf), whose approach pose (the place pose
    shifted) has IK and whose place and retreat lines have Cartesian paths from there (``aware``: that keep the robot
    clear of the fixtures, from the first of up to APPROACH_TRIES arm configurations), in turn: at kPAM's T_action,
    then at the turns of the task's yaw search, and within a turn those whose approach has reach to spare
    (``_reach_spared``) first; a planning failure, with the last reason, where it yields none. Approximations: the
    fingers are taken at the candidate's opening width (conservative: they close on the object), and the droop shift
    is not known yet."""
    turns = [(T_action, 0.0), *ep.task.yaw_turns(T_action, keypoints_W)]
    reason, found = "", False
    blocked: dict[int, str] = {}  # grasp -> why its own lines have no path ("": they have), as first asked
    for T, angle in turns:
        tight: list[Placeable] = []  # this turn's placeables without REACH_SPARE, after those with it
        for i, X_WG in enumerate(grasps.X_WG):
            if i not in blocked:
                blocked[i] = _grasp_lines_blocked(ep, grasps, i, aware)
            if blocked[i]:
                reason = blocked[i]
                continue
            X_WG_place = T @ X_WG @ inv(grasps.settle_G[i])  # the object as it will hang in the pads
            clearance = ep.task.height_over_support(apply(X_WG_place, gripper_corners_G(float(grasps.width_open[i]))))
            if clearance < SUPPORT_CLEARANCE:
                reason = f"the gripper would reach {clearance * 100:.1f} cm above the {ep.task.episode.support_frame} at the place"
                continue
            X_WG_approach = _shifted(X_WG_place, ep.task.approach_shift_W())
            fixtures = ep.robot_scene(float(grasps.width_open[i])) if aware else None
            rng = np.random.default_rng(ep.seed)
            tries = APPROACH_TRIES if aware else 1
            for q_seed in [grasps.q[i], *(rng.uniform(Q_MIN, Q_MAX) for _ in range(tries - 1))]:
                try:
                    q_approach = ep.stack.ik(X_WG_approach, q_seed=q_seed, seed=ep.seed).q
                    q = ep.stack.plan(q_approach, X_WG_place, PathKind.CARTESIAN, seed=ep.seed, collision=fixtures).path[-1]
                    ep.stack.plan(q, _retreat(X_WG_place, RETREATS[-1]), PathKind.CARTESIAN, seed=ep.seed, collision=fixtures)
                except KpamError as exc:
                    if exc.code is not ErrorCode.UNREACHABLE:
                        raise
                    reason = exc.message
                    continue
                found = True
                if _reach_spared(ep, X_WG_approach, q_approach):
                    yield Placeable(i, T, angle, q_approach)
                else:
                    tight.append(Placeable(i, T, angle, q_approach))
                break
        yield from tight
    if not found:
        yaws = f" at {len(turns)} yaws" if len(turns) > 1 else ""
        raise EpisodeFailed("planning", f"none of the {len(grasps.X_WG)} grasp candidates reaches its approach pose with "
                                        f"straight place and retreat lines{yaws} (last: {reason})")


def _reach_spared(ep: _Episode, X_WG: np.ndarray, q: np.ndarray) -> bool:
    """Whether the arm (seeded by its configuration q at X_WG) also reaches X_WG moved REACH_SPARE towards and away
    from its base's vertical axis (W's z)."""
    out_W = np.array([X_WG[0, 3], X_WG[1, 3], 0.0])
    out_W *= REACH_SPARE / max(float(np.linalg.norm(out_W)), 1e-9)
    for shift_W in (out_W, -out_W):
        try:
            ep.stack.ik(_shifted(X_WG, shift_W), q_seed=q, seed=ep.seed)
        except KpamError as exc:
            if exc.code is not ErrorCode.UNREACHABLE:
                raise
            return False
    return True


def _grasp_lines_blocked(ep: _Episode, grasps, i: int, aware: bool = False) -> str:
    """Why a straight line the pick follows unplanned has no Cartesian path from grasp i's configuration: the
    approach (back to the pre-grasp) or the lift (by LIFT_HEIGHTS' last); "" where both have (at a joint limit
    near the grasp, a line can break a few cm from it). ``aware``: paths that keep the robot, the fingers at the
    grasp's opening width, clear of the fixtures but the table (the grasp's own table check keeps the fingers
    TABLE_MARGIN above it, within the planner's padding): a line that runs the palm into the shelf's board stops
    short of the grasp within the tracking limit, and the pads close on nothing. Where the lines are blocked at the
    opening width but not at the grasp's narrowest (``width_narrow``: the fingers still miss the cloud), grasp i
    opens that narrow from here on (``grasps.width_open[i]`` is set): a heel beside the shelf's board leaves a finger
    room behind it only so."""
    why = _lines_blocked(ep, grasps, i, float(grasps.width_open[i]), aware)
    if not (why and aware and grasps.width_narrow[i] < grasps.width_open[i]):
        return why
    narrow = float(grasps.width_narrow[i])
    if _lines_blocked(ep, grasps, i, narrow, aware):
        return why
    grasps.width_open[i] = narrow
    return ""


def _lines_blocked(ep: _Episode, grasps, i: int, width: float, aware: bool) -> str:
    """``_grasp_lines_blocked`` with the fingers ``width`` [m] apart."""
    lift = _shifted(grasps.X_WG[i], [0.0, 0.0, LIFT_HEIGHTS[-1]])
    fixtures = ep.robot_scene(width, table=False) if aware else None
    for what, X_WG_goal in (("grasp approach", grasps.X_WG_pre[i]), ("lift", lift)):
        try:
            ep.stack.plan(grasps.q[i], X_WG_goal, PathKind.CARTESIAN, seed=ep.seed, collision=fixtures)
        except KpamError as exc:
            if exc.code is not ErrorCode.UNREACHABLE:
                raise
            return f"{what}: {exc.message}"
    return ""


def _free_pre_grasp(ep: _Episode, grasps, T_action: np.ndarray, keypoints_W: dict[str, np.ndarray],
                    obstacles_W: list[TriangleMesh], accept: Accept | None = None) -> tuple[Placeable, np.ndarray]:
    """The first of ``_free_pre_grasps`` (``accept``: see ``_first_accepted``)."""
    return _first_accepted(_free_pre_grasps(ep, grasps, T_action, keypoints_W, obstacles_W), accept)


def _free_pre_grasps(ep: _Episode, grasps, T_action: np.ndarray, keypoints_W: dict[str, np.ndarray],
                     obstacles_W: list[TriangleMesh]) -> Iterator[tuple[Placeable, np.ndarray]]:
    """The collision-aware ``_placeables`` whose pre-grasp has a FREE path around the fixtures and ``obstacles_W``
    with the fingers at the grasp's opening width, as ``_pick`` opens them before it (to an IK goal seeded by the
    grasp's own configuration, so that the approach line starts near it), planned for at most PRE_GRASP_TRIES
    distinct grasps that have none: (the placeable, the path); the last pre-grasp's planning failure where none has
    (a lying mug's first grasp can leave the hand on the table or the arm in a fixture)."""
    failure, paths = None, {}  # grasp -> its pre-grasp's path (None: it has none); the same at every turn
    for placeable in _placeables(ep, grasps, T_action, keypoints_W, aware=True):
        i = placeable.chosen
        if i not in paths:
            try:
                collision = ep.collision_scene(obstacles_W, gripper_width=float(grasps.width_open[i]))
                paths[i] = ep.plan(grasps.X_WG_pre[i], PathKind.FREE, "pre-grasp", collision, grasps.q[i])
            except EpisodeFailed as exc:
                if exc.category != "planning":
                    raise
                failure, paths[i] = exc, None
        if paths[i] is not None:
            yield placeable, paths[i]
        elif sum(path is None for path in paths.values()) == PRE_GRASP_TRIES:
            break
    if all(path is None for path in paths.values()):  # _placeables raises where it yields none
        raise failure


def _shifted(X: np.ndarray, p_W: np.ndarray) -> np.ndarray:
    """A copy of pose X translated by p_W [m] in W."""
    out = X.copy()
    out[:3, 3] += p_W
    return out


def _retreat(X_WG_place: np.ndarray, distance: float) -> np.ndarray:
    """``distance`` [m] back along the gripper's approach axis from the place pose."""
    return X_WG_place @ make_X(p=[0.0, 0.0, -distance])


def _pick(ep: _Episode, grasps, i: int, pre_grasp: np.ndarray | None, mesh_W: TriangleMesh | None = None) -> None:
    """Grasp candidate i: open, to the pre-grasp (along the ``pre_grasp`` path planned around the object, or a joint
    move where None), straight to the grasp, close, lift (``_lift``: higher by as much as the object's known mesh
    ``mesh_W`` will hang lower once it has turned in the pads); the wrist must then feel the object's weight
    (HELD_LOAD_MIN more than before closing) and the pads be apart."""
    X_WG, X_WG_pre, width = grasps.X_WG[i], grasps.X_WG_pre[i], float(grasps.width_open[i])
    phase("grasp", ep.stack.gripper, ep.world_id, width)
    if pre_grasp is None:
        ep.move(X_WG_pre, PathKind.JOINT, "pre-grasp", "execution", claim=True)
    else:
        ep.follow(pre_grasp, "pre-grasp", "execution", claim=True)
    at_grasp = ep.move(X_WG, PathKind.CARTESIAN, "grasp approach", "grasp", speed=0.2).state
    grip = phase("grasp", ep.stack.gripper, ep.world_id, 0.0, GRIP_FORCE)
    if not grip.stalled:
        raise EpisodeFailed("grasp", "the gripper closed on nothing")
    ep.X_WG_held = grip.state.X_WG @ inv(grasps.settle_G[i])  # measured: the object is held rigidly from the lift
    ep.width_held = grip.state.gripper_width
    drop = 0.0  # [m]
    if mesh_W is not None:
        hanging_W = apply(grip.state.X_WG @ inv(ep.X_WG_held), mesh_W.vertices)  # turned in the pads, the hand as closed
        drop = max(0.0, float(mesh_W.vertices[:, 2].min() - hanging_W[:, 2].min()))
    lifted = _lift(ep, X_WG, drop)
    load = _weight_felt(lifted) - _weight_felt(at_grasp)  # [N] what the object adds
    if lifted.gripper_width < HELD_WIDTH_MIN or load < HELD_LOAD_MIN:
        raise EpisodeFailed("grasp", f"the object is not held after the lift (slipped): the pads are "
                                     f"{lifted.gripper_width * 1000:.0f} mm apart (at least {HELD_WIDTH_MIN * 1000:.0f}), "
                                     f"the wrist feels {load:.2f} N more than at the grasp (at least {HELD_LOAD_MIN})")


def _lift(ep: _Episode, X_WG: np.ndarray, drop: float = 0.0):
    """Straight up from the grasp X_WG by the first of LIFT_HEIGHTS (each plus ``drop`` [m]) with a Cartesian path (a
    hand near the workspace's edge, as a lying mug's rim grasp leaves it, may not reach the first): the state there."""
    for height in LIFT_HEIGHTS:
        ep.X_WG_lifted = make_X(X_WG[:3, :3], X_WG[:3, 3] + [0.0, 0.0, height + drop])
        plan = ep.plan if height == LIFT_HEIGHTS[-1] else functools.partial(unless_unreachable, ep.plan)
        path = plan(ep.X_WG_lifted, PathKind.CARTESIAN, "lift")
        if path is not None:
            return ep.follow(path, "lift", "grasp", speed=0.2).state


def _place(ep: _Episode, T_action: np.ndarray, width_grasp: float, q_approach: np.ndarray, result: PickPlaceResult,
           aware: bool, mesh_W: TriangleMesh | None) -> np.ndarray:
    """To the approach pose: ``aware``, by a FREE path around the fixtures carrying ``mesh_W`` (None: the object's
    geometry unknown, the fingers at the measured width); else up to the carry height, over to above the approach
    pose, down to it (no planner sees the fixtures: the carry height and straight lines keep the load clear of
    them). Then a droop correction;
    place, release, retreat (10 cm, else 5 cm, else 5 cm by a joint move; where it stops on contact, again with
    the gripper fully open: ``result.retreat_reopened``); returns the gripper's measured pose at release. The
    transfer's goal IK is seeded by the approach configuration ``q_approach`` that ``_placeable`` checked."""
    X_WG_place = T_action @ ep.X_WG_held
    X_WG_approach = _shifted(X_WG_place, ep.task.approach_shift_W())
    if aware:
        carried = ep.robot_scene(ep.width_held) if mesh_W is None else ep.collision_scene(held_W=mesh_W)
        arrived = ep.move(X_WG_approach, PathKind.FREE, "transfer", "execution", speed=CARRY_SPEED,
                          collision=carried, q_seed_goal=q_approach, claim=True)
    else:
        up, over = _carry_poses(ep, X_WG_approach)
        ep.carry(up, "carry up")
        ep.carry(over, "transport")
        arrived = ep.carry(X_WG_approach, "approach")
    # The servos hold the load a few mm low (no payload in the gravity model): a correction move, and
    # the place line, commanded shifted by the tcp's measured static error at the approach pose. Collision-aware
    # (``aware``), both keep the robot clear of the fixtures (the object's own clearance is kPAM's: its
    # no-penetration and containment terms, with geometry), and a correction the arm cannot reach (at the
    # edge of its workspace) is left out instead of failing.
    fixtures = ep.robot_scene(ep.width_held) if aware else None
    droop_W = arrived.state.X_WG[:3, 3] - X_WG_approach[:3, 3]
    if np.linalg.norm(droop_W) < DROOP_MAX:
        move = functools.partial(unless_unreachable, ep.move) if aware else ep.move
        if move(_shifted(X_WG_approach, -droop_W), PathKind.CARTESIAN, "approach correction", "execution", speed=PLACE_SPEED,
                collision=fixtures, claim=True) is None:
            droop_W = np.zeros(3)
        X_WG_approach, X_WG_place = _shifted(X_WG_approach, -droop_W), _shifted(X_WG_place, -droop_W)
    if ep.task.episode.insertion is not None:
        X_WG_place = _insert(ep, X_WG_place, X_WG_approach[:3, 3] - X_WG_place[:3, 3], ep.task.insertion_offsets_W(),
                             ep.task.insertion_probe_W())
    else:
        ep.move(X_WG_place, PathKind.CARTESIAN, "place", "execution", speed=PLACE_SPEED, collision=fixtures, claim=True)
    released = phase("execution", ep.stack.gripper, ep.world_id, min(width_grasp + RELEASE_MARGIN, GRIPPER_WIDTH_MAX))
    try:
        _retreat_lines(ep, X_WG_place)
    except EpisodeFailed as exc:
        if exc.stopped is not ExecStatus.TRACKING:
            raise
        # a finger caught on what was released (a hanging mug swings on the peg into it): open fully, and
        # out again from where the arm stopped
        result.retreat_reopened = True
        state = phase("execution", ep.stack.gripper, ep.world_id, GRIPPER_WIDTH_MAX).state
        _retreat_lines(ep, state.X_WG)
    return released.state.X_WG


def _retreat_lines(ep: _Episode, X_WG_from: np.ndarray) -> None:
    """Back along the gripper's approach axis from ``X_WG_from``: the first of RETREATS with a straight
    path, else the last by a joint move."""
    for distance in RETREATS:
        if unless_unreachable(ep.move, _retreat(X_WG_from, distance), PathKind.CARTESIAN, "retreat", "execution",
                              speed=PLACE_SPEED) is not None:
            return
    ep.move(_retreat(X_WG_from, RETREATS[-1]), PathKind.JOINT, "retreat", "execution", speed=PLACE_SPEED)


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
            if exc.code in INFRASTRUCTURE:
                raise
            if exc.code is not ErrorCode.UNREACHABLE:
                raise EpisodeFailed("planning", f"carry height: {exc.code.value}: {exc.message}") from None
            reason = exc.message
            continue
        return up, over
    raise EpisodeFailed("planning", f"carry: no height of {[f'{r:.2f}' for r in CARRY_RAISES]} m above the approach has IK "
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
    force = ep.task.episode.insertion.force
    counts = {"blocked": 0, "passed beside": 0, "unreachable": 0}
    back = None  # [m] the arm is this far back along the approach from the last line's goal (None: at the approach)
    for offset_W in offsets_W:
        goal = _shifted(X_WG_place, offset_W)
        line = None
        if back is None or unless_unreachable(  # back along the approach, onto this offset's line
                ep.move, _shifted(goal, back * d_W), PathKind.CARTESIAN, "insertion search", "execution",
                speed=PLACE_SPEED) is not None:
            line = unless_unreachable(ep.guarded, goal, -d_W, force, "place")
        if line is None:
            counts["unreachable"] += 1
            continue
        if line.status is ExecStatus.DONE:
            probe = unless_unreachable(ep.guarded, _shifted(goal, probe_W), probe_W / np.linalg.norm(probe_W), force,
                                       "engagement probe")
            if probe is None:
                return goal  # the probe has no straight path here: released where the line arrived, unverified
            if probe.status is ExecStatus.CONTACT:
                return probe.state.X_WG
            counts["passed beside"] += 1
            back = float(np.linalg.norm(back_W))  # [m] the whole line
        else:
            counts["blocked"] += 1
            back = float(d_W @ (line.state.X_WG[:3, 3] - goal[:3, 3])) + SEARCH_BACKOFF  # [m] from the contact
    category = "planning" if counts["unreachable"] == len(offsets_W) else "execution"
    raise EpisodeFailed(category, f"place: no insertion at any of {len(offsets_W)} offsets of the search ("
                            + ", ".join(f"{n} {what}" for what, n in counts.items()) + ")")
