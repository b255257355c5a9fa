"""Rim grasps on generated upright mug views: truth mask and keypoints in, checked against the mug's parameters."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import apply, make_X, pose_error, rot_axis_angle
from common.objects.mug import mug_trimesh
from common.objects.registry import get_category
from common.camera import depth_points_W
from services.datagen.views import generate
from services.planner.grasp import (AXIAL_DEPTHS, BODY_RAISES, PRECISE_LEVER_MAX, PRECISE_WEIGHT, RIM_DEPTH, RIM_TILTS, _handle_candidates,
                                    fit_fingers, gripper_corners_G, new_rejections, plan_mug_grasp, precise_term)
from tests.grasp_checks import check_ik_reaches_the_grasp, check_sorted_and_deterministic

KEYPOINT_NAMES = get_category("mug").keypoint_names


def _view(sample):
    """The truth-masked cloud, truth keypoints and mug parameters of one sample."""
    points_W, _ = depth_points_W(np.where(sample.mask > 0, sample.depth, 0.0), sample.K, sample.X_WC)
    keypoints_W = dict(zip(KEYPOINT_NAMES, sample.keypoints_W))
    params = get_category("mug").sample_params(np.random.default_rng(sample.scene.spec.objects[0].instance_seed))
    return points_W, keypoints_W, params


@pytest.fixture(scope="module")
def upright_views():
    views = [_view(s) for s in generate("mug", 8, split="test", seed=1) if not s.scene.lying]
    assert len(views) >= 4
    return views


def test_best_grasp_straddles_the_rim_away_from_the_handle(upright_views):
    for points_W, keypoints_W, params in upright_views:
        best = plan_mug_grasp(points_W, keypoints_W, seed=0)[0]
        axis = keypoints_W["top_center"] - keypoints_W["bottom_center"]
        axis /= np.linalg.norm(axis)
        d = best.X_WG[:3, 3] - keypoints_W["bottom_center"]
        height = d @ axis
        radial = d - height * axis
        r = np.linalg.norm(radial)
        assert abs(r - (params.outer_radius(params.height) - params.wall_thickness / 2.0)) < 0.01
        assert abs(height - (params.height - RIM_DEPTH)) < 0.01
        opening_vs_radial = np.arccos(np.clip(abs(best.X_WG[:3, 1] @ radial) / r, 0.0, 1.0))
        assert np.degrees(opening_vs_radial) < 15.0
        handle = keypoints_W["handle_center"] - keypoints_W["bottom_center"]
        handle -= (handle @ axis) * axis
        assert np.degrees(np.arccos(handle @ radial / (np.linalg.norm(handle) * r))) > 45.0
        corners_W = apply(best.X_WG, gripper_corners_G(best.width_open))
        assert corners_W[:, 2].min() > 0.0
        assert 0.0 < best.width_open <= 0.11
        assert np.allclose(best.X_WG_pre[:3, 3], best.X_WG[:3, 3] - 0.10 * best.X_WG[:3, 2])


def test_precise_term_by_hand():
    X_WG = make_X(rot_axis_angle([0, 0, 1], np.pi / 2), [0.1, 0.2, 0.3])  # G's x axis along W's y
    on_axis = np.array([0.1, 0.7, 0.3])
    assert precise_term(X_WG, on_axis) == pytest.approx(PRECISE_WEIGHT)
    assert precise_term(X_WG, on_axis + [0.03, -0.2, 0.04]) == pytest.approx(PRECISE_WEIGHT * (1.0 - 0.05 / PRECISE_LEVER_MAX))
    assert precise_term(X_WG, on_axis + [0.0, 0.0, PRECISE_LEVER_MAX + 0.01]) == 0.0


def _lever(X_WG: np.ndarray, p_W: np.ndarray) -> float:
    """[m] from p_W to the pads' tangential axis (G's x through the tcp)."""
    d = p_W - X_WG[:3, 3]
    return float(np.linalg.norm(d - (d @ X_WG[:3, 0]) * X_WG[:3, 0]))


def test_a_precise_handle_brings_the_grasp_near_it(upright_views):
    default, precise = [], []
    for points_W, keypoints_W, _ in upright_views:
        handle = keypoints_W["handle_center"]
        default.append(_lever(plan_mug_grasp(points_W, keypoints_W, seed=0)[0].X_WG, handle))
        precise.append(_lever(plan_mug_grasp(points_W, keypoints_W, seed=0, precise="handle_center")[0].X_WG, handle))
    assert all(p <= d + 1e-9 for p, d in zip(precise, default))
    assert np.mean(precise) < 0.8 * np.mean(default)


def test_a_lying_mug_is_held_across_its_body_from_above(lying_views):
    views = lying_views
    held = 0
    for points_W, keypoints_W, params in views:
        try:
            best = plan_mug_grasp(points_W, keypoints_W, seed=0)[0]
        except KpamError:
            continue
        if best.X_WG[2, 2] > -0.99:  # not a top-down body grasp
            continue
        held += 1
        axis = keypoints_W["top_center"] - keypoints_W["bottom_center"]
        assert abs(best.X_WG[:3, 1] @ axis) / np.linalg.norm(axis) < np.sin(np.radians(20.0))  # opening across the axis
        assert best.width_open <= 0.11 and best.width_open > 2.0 * params.radius
        pads = best.X_WG[:3, 3] - keypoints_W["bottom_center"]
        off_axis = pads - (pads @ axis) / (axis @ axis) * axis
        assert np.linalg.norm(off_axis[:2]) < 0.002  # over the axis
        assert -0.002 < off_axis[2] < BODY_RAISES[-1] + 0.002  # at or a little above it: the pads still cover the widest line
    # 8 of these 12 views before the pads could rise above the axis (the palm met wide bodies and raised
    # handles) and before the hand could turn 180 degrees
    assert held >= len(views) - 1


@pytest.fixture(scope="module")
def lying_views():
    views = [_view(s) for s in generate("mug", 40, split="test", seed=1) if s.scene.lying]
    assert len(views) >= 3
    return views


def test_a_lying_mug_to_stand_up_is_held_by_its_rim_first_some_grasps_tilted_from_above(lying_views):
    with_rim, rim_first, tilted = 0, 0, 0
    for points_W, keypoints_W, params in lying_views:
        try:
            grasps = plan_mug_grasp(points_W, keypoints_W, seed=0, lying_grasp="rim")
        except KpamError:
            continue
        axis = keypoints_W["top_center"] - keypoints_W["bottom_center"]
        axis /= np.linalg.norm(axis)
        # a rim grasp: the pads straddle the wall RIM_DEPTH below top_center along the axis (a body grasp's are
        # 20-80 % of the way up), the opening axis radial (across the mug's axis), the approach within the
        # largest tilt of -axis
        depths = np.array([(keypoints_W["top_center"] - c.X_WG[:3, 3]) @ axis for c in grasps])
        rim = np.abs(depths - RIM_DEPTH) < 0.006
        assert not np.any(np.diff(rim.astype(int)) > 0)  # no rim grasp after a body grasp
        with_rim += bool(rim.any())  # a single view may not show the rim: then only body grasps are left
        rim_first += bool(rim[0])
        for c in (c for c, r in zip(grasps, rim) if r):
            assert abs(c.X_WG[:3, 1] @ axis) < 1e-6
            tilt = np.arccos(np.clip(-c.X_WG[:3, 2] @ axis, -1.0, 1.0))
            assert tilt < RIM_TILTS.max() + 1e-6
            tilted += tilt > np.radians(1.0)
    assert with_rim >= 3 and rim_first == with_rim and tilted > 0


def test_an_unknown_lying_grasp_is_an_invalid_field(lying_views):
    points_W, keypoints_W, _ = lying_views[0]
    with pytest.raises(KpamError, match="lying_grasp") as err:
        plan_mug_grasp(points_W, keypoints_W, lying_grasp="side")
    assert err.value.code is ErrorCode.INVALID_FIELD


def test_candidates_are_sorted_and_deterministic(upright_views):
    points_W, keypoints_W, _ = upright_views[0]
    check_sorted_and_deterministic(plan_mug_grasp, points_W, keypoints_W)


def test_ik_solutions_reach_the_grasp(upright_views):
    points_W, keypoints_W, _ = upright_views[0]
    check_ik_reaches_the_grasp(plan_mug_grasp, points_W, keypoints_W)


def test_no_rim_points_is_unreachable(upright_views):
    points_W, keypoints_W, _ = upright_views[0]
    low = points_W[points_W[:, 2] < keypoints_W["top_center"][2] - 0.04]
    with pytest.raises(KpamError, match="no rim points") as err:
        plan_mug_grasp(low, keypoints_W)
    assert err.value.code is ErrorCode.UNREACHABLE


def test_fingers_in_clutter_are_unreachable(upright_views):
    points_W, keypoints_W, _ = upright_views[0]
    angle = np.linspace(0.0, 2.0 * np.pi, 720)
    ring = np.column_stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)])
    axis_W = keypoints_W["top_center"] - [0.0, 0.0, 0.02]
    clutter = np.vstack([axis_W + r * ring for r in np.arange(0.01, 0.09, 0.002)])  # a disc at the pads' height
    with pytest.raises(KpamError, match="fingers hit the cloud") as err:
        plan_mug_grasp(np.vstack([points_W, clutter]), keypoints_W)
    assert err.value.code is ErrorCode.UNREACHABLE


def test_planner_core_serves_grasps_as_messages(upright_views):
    from common.messages import GraspReply, GraspRequest
    from services.planner.core import PlannerCore

    points_W, keypoints_W, _ = upright_views[0]
    core = PlannerCore()
    reply = core.plan_grasp(GraspRequest("mug", points_W, keypoints_W, max_candidates=2))
    assert isinstance(reply, GraspReply) and 1 <= len(reply.X_WG) <= 2
    assert len(reply.q) == len(reply.X_WG_pre) == len(reply.width_open) == len(reply.X_WG)
    assert pose_error(core.ik.fk(reply.q[0]), reply.X_WG[0])[0] < 1e-3
    for category, kp, precise, says in (("teapot", keypoints_W, "", "no grasp planner"),
                                        ("mug", {"top_center": keypoints_W["top_center"]}, "", "missing"),
                                        ("mug", keypoints_W, "toe", "precise_keypoint")):
        with pytest.raises(KpamError) as exc:
            core.plan_grasp(GraspRequest(category, points_W, kp, precise_keypoint=precise))
        assert exc.value.code is ErrorCode.INVALID_FIELD and says in exc.value.message
    with pytest.raises(KpamError) as exc:
        GraspRequest("mug", np.zeros((0, 3)), keypoints_W)
    assert exc.value.code is ErrorCode.INVALID_FIELD


def _lying_mug(handle_from_up: float, seed: int = 5, seen_normal_z: float = 0.2,
               **params_set) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The surface that views from above see (normals more than ``seen_normal_z`` up) of a test-split mug (its
    parameters ``params_set`` changed) lying on the table, its axis along W's x, its handle ``handle_from_up`` [rad]
    from straight up, 2,000 points; and its true keypoints."""
    cat = get_category("mug")
    params = dataclasses.replace(cat.sample_params(np.random.default_rng(seed)), **params_set)
    # O's +x (the handle) to up turned by handle_from_up about the axis, O's +z (the axis) along W's x
    R = rot_axis_angle([1.0, 0.0, 0.0], -handle_from_up) @ np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]).T
    X_WO = make_X(R, [0.5, 0.0, params.radius])
    mesh = mug_trimesh(params).apply_transform(X_WO)
    points, faces = mesh.sample(6000, return_index=True, seed=seed)
    seen = mesh.face_normals[faces][:, 2] > seen_normal_z
    return points[seen][:2000], {k: apply(X_WO, v[None])[0] for k, v in cat.keypoints(params).items()}


def test_a_lying_mug_whose_handle_points_up_can_be_held_by_it_from_above():
    points_W, keypoints_W = _lying_mug(np.radians(10.0))
    grasps = plan_mug_grasp(points_W, keypoints_W, seed=0, lying_grasp="body_or_handle")
    handle_W = keypoints_W["handle_center"]
    by_handle = [c for c in grasps if np.linalg.norm(c.X_WG[:3, 3] - handle_W) < 0.04 and c.X_WG[2, 3] > handle_W[2]]
    assert by_handle
    for c in by_handle:
        assert c.X_WG[:3, 2] @ [0.0, 0.0, -1.0] > np.cos(np.radians(15.0))  # from above, along the handle
        assert abs(c.X_WG[:3, 1] @ [1.0, 0.0, 0.0]) < 1e-6  # the pads close across the handle's plane
        assert c.width_open < 0.06  # the handle between the pads, not the body (7 cm or more across)
    try:
        body_only = plan_mug_grasp(points_W, keypoints_W, seed=0, lying_grasp="body")
    except KpamError as exc:  # nothing feasible: what was searched is rim and body grasps, no handle grasp
        assert exc.code is ErrorCode.UNREACHABLE and "handle" not in exc.message
        body_only = []
    assert not any(np.linalg.norm(c.X_WG[:3, 3] - handle_W) < 0.04 and c.X_WG[2, 3] > handle_W[2] for c in body_only)


def test_a_handle_that_does_not_point_up_is_not_held():
    points_W, keypoints_W = _lying_mug(np.radians(90.0))
    feasible, searched = _handle_candidates(points_W, keypoints_W, 0.0, new_rejections())
    assert not feasible and "does not point up" in searched


def test_a_grasp_whose_approach_rises_from_the_table_is_rejected_by_its_pre_grasp():
    """The pads on a thin wall 15 cm up: approached level, the hand stays clear of the table all the way; approached
    rising 45 deg from below, the grasp is clear but its pre-grasp, 10 cm back along the approach, is in the table."""
    g = np.linspace(-0.008, 0.008, 5)
    wall_G = np.array([[x, y, z] for x in g for y in (-0.001, 0.001) for z in 1.5 * g])  # between the pads
    for rise, rejection in ((0.0, None), (np.radians(45.0), "pre-grasp near the table")):
        approach = np.array([np.cos(rise), 0.0, np.sin(rise)])
        R = np.column_stack([np.cross([0.0, 1.0, 0.0], approach), [0.0, 1.0, 0.0], approach])
        X_WG = make_X(R, [0.5, 0.0, 0.15])
        rejected = new_rejections()
        fit = fit_fingers(X_WG, apply(X_WG, wall_G), 0.002, np.ones(len(wall_G), bool), 0.0, rejected)
        if rejection is None:
            assert fit is not None and not any(rejected.values())
        else:
            assert fit is None and rejected == {**new_rejections(), rejection: 1}


def test_a_lying_mug_wider_than_the_stroke_can_be_turned_held_end_to_end():
    """10 cm across (no body grasp) but 8 cm long, its handle to the side: to turn it where it lies, the pads close
    along its axis from above on the tops of the bottom and of the rim; a grasp that stands it up does not."""
    points_W, keypoints_W = _lying_mug(np.radians(90.0), seen_normal_z=-0.3, radius=0.05, taper=1.0, height=0.08)
    grasps = plan_mug_grasp(points_W, keypoints_W, seed=0, lying_grasp="body_or_handle")
    axis = keypoints_W["top_center"] - keypoints_W["bottom_center"]
    end_to_end = [c for c in grasps if abs(c.X_WG[:3, 1] @ axis) > 0.99 * np.linalg.norm(axis)]
    assert end_to_end
    middle_W = 0.5 * (keypoints_W["top_center"] + keypoints_W["bottom_center"])
    for c in end_to_end:
        assert c.X_WG[:3, 2] @ [0.0, 0.0, -1.0] > 1.0 - 1e-9  # from above
        assert 0.08 < c.width_open <= 0.11  # the mug's length between the pads
        np.testing.assert_allclose(c.X_WG[:2, 3], middle_W[:2], atol=0.003)
        below_top = 2 * 0.05 - c.X_WG[2, 3]  # [m] the body's top is 10 cm up
        assert min(AXIAL_DEPTHS) - 0.003 < below_top < max(AXIAL_DEPTHS) + 0.003
    for lying_grasp in ("body", "rim"):
        try:
            others = plan_mug_grasp(points_W, keypoints_W, seed=0, lying_grasp=lying_grasp)
        except KpamError:
            others = []
        assert not any(abs(c.X_WG[:3, 1] @ axis) > 0.99 * np.linalg.norm(axis) for c in others)


def test_a_grasp_opens_as_wide_as_the_cloud_allows_and_says_how_narrow_it_still_misses_the_cloud():
    """A thin wall alone: the widest and the narrowest pad clearances both miss it. A point where the widest opening's
    finger would be: the next clearance is the widest, the narrowest the same."""
    from common.robot.gripper import FINGER_THICKNESS
    from services.planner.grasp import PAD_CLEARANCES

    g = np.linspace(-0.008, 0.008, 5)
    wall_G = np.array([[x, y, z] for x in g for y in (-0.001, 0.001) for z in 1.5 * g])
    X_WG = make_X(np.column_stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]), [0.5, 0.0, 0.15])  # level
    wall = 0.002
    fit = fit_fingers(X_WG, apply(X_WG, wall_G), wall, np.ones(len(wall_G), bool), 0.0, new_rejections())
    assert fit.width_open == pytest.approx(wall + 2 * PAD_CLEARANCES[0])
    assert fit.width_narrow == pytest.approx(wall + 2 * PAD_CLEARANCES[-1])
    finger_G = [[0.0, wall / 2 + PAD_CLEARANCES[0] + FINGER_THICKNESS - 0.001, 0.0]]  # in the widest opening's finger,
    # beyond the next one's
    points_G = np.vstack([wall_G, finger_G])
    fit = fit_fingers(X_WG, apply(X_WG, points_G), wall, np.ones(len(points_G), bool), 0.0, new_rejections())
    assert fit.width_open == pytest.approx(wall + 2 * PAD_CLEARANCES[1])
    assert fit.width_narrow == pytest.approx(wall + 2 * PAD_CLEARANCES[-1])
