"""The planner core: IK, joint-space paths to a gripper pose and the kPAM optimisation, messages in and out."""

from __future__ import annotations

import hashlib
import threading
import time

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from common.errors import ErrorCode, KpamError
from common.geometry import make_X, pose_error
from common.messages import CollisionScene, GraspReply, GraspRequest, IkReply, IkRequest, KpamReply, KpamRequest, PathKind, PlanReply, PlanRequest
from common.objects.registry import get_category
from common.robot.model import Q_MAX, Q_MIN
from common.tasks import load_task, parse_task
from services.planner.collision import CollisionWorld
from services.planner.grasp import plan_mug_grasp
from services.planner.ik import IkSolver
from services.planner.motion import check_path, densify, free_path
from services.planner.shoe_grasp import plan_shoe_heel_grasp
from services.planner.kpam.build import build_terms, check_keypoints
from services.planner.kpam.solver import solve
from services.planner.kpam.turn import turn_action

MAX_JOINT_JUMP = 0.35  # [rad] between consecutive Cartesian waypoints: more means a branch switch
ROT_STEP = np.radians(5.0)  # [rad] max rotation between Cartesian waypoints
GOAL_TRIES = 8  # IK goals a FREE path tries (seeded by q_seed_goal, q_start, then random) until one is collision-free
WORLD_CACHE = 4  # collision worlds kept (one per distinct CollisionScene)
GRASP_PLANNERS = {"mug": plan_mug_grasp, "shoe": plan_shoe_heel_grasp}  # category -> keypoint-guided grasp search


def goal_starts(req: PlanRequest) -> list[np.ndarray]:
    """The GOAL_TRIES configurations a FREE path's IK goals start from: ``q_seed_goal`` (where given), ``q_start``,
    then random ones (seeded by the request), so that each try can land on another arm configuration."""
    seeds = [req.q_start] if req.q_seed_goal is None else [req.q_seed_goal, req.q_start]
    rng = np.random.default_rng(req.seed)
    return seeds + [rng.uniform(Q_MIN, Q_MAX) for _ in range(GOAL_TRIES - len(seeds))]


class PlannerCore:
    """Thread-safe: one IK solver and the collision worlds behind a lock; the kPAM solve needs none."""

    def __init__(self):
        self.ik = IkSolver()
        self._lock = threading.Lock()
        self._worlds: dict[bytes, CollisionWorld] = {}

    def solve_ik(self, req: IkRequest) -> IkReply:
        with self._lock:
            sol = self.ik.solve(req.X_WG, req.q_seed, req.restarts, req.seed, req.pos_tol, req.rot_tol)
        return IkReply(sol.q, sol.pos_err, sol.rot_err, sol.restarts_used)

    def plan(self, req: PlanRequest) -> PlanReply:
        """A JOINT or CARTESIAN path, checked densely where the request names a collision scene, or a FREE
        path around it to the first of up to GOAL_TRIES IK goals that is collision-free. Every waypoint within the
        joint limits: one interpolated next to a limit can pass it by a rounding error (ExecuteRequest refuses it),
        and a measured start by the servo's deflection."""
        with self._lock:
            reply = self._plan(req)
        return PlanReply(np.clip(reply.path, Q_MIN, Q_MAX), reply.pos_err, reply.rot_err)

    def _plan(self, req: PlanRequest) -> PlanReply:
        world = None if req.collision is None else self._world(req.collision)
        if req.kind is PathKind.FREE:
            return self._free(req, world)
        if req.kind is PathKind.JOINT:
            sol = self.ik.solve(req.X_WG_goal, req.q_start, seed=req.seed)
            reply = PlanReply(np.stack([req.q_start, sol.q]), sol.pos_err, sol.rot_err)
        else:
            reply = self._cartesian(req)
        if world is None:
            return reply
        path = densify(reply.path) if req.kind is PathKind.JOINT else reply.path
        check_path(world, path, f"the {req.kind.value} path")
        return PlanReply(path, reply.pos_err, reply.rot_err)

    def _world(self, scene: CollisionScene) -> CollisionWorld:
        """The collision world of ``scene``, built once per distinct scene (the last WORLD_CACHE kept)."""
        key = hashlib.sha256(scene.encode()).digest()
        if key not in self._worlds:
            if len(self._worlds) >= WORLD_CACHE:
                self._worlds.pop(next(iter(self._worlds)))
            self._worlds[key] = CollisionWorld(scene)
        return self._worlds[key]

    def _free(self, req: PlanRequest, world: CollisionWorld) -> PlanReply:
        misses = []
        for k, start in enumerate(goal_starts(req)):
            try:
                sol = self.ik.solve(req.X_WG_goal, start, seed=req.seed + k)
            except KpamError as exc:
                if exc.code is not ErrorCode.UNREACHABLE:
                    raise
                misses.append(f"no IK ({exc.message})")
                continue
            contact = world.contact(sol.q)
            if contact is None:
                return PlanReply(free_path(world, req.q_start, sol.q, req.seed), sol.pos_err, sol.rot_err)
            misses.append(f"collides: {contact}")
        raise KpamError(ErrorCode.UNREACHABLE, f"no collision-free IK goal in {GOAL_TRIES} tries: {'; '.join(dict.fromkeys(misses))}")

    def plan_grasp(self, req: GraspRequest) -> GraspReply:
        planner = GRASP_PLANNERS.get(req.category)
        if planner is None:
            raise KpamError(ErrorCode.INVALID_FIELD, f"GraspRequest.category: no grasp planner for {req.category!r}; "
                                                     f"known: {sorted(GRASP_PLANNERS)}")
        missing = [k for k in get_category(req.category).keypoint_names if k not in req.keypoints_W]
        if missing:
            raise KpamError(ErrorCode.INVALID_FIELD, f"GraspRequest.keypoints_W: {req.category} keypoints {missing} missing")
        with self._lock:
            found = planner(req.points_W, req.keypoints_W, self.ik, req.q_seed, req.seed, req.table_z, req.max_candidates,
                            req.precise_keypoint, req.lying_grasp)
        return GraspReply(np.stack([c.X_WG for c in found]), np.stack([c.X_WG_pre for c in found]),
                          np.array([c.width_open for c in found]), np.array([c.score for c in found]),
                          np.stack([c.q for c in found]), np.stack([c.settle_G for c in found]),
                          np.array([c.width_narrow for c in found]))

    def solve_kpam(self, req: KpamRequest) -> KpamReply:
        task = load_task(req.task) if req.task else parse_task(req.spec_toml, "spec_toml")
        if task.kpam.turn is not None:
            check_keypoints(task.kpam, req.keypoints_W, req.oriented_keypoints_W)
            t0 = time.perf_counter()
            T_action = turn_action(task.kpam.turn, req.keypoints_W, req.fixture_frames)
            return KpamReply(T_action, solve_time_s=time.perf_counter() - t0)
        terms, p_W = build_terms(task.kpam, req.keypoints_W, req.oriented_keypoints_W, req.fixture_frames, req.geometry_W)
        sol = solve(terms, p_W, req.allow_infeasible)
        return KpamReply(sol.T_action, sol.residuals, sol.satisfied, sol.cost, sol.iterations, sol.solve_time_s)

    def _cartesian(self, req: PlanRequest) -> PlanReply:
        """A straight gripper line from FK(q_start) to the goal, each waypoint's IK seeded by the last."""
        X_start = self.ik.fk(req.q_start)
        dist, angle = pose_error(X_start, req.X_WG_goal)
        n = max(1, int(np.ceil(max(dist / req.max_step, angle / ROT_STEP))))
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix([X_start[:3, :3], req.X_WG_goal[:3, :3]]))
        path = [req.q_start]
        for s in np.linspace(0.0, 1.0, n + 1)[1:]:
            X = make_X(slerp(s).as_matrix(), (1 - s) * X_start[:3, 3] + s * req.X_WG_goal[:3, 3])
            try:
                sol = self.ik.solve(X, path[-1], restarts=1)
            except KpamError as exc:
                raise KpamError(ErrorCode.UNREACHABLE, f"Cartesian path breaks at {s:.0%} of the way: {exc.message}") from None
            jump = np.abs(sol.q - path[-1]).max()
            if jump > MAX_JOINT_JUMP:
                raise KpamError(ErrorCode.UNREACHABLE, f"Cartesian path needs a {jump:.2f} rad joint jump at {s:.0%}: near a singularity or limit")
            path.append(sol.q)
        return PlanReply(np.stack(path), sol.pos_err, sol.rot_err)
