"""The lift episode of the foundation: a physics check of the robot, not an agent.

Reset a tabletop with a random procedural mug, move to a pre-grasp, descend, close, lift 10 cm and
hold, all physical. Its grasp is scripted from the ground truth (``scripted_rim_grasp``); the
pick-and-place episode (``services.episodes.pick_place``) is the one that decides from sensing alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import INFRASTRUCTURE, ErrorCode, KpamError
from common.geometry import apply, make_X, pose_error
from common.messages import PathKind
from common.robot.gripper import GRIP_FORCE, PRE_GRASP_DISTANCE, RIM_DEPTH
from common.robot.model import Q_HOME
from common.scenes import single_object_scene
from services.episodes.client import Stack
from services.episodes.toolkit import LIFT_HEIGHT, Clock, EpisodeFailed, EpisodeResult, Recorder, executed

HOLD_S = 2.0  # [s] simulated hold after the lift
PRE_GRASP_WIDTH = 0.045  # [m] fingers straddle the rim without touching the far wall
LIFT_TOL = 0.09  # [m] the mug must rise at least this much
SLIP_TOL = 0.01  # [m] mug motion relative to the gripper during the hold


@dataclass
class LiftResult(EpisodeResult):
    rise: float = 0.0  # [m] of the mug, from truth
    slip: float = 0.0  # [m] mug motion in the gripper frame during the hold
    pre_grasp_pos_err: float = 0.0  # [m] measured gripper vs commanded pre-grasp
    pre_grasp_rot_err: float = 0.0  # [rad]


def scripted_rim_grasp(X_WO: np.ndarray, params: dict[str, float]) -> np.ndarray:
    """Demo-only grasp from truth: gripper pointing down on the rim, opposite the handle
    (+x of the mug frame), fingers across the wall."""
    r_top = params["radius"] * params["taper"] - params["wall_thickness"] / 2.0
    p_W = apply(X_WO, np.array([-r_top, 0.0, params["height"] - RIM_DEPTH]))
    radial = X_WO[:3, :3] @ np.array([-1.0, 0.0, 0.0])
    radial[2] = 0.0
    y = radial / np.linalg.norm(radial)
    z = np.array([0.0, 0.0, -1.0])
    return make_X(np.column_stack([np.cross(y, z), y, z]), p_W)


def run_lift_episode(stack: Stack, seed: int, world_id: str = "demo", video: Path | None = None) -> LiftResult:
    """One physical lift of a random mug; never raises for a failed episode, only for a broken stack."""
    clock = Clock()
    stack.reset(world_id, single_object_scene("mug", seed), seed)
    recorder = Recorder(stack, world_id) if video else None
    truth0 = stack.truth(world_id).objects["mug"]
    X_WG_grasp = scripted_rim_grasp(truth0.X_WO, truth0.params)
    X_WG_pre = X_WG_grasp.copy()
    X_WG_pre[2, 3] += PRE_GRASP_DISTANCE
    clock.lap("reset")
    result = LiftResult(seed=seed)
    try:
        stack.gripper(world_id, PRE_GRASP_WIDTH)
        plan = stack.plan(Q_HOME, X_WG_pre, PathKind.JOINT, seed=seed)
        done = executed(stack.execute(world_id, plan.path), "pre-grasp")
        result.pre_grasp_pos_err, result.pre_grasp_rot_err = pose_error(done.state.X_WG, X_WG_pre)
        clock.lap("pre_grasp")
        down = stack.plan(done.state.q_cmd, X_WG_grasp, PathKind.CARTESIAN, seed=seed)
        executed(stack.execute(world_id, down.path, speed=0.2), "descent")
        grip = stack.gripper(world_id, 0.0, GRIP_FORCE)
        clock.lap("grasp")
        if not grip.stalled:
            result.failure, result.reason = "grasp", "gripper closed on nothing"
            return result
        X_WG_lift = X_WG_grasp.copy()
        X_WG_lift[2, 3] += LIFT_HEIGHT
        up = stack.plan(grip.state.q_cmd, X_WG_lift, PathKind.CARTESIAN, seed=seed)
        lifted = executed(stack.execute(world_id, up.path, speed=0.2), "lift")
        clock.lap("lift")
        mug_lifted = stack.truth(world_id).objects["mug"]
        X_GO_before = np.linalg.inv(lifted.state.X_WG) @ mug_lifted.X_WO
        try:
            hold = stack.hold(world_id, HOLD_S, lifted.state.q_cmd)
        except KpamError as exc:
            if exc.code is not ErrorCode.UNSTABLE:
                raise
            result.failure, result.reason = "execution", exc.message
            return result
        mug_held = stack.truth(world_id).objects["mug"]
        clock.lap("hold")
        X_GO_after = np.linalg.inv(hold.state.X_WG) @ mug_held.X_WO
        result.rise = float(mug_held.X_WO[2, 3] - truth0.X_WO[2, 3])
        result.slip = float(np.linalg.norm(X_GO_after[:3, 3] - X_GO_before[:3, 3]))
        result.sim_time = hold.state.time
        result.success = result.rise >= LIFT_TOL and result.slip <= SLIP_TOL
        result.reason = "lifted and held" if result.success else f"rise {result.rise * 100:.1f} cm, slip {result.slip * 1000:.1f} mm"
        result.failure = "" if result.success else "grasp"
        return result
    except KpamError as exc:
        if exc.code in INFRASTRUCTURE:
            raise
        result.failure, result.reason = "planning", f"{exc.code.value}: {exc.message}"
        return result
    except EpisodeFailed as exc:
        result.failure, result.reason = exc.category, exc.reason
        return result
    finally:
        result.timings = clock.timings
        result.wall_time = clock.elapsed()
        if recorder:
            recorder.save(video)

