"""Heel grasps on generated shoe views (truth mask and keypoints in), checked against the shoe's
parameters, and physically: the best candidate picks the shoe by friction (tests/raw_grasp.py)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import apply, inv, make_X, pose_error
from common.objects.registry import get_category
from common.robot.model import TCP_SITE
from common.camera import depth_points_W
from services.datagen.views import TARGET, WORLD_ID, Sample, SceneRenderer, draw_scene
from services.planner.grasp import gripper_corners_G
from services.planner.ik import IkSolver
from tests.grasp_checks import check_ik_reaches_the_grasp, check_sorted_and_deterministic
from services.planner.shoe_grasp import HEEL_DEPTH, heel_frame, plan_shoe_heel_grasp
from services.simulator.world import World
from tests.raw_grasp import grasp_lift_hold

KEYPOINT_NAMES = get_category("shoe").keypoint_names
N_SHOES = 8
SCENE_SEED = 11  # draws the scenes: 7 of its first 8 views see the heel counter (measured)


def _shoe_views(n: int) -> Iterator[tuple[Sample, World]]:
    """One wrist-camera view of each of ``n`` random test-split shoe scenes, and its world (valid until the next view)."""
    rng = np.random.default_rng(SCENE_SEED)
    renderer = SceneRenderer(160, 120)
    try:
        for _ in range(n):
            sample = renderer.samples(draw_scene("shoe", "test", int(rng.integers(0, 2**62))), 1)[0]
            yield sample, renderer.core.world(WORLD_ID)
    finally:
        renderer.close()


def _cloud(sample: Sample) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The truth-masked cloud and the truth keypoints of a view."""
    points_W, _ = depth_points_W(np.where(sample.mask > 0, sample.depth, 0.0), sample.K, sample.X_WC)
    return points_W, dict(zip(KEYPOINT_NAMES, sample.keypoints_W))


@pytest.fixture(scope="module")
def views():
    out = []
    for sample, _ in _shoe_views(N_SHOES):
        params = get_category("shoe").sample_params(np.random.default_rng(sample.scene.instance_seed))
        out.append((*_cloud(sample), params))
    return out


def test_best_grasp_straddles_the_heel_counter_from_above(views):
    planned = 0
    for points_W, keypoints_W, params in views:
        try:
            best = plan_shoe_heel_grasp(points_W, keypoints_W, seed=0)[0]
        except KpamError as exc:
            assert exc.code is ErrorCode.UNREACHABLE and "no heel counter points" in exc.message
            continue
        planned += 1
        p_HG = apply(inv(heel_frame(keypoints_W)), best.X_WG[:3, 3][None])[0]  # [m] pad centre from heel_top (mid-wall)
        assert abs(p_HG[1]) <= 0.005, "pads centred on the counter's flat back"
        assert abs(-p_HG[2] - HEEL_DEPTH) < 0.008, "pads below the counter's top"
        # Open, each pad clears the true wall (mid-wall at heel_top, wall_thickness thick) by 5 mm.
        assert abs(p_HG[0]) + params.wall_thickness / 2.0 < best.width_open / 2.0 - 0.005
        length_W = keypoints_W["toe"] - keypoints_W["heel_bottom"]
        assert np.degrees(np.arccos(abs(best.X_WG[:3, 1] @ length_W) / np.linalg.norm(length_W))) < 12.0
        assert np.degrees(np.arccos(-best.X_WG[2, 2])) < 16.0, "approach from above"
        corners_W = apply(best.X_WG, gripper_corners_G(best.width_open))
        assert corners_W[:, 2].min() > 0.0
        assert 0.0 < best.width_open <= 0.11
        assert np.allclose(best.X_WG_pre[:3, 3], best.X_WG[:3, 3] - 0.10 * best.X_WG[:3, 2])
    assert planned >= N_SHOES - 1


def test_a_heel_top_detected_2_cm_low_still_puts_the_pads_below_the_counters_top(views):
    """The network's heel_top is its weakest keypoint (up to 2.2 cm low in the rack episodes): the counter's
    top is found in the cloud above it."""
    planned = 0
    for points_W, keypoints_W, _ in views:
        low = dict(keypoints_W, heel_top=keypoints_W["heel_top"] - [0.0, 0.0, 0.02])
        try:
            best = plan_shoe_heel_grasp(points_W, low, seed=0)[0]
        except KpamError as exc:
            assert exc.code is ErrorCode.UNREACHABLE
            continue
        planned += 1
        p_HG = apply(inv(heel_frame(keypoints_W)), best.X_WG[:3, 3][None])[0]  # [m] from the true heel_top
        assert abs(-p_HG[2] - HEEL_DEPTH) < 0.008, f"pads {-p_HG[2] * 1e3:.1f} mm below the true counter top"
    assert planned >= N_SHOES - 1


def test_candidates_are_sorted_and_deterministic(views):
    points_W, keypoints_W, _ = views[0]
    check_sorted_and_deterministic(plan_shoe_heel_grasp, points_W, keypoints_W)


def test_ik_solutions_reach_the_grasp(views):
    points_W, keypoints_W, _ = views[0]
    check_ik_reaches_the_grasp(plan_shoe_heel_grasp, points_W, keypoints_W)


def test_no_heel_points_is_unreachable(views):
    points_W, keypoints_W, _ = views[0]
    far = np.linalg.norm(points_W[:, :2] - keypoints_W["heel_top"][:2], axis=1) > 0.06
    with pytest.raises(KpamError, match="no heel counter points") as err:
        plan_shoe_heel_grasp(points_W[far], keypoints_W)
    assert err.value.code is ErrorCode.UNREACHABLE


def test_fingers_in_clutter_are_unreachable(views):
    points_W, keypoints_W, _ = views[0]
    g = np.arange(-0.08, 0.08, 0.002)
    disc = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    clutter = np.column_stack([disc + keypoints_W["heel_top"][:2], np.full(len(disc), keypoints_W["heel_top"][2] - 0.02)])
    with pytest.raises(KpamError, match="fingers hit the cloud") as err:
        plan_shoe_heel_grasp(np.vstack([points_W, clutter]), keypoints_W)
    assert err.value.code is ErrorCode.UNREACHABLE


@pytest.mark.slow
def test_the_best_heel_grasp_lifts_the_shoe_10_cm_and_holds_it():
    ik = IkSolver()
    results = {}
    for i, (sample, world) in enumerate(_shoe_views(N_SHOES)):
        points_W, keypoints_W = _cloud(sample)
        try:
            best = plan_shoe_heel_grasp(points_W, keypoints_W, ik, q_seed=sample.q_arm, seed=0)[0]
        except KpamError as exc:
            results[i] = exc.message
            continue
        model, data = world.model, world.data
        seen = {"slip": 0.0}

        def toe_G() -> np.ndarray:
            """[m] the toe keypoint in the gripper frame (the point farthest from the grasp)."""
            tcp = data.site(TCP_SITE)
            return tcp.xmat.reshape(3, 3).T @ (data.site(f"{TARGET}_toe").xpos - tcp.xpos)

        def on_phase(phase: str) -> None:
            if phase == "grasped":
                seen["z0"] = data.site(f"{TARGET}_heel_top").xpos[2]
            elif phase == "lifted":
                seen["toe_G"] = toe_G()
            else:
                seen["slip"] = max(seen["slip"], np.linalg.norm(toe_G() - seen["toe_G"]))

        grasp_lift_hold(model, data, best.X_WG, best.width_open / 2.0, ik, 0, on_phase)
        results[i] = (data.site(f"{TARGET}_heel_top").xpos[2] - seen["z0"], seen["slip"])
    # Measured: 7 of 8 views plan (view 4's heel is nearer than the sensor's 0.35 m: no depth there); all 7 rise
    # 9.7-9.9 cm and the toe slips <= 7.3 mm in the 2 s hold (SCENE_SEED 5: 12 of 16 plan, all 12 held).
    lifted = [i for i, r in results.items() if not isinstance(r, str) and r[0] >= 0.09 and r[1] < 0.01]
    planned = [i for i, r in results.items() if not isinstance(r, str)]
    assert len(planned) >= N_SHOES - 1 and lifted == planned, results


def test_a_pitched_grasps_settle_turns_the_counter_flat_between_the_pads(views):
    """settle_G turns the counter's back (its normal: the heel frame's x) onto the opening axis; flat pads: identity."""
    points_W, keypoints_W, _ = views[0]
    found = plan_shoe_heel_grasp(points_W, keypoints_W, seed=0, max_candidates=200)
    pitched = [c for c in found if not np.allclose(c.settle_G, np.eye(4))]
    assert pitched and len(pitched) < len(found)
    for c in found:
        normal_G = c.X_WG[:3, :3].T @ heel_frame(keypoints_W)[:3, 0]
        along_y = c.settle_G[:3, :3] @ normal_G
        assert np.allclose(c.settle_G[:3, 3], 0.0)  # about the pads' centre
        assert np.degrees(np.arccos(abs(along_y[1]))) < 8.5  # the yaw's 8 deg about the vertical is not settled
        assert abs(along_y[0]) < 0.15


@pytest.mark.slow
def test_a_lifted_shoe_turns_in_the_pads_as_the_grasps_settle_says():
    """Physics: lifted by a pitched grasp, the shoe turns by the pitch in the pads, as settle_G predicts."""
    ik = IkSolver()
    for sample, world in _shoe_views(N_SHOES):
        points_W, keypoints_W = _cloud(sample)
        try:
            found = plan_shoe_heel_grasp(points_W, keypoints_W, seed=0, max_candidates=200)
        except KpamError:
            continue
        pitched = [c for c in found if not np.allclose(c.settle_G, np.eye(4))]
        if not pitched:
            continue
        best = pitched[0]
        model, data = world.model, world.data
        body = model.body(TARGET).id
        seen = {}

        def X_GO() -> np.ndarray:
            tcp = data.site(TCP_SITE)
            X_WG = make_X(tcp.xmat.reshape(3, 3), tcp.xpos)
            return inv(X_WG) @ make_X(data.xmat[body].reshape(3, 3), data.xpos[body])

        def on_phase(phase: str) -> None:
            if phase in ("grasped", "lifted"):
                seen[phase] = X_GO()

        try:
            grasp_lift_hold(model, data, best.X_WG, best.width_open / 2.0, ik, 0, on_phase)
        except KpamError:
            continue  # no IK for the scripted lines from this view
        _, turned = pose_error(seen["grasped"], seen["lifted"])
        off_m, off = pose_error(best.settle_G @ seen["grasped"], seen["lifted"])
        # measured (the first view with one): turned 22.7 deg; against the settle 2.7 deg and 6.7 mm
        assert np.degrees(turned) > 15.0  # it does turn: carried as closed, the toe would be ~8 cm off
        assert np.degrees(off) < 4.0 and off_m < 0.01
        return
    pytest.fail("no view has a pitched grasp with IK")
