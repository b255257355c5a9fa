"""The solver: each task's T_action meets its constraints for procedural objects at random poses;
infeasible specs are UNREACHABLE; oriented targets and redundant equalities solve exactly."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import apply, inv, make_X, rot_axis_angle
from services.planner.kpam.solver import solve
from common.tasks import load_task, parse_task
from services.planner.kpam.build import build_terms
from tests.kpam.cases import FRAMES, mug_keypoints_W, random_pose, shoe_keypoints_W

SEEDS = range(8)


def _solve(task, keypoints_W, **kw):
    terms, p_W = build_terms(load_task(task).kpam, keypoints_W, {}, FRAMES)
    return solve(terms, p_W, **kw)


def _in_frame(frame, T, keypoints_W):
    return {k: apply(inv(FRAMES[frame]) @ T, p) for k, p in keypoints_W.items()}


@pytest.mark.parametrize("seed", SEEDS)
def test_mug_on_shelf(seed):
    kp = mug_keypoints_W(seed)
    sol = _solve("mug_on_shelf", kp)
    assert sol.satisfied == {"bottom_on_shelf": True, "upright": True}
    goal = _in_frame("shelf_surface", sol.T_action, kp)
    axis = goal["top_center"] - goal["bottom_center"]
    assert np.linalg.norm(goal["bottom_center"]) < 1e-4 and np.arccos(axis[2] / np.linalg.norm(axis)) < 0.01
    assert goal["handle_center"][1] > 0.03  # the handle turned towards +y


def test_upside_down_mug_turns_upright():
    kp = mug_keypoints_W(0)
    X = make_X(rot_axis_angle([1, 0, 0], np.pi), [0.5, 0.0, 0.2])
    flipped = {k: apply(X @ inv(make_X(p=kp["bottom_center"])), p) for k, p in kp.items()}  # bottom up
    assert _solve("mug_on_shelf", flipped).residuals["upright"] < 1e-6


@pytest.mark.parametrize("seed", SEEDS)
def test_mug_on_rack(seed):
    kp = mug_keypoints_W(seed)
    sol = _solve("mug_on_rack", kp)
    assert sol.satisfied == {"handle_on_peg": True}
    goal = _in_frame("rack_peg_tip", sol.T_action, kp)
    assert np.allclose(goal["handle_center"], [-0.03, 0.0, 0.0], atol=1e-4)
    assert goal["bottom_center"][2] < -0.03 and goal["top_center"][1] > goal["bottom_center"][1]  # hangs below, axis along +y
    assert sol.residuals["hanging_pose"] < 0.03


@pytest.mark.parametrize("seed", SEEDS)
def test_shoe_on_rack(seed):
    kp = shoe_keypoints_W(seed)
    sol = _solve("shoe_on_rack", kp)
    assert sol.satisfied == {"above_surface": True}
    goal = _in_frame("shelf_surface", sol.T_action, kp)
    heights = np.array([p[2] for p in goal.values()])
    assert heights.min() > -1e-6  # nothing below the surface
    assert max(abs(goal[k][2]) for k in ("toe", "sole_center", "heel_bottom")) < 3e-3  # the sole on it
    assert goal["toe"][1] < -0.08 and goal["heel_bottom"][1] > 0.08  # toe towards -y


def test_solve_is_deterministic():
    a, b = _solve("mug_on_rack", mug_keypoints_W(3)), _solve("mug_on_rack", mug_keypoints_W(3))
    assert np.array_equal(a.T_action, b.T_action) and a.residuals == b.residuals


TWO_TARGETS = """
name = "two"
keypoints = ["bottom_center", "top_center"]
[[terms]]
name = "bottom"
kind = "point_target"
keypoint = "bottom_center"
target = [0.5, 0.0, 0.0]
[[terms]]
name = "top"
kind = "point_target"
keypoint = "top_center"
target = [0.5, 0.0, HEIGHT]
"""


def test_consistent_redundant_equalities_solve():
    kp = mug_keypoints_W(1)
    height = np.linalg.norm(kp["top_center"] - kp["bottom_center"])
    terms, p_W = build_terms(parse_task(TWO_TARGETS.replace("HEIGHT", repr(float(height)))).kpam, kp, {}, {})
    sol = solve(terms, p_W)  # 6 equality rows of rank 5: the turn about the mug axis is free
    assert sol.residuals["bottom"] < 1e-6 and sol.residuals["top"] < 1e-6


def test_incompatible_point_targets_are_unreachable():
    kp = mug_keypoints_W(1)
    terms, p_W = build_terms(parse_task(TWO_TARGETS.replace("HEIGHT", "0.5")).kpam, kp, {}, {})  # mugs are not 50 cm tall
    with pytest.raises(KpamError) as err:
        solve(terms, p_W)
    assert err.value.code is ErrorCode.UNREACHABLE and "bottom" in err.value.message
    sol = solve(terms, p_W, allow_infeasible=True)
    assert not all(sol.satisfied.values())


def test_half_space_excluding_the_target_is_unreachable():
    text = TWO_TARGETS.split('[[terms]]\nname = "top"')[0] + (
        '[[terms]]\nname = "below"\nkind = "half_space"\nkeypoints = ["bottom_center"]\nnormal = [0, 0, 1]\noffset = -0.05\n')
    terms, p_W = build_terms(parse_task(text).kpam, mug_keypoints_W(2), {}, {})  # bottom at z = 0 but z <= -5 cm
    with pytest.raises(KpamError) as err:
        solve(terms, p_W)
    assert err.value.code is ErrorCode.UNREACHABLE and "below" in err.value.message


ORIENTED = """
name = "oriented"
keypoints = ["top_center"]
oriented_keypoints = ["bottom_center"]
[[terms]]
name = "bottom_frame"
kind = "oriented_target"
keypoint = "bottom_center"
frame = "shelf_surface"
position = [0.0, 0.0, 0.0]
rotvec = [0.0, 0.0, 0.7]
"""


@pytest.mark.parametrize("seed", range(3))
def test_oriented_target_is_the_relative_transform(seed):
    """Sec. 5.4: T_action is the transform from the oriented keypoint to its target frame."""
    rng = np.random.default_rng(seed)
    X_WK = random_pose(rng)
    terms, p_W = build_terms(parse_task(ORIENTED).kpam, {"top_center": apply(X_WK, [0, 0, 0.1])}, {"bottom_center": X_WK}, FRAMES)
    sol = solve(terms, p_W)
    X_WT = FRAMES["shelf_surface"] @ make_X(rot_axis_angle([0, 0, 1], 0.7))
    assert np.allclose(sol.T_action, X_WT @ inv(X_WK), atol=1e-9)
    assert sol.satisfied == {"bottom_frame": True} and sol.residuals["bottom_frame.rotation"] < 1e-9
