"""The simulator core: worlds by id, limits, instability, rendering and determinism."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import apply, inv
from common.messages import (
    ControlMode,
    RenderRequest,
    ResetRequest,
    SegmentationRequest,
    StepRequest,
    StepStatus,
)
from common.robot.model import DQ_MAX, Q_HOME, Q_MAX, TAU_MAX, WRIST_CAMERA
from common.scenes import single_object_scene
from services.simulator import core as sim_core, render
from services.simulator.core import SimulatorCore
from services.simulator.world import WRENCH_FILTER_S, World


@pytest.fixture(scope="module")
def core():
    c = SimulatorCore()
    yield c
    c.close()


def reset(core, world="w", seed=4):
    return core.reset(ResetRequest(world, single_object_scene("mug", seed), seed))


def test_unknown_world_is_a_typed_error(core):
    with pytest.raises(KpamError) as err:
        core.step("nowhere", StepRequest(ControlMode.POSITION, Q_HOME[None]))
    assert err.value.code is ErrorCode.UNKNOWN_WORLD and "ResetRequest" in err.value.message


@pytest.mark.parametrize("mode,limit", [(ControlMode.POSITION, Q_MAX), (ControlMode.VELOCITY, DQ_MAX), (ControlMode.TORQUE, TAU_MAX)])
def test_out_of_limit_targets_are_refused_and_leave_the_world_untouched(core, mode, limit):
    before = reset(core).state
    target = np.zeros((1, 7))
    target[0, 3] = 1.5 * limit[3]
    with pytest.raises(KpamError) as err:
        core.step("w", StepRequest(mode, target))
    assert err.value.code is ErrorCode.OUT_OF_LIMITS and "[0, 3]" in err.value.message
    assert core.state("w").time == before.time


def test_out_of_limit_position_targets_are_clamped_on_request(core):
    reset(core)
    target = Q_HOME.copy()
    target[0] = 10.0
    reply = core.step("w", StepRequest(ControlMode.POSITION, target[None], clamp=True, n_steps=1))
    assert reply.clamped and reply.state.q_cmd[0] == pytest.approx(Q_MAX[0])


def test_velocity_mode_integrates_the_reference(core):
    reset(core)
    dq = np.zeros(7)
    dq[0] = 0.2
    reply = core.step("w", StepRequest(ControlMode.VELOCITY, np.tile(dq, (100, 1)), n_steps=5))  # 1 s
    assert reply.state.q_cmd[0] - Q_HOME[0] == pytest.approx(0.2, abs=1e-9)
    assert reply.state.q[0] - Q_HOME[0] == pytest.approx(0.2, abs=0.02)


def test_a_step_that_expects_another_servo_reference_is_refused_untouched(core):
    before = reset(core).state
    with pytest.raises(KpamError) as err:
        core.step("w", StepRequest(ControlMode.POSITION, Q_HOME[None], expect_q_cmd=Q_HOME + 0.1))
    assert err.value.code is ErrorCode.CONFLICT and core.state("w").time == before.time
    assert core.step("w", StepRequest(ControlMode.POSITION, Q_HOME[None], expect_q_cmd=Q_HOME)).state.time > before.time


def test_divergence_is_a_typed_result_then_an_error_until_reset(core):
    reset(core)
    core.world("w").data.qvel[:] = 1e30  # provoke MuJoCo's bad-qvel detection
    reply = core.step("w", StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=5))
    assert reply.status is StepStatus.UNSTABLE and "reset" in reply.message
    with pytest.raises(KpamError) as err:
        core.step("w", StepRequest(ControlMode.POSITION, Q_HOME[None]))
    assert err.value.code is ErrorCode.UNSTABLE
    reset(core)
    assert core.step("w", StepRequest(ControlMode.POSITION, Q_HOME[None])).status is StepStatus.OK


def test_a_bad_scene_keeps_the_old_world(core):
    reset(core)
    scene = single_object_scene("mug", 1)
    scene.objects[0] = scene.objects[0].replace(category="teapot")
    with pytest.raises(KpamError) as err:
        core.reset(ResetRequest("w", scene, 0))
    assert err.value.code is ErrorCode.INVALID_FIELD and "teapot" in err.value.message
    assert core.truth("w").objects["mug"].category == "mug"


def test_render_gives_rgbd_with_consistent_calibration(core):
    reset(core)
    img = core.render("w", RenderRequest("wrist_camera", 160, 120))
    assert img.rgb.shape == (120, 160, 3) and img.rgb.dtype == np.uint8 and img.depth.shape == (120, 160)
    seg = core.segmentation("w", SegmentationRequest("wrist_camera", 160, 120))
    mug = seg.ids == 1
    assert mug.sum() > 50, "the mug should be in the wrist camera's view at home"
    # back-project the mug pixels with K and X_WC: they must lie on the mug, near its truth pose
    v, u = np.nonzero(mug & (img.depth > 0))
    z = img.depth[v, u]
    p_C = np.column_stack([(u - img.K[0, 2]) * z / img.K[0, 0], (v - img.K[1, 2]) * z / img.K[1, 1], z])
    p_W = apply(img.X_WC, p_C)
    X_WO = core.truth("w").objects["mug"].X_WO
    p_O = apply(inv(X_WO), p_W)
    assert np.all(np.hypot(p_O[:, 0], p_O[:, 1]) < 0.12) and np.all((p_O[:, 2] > -0.005) & (p_O[:, 2] < 0.13))


def test_same_seed_and_commands_give_an_identical_trajectory():
    rng = np.random.default_rng(11)
    commands = [StepRequest(ControlMode.POSITION, Q_HOME + rng.normal(scale=0.05, size=(50, 7)), n_steps=2, record=True,
                            gripper_width=np.linspace(0.1, 0.0, 50)) for _ in range(3)]
    traces = []
    for _ in range(2):
        c = SimulatorCore()
        reset(c, seed=21)
        traces.append([c.step("w", cmd) for cmd in commands] + [c.truth("w")])
        c.close()
    for a, b in zip(traces[0][:-1], traces[1][:-1]):
        assert np.array_equal(a.q_trace, b.q_trace) and a.state == b.state
    assert traces[0][-1] == traces[1][-1]


def test_realtime_mode_paces_stepping_to_the_wall_clock_and_holds_between_requests():
    import time

    c = SimulatorCore(realtime=True)
    reset(c)
    target = Q_HOME + 0.05
    t0 = time.monotonic()
    reply = c.step("w", StepRequest(ControlMode.POSITION, np.tile(target, (10, 1)), n_steps=10, record=True))  # 0.2 s simulated
    assert time.monotonic() - t0 >= 0.19
    assert reply.q_trace.shape == (10, 7)  # one request, not split into pieces
    before = c.state("w")
    for _ in range(25):
        c.hold_tick(0.02)
    after = c.state("w")
    assert after.time == pytest.approx(before.time + 0.5)
    assert np.array_equal(after.q_cmd, target) and np.abs(after.q - target).max() < 1e-3  # held at the last reference
    with pytest.raises(KpamError) as err:  # refused before anything steps, in real time too
        c.step("w", StepRequest(ControlMode.POSITION, np.tile(target, (5, 1)), expect_q_cmd=Q_HOME))
    assert err.value.code is ErrorCode.CONFLICT and c.state("w").time == after.time
    c.close()


def test_a_blocked_motion_stops_at_the_first_target_beyond_the_tracking_bound(core):
    reset(core)
    far = Q_HOME.copy()
    far[0] += 1.0  # an instant 1 rad jump of the reference: the arm cannot follow within 4 ms
    reply = core.step("w", StepRequest(ControlMode.POSITION, np.tile(far, (50, 1)), n_steps=2, record=True, abort_tracking_err=0.2))
    assert reply.status is StepStatus.TRACKING and reply.tracking_err > 0.2
    assert len(reply.q_trace) < 50 and reply.state.time == pytest.approx(len(reply.q_trace) * 0.004)


def test_a_guarded_step_stops_on_the_force_change_along_its_axis(core):
    reset(core)
    hold = np.tile(Q_HOME, (20, 1))
    core.step("w", StepRequest(ControlMode.POSITION, hold, n_steps=10))  # settled: the filtered reading is steady
    ref_S = core.state("w").wrench_S[:3] + [10.0, 0.0, 0.0]  # a reference 10 N off along x_S
    guard = dict(n_steps=2, abort_force=1.0, force_ref_S=ref_S)
    across = core.step("w", StepRequest(ControlMode.POSITION, hold, force_axis_S=np.array([0.0, 0.0, 1.0]), **guard))
    along = core.step("w", StepRequest(ControlMode.POSITION, hold, force_axis_S=np.array([1.0, 0.0, 0.0]), **guard))
    any_axis = core.step("w", StepRequest(ControlMode.POSITION, hold, **guard))
    own_start = core.step("w", StepRequest(ControlMode.POSITION, hold, n_steps=2, abort_force=1.0))
    assert across.status is StepStatus.OK and own_start.status is StepStatus.OK
    for stopped in (along, any_axis):
        assert stopped.status is StepStatus.CONTACT and "at target 0 of 20" in stopped.message


def test_the_wrist_force_reading_is_the_raw_sensor_low_passed():
    """It starts on the raw value of the held arm (the hand's weight); one physics step after a jump
    of the reference, the raw value has jumped and the reading has moved about dt / WRENCH_FILTER_S
    of the way."""
    world = World("w", single_object_scene("mug", 4), 4)
    start = world.wrench_S.copy()
    world.step(StepRequest(ControlMode.POSITION, np.tile(Q_HOME, (50, 1)), n_steps=10))  # 1 s held
    before = world.wrench_S.copy()
    assert np.linalg.norm(before - start) < 0.05 and np.allclose(before, world._wrench_raw, atol=0.05)
    far = Q_HOME.copy()
    far[5] += 0.5
    world.step(StepRequest(ControlMode.POSITION, far[None], n_steps=1))
    raw_jump = np.linalg.norm(world._wrench_raw - before)
    reading_jump = np.linalg.norm(world.state().wrench_S - before)
    gain = world.model.opt.timestep / WRENCH_FILTER_S
    assert raw_jump > 10.0 and 0.5 * gain * raw_jump < reading_jump < 2.0 * gain * raw_jump


def test_a_scene_that_reuses_a_robot_name_is_refused(core):
    scene = single_object_scene("mug", 1)
    scene.objects[0] = scene.objects[0].replace(name="wrist_camera")
    with pytest.raises(KpamError) as err:
        core.reset(ResetRequest("w2", scene, 0))
    assert err.value.code is ErrorCode.INVALID_FIELD and "taken by the robot" in err.value.message


def test_gripper_widths_outside_the_stroke_are_refused_or_clamped(core):
    reset(core)
    req = StepRequest(ControlMode.POSITION, Q_HOME[None], gripper_width=np.array([0.2]))
    with pytest.raises(KpamError) as err:
        core.step("w", req)
    assert err.value.code is ErrorCode.OUT_OF_LIMITS
    assert core.step("w", req.replace(clamp=True)).clamped


def test_reset_reports_the_fixture_sites_as_the_workcell_calibration(core):
    reply = core.reset(ResetRequest("frames", single_object_scene("mug", 0), 0))
    frames = reply.fixture_frames
    assert {"table_surface", "shelf_surface", "rack_peg_root", "rack_peg_tip", "bin_floor"} <= set(frames)
    assert "tcp" not in frames and not any(name.startswith("mug") for name in frames)  # robot and object sites are not calibration
    np.testing.assert_allclose(frames["shelf_surface"][:3, 3], [0.45, -0.42, 0.10], atol=1e-9)
    peg = frames["rack_peg_tip"][:3, 3] - frames["rack_peg_root"][:3, 3]
    np.testing.assert_allclose(peg / np.linalg.norm(peg), frames["rack_peg_tip"][:3, 0], atol=1e-9)  # +x along the peg


def _drop_spare_renderers() -> None:
    def drop():
        for spare in render._SPARE.values():
            for r in spare:
                r.close()
        render._SPARE.clear()

    render._GL_THREAD.submit(drop).result()


def test_a_reset_reuses_the_last_worlds_renderer_and_draws_the_same_frames():
    scenes = [single_object_scene("mug", s) for s in (3, 4)]
    _drop_spare_renderers()
    fresh = SimulatorCore()
    fresh.reset(ResetRequest("w", scenes[1], 4))
    expected = fresh.render("w", RenderRequest(WRIST_CAMERA, 160, 120, noise=False))
    fresh.close()
    _drop_spare_renderers()
    core = SimulatorCore()
    core.reset(ResetRequest("w", scenes[0], 3))
    core.render("w", RenderRequest(WRIST_CAMERA, 160, 120, noise=False))
    core.reset(ResetRequest("w", scenes[1], 4))  # the first world's renderer is rebound to the second's model
    assert len(render._SPARE[(160, 120)]) == 1
    frame = core.render("w", RenderRequest(WRIST_CAMERA, 160, 120, noise=False))
    assert not render._SPARE[(160, 120)]  # taken
    core.close()
    np.testing.assert_array_equal(frame.rgb, expected.rgb)
    np.testing.assert_array_equal(frame.depth, expected.depth)


def test_the_scene_samples_lighting_reaches_the_render_and_a_light_from_below_is_refused():
    from dataclasses import replace

    from common.messages import LightingSpec
    from common.scenes import draw_scene_sample, scene_spec

    sample = draw_scene_sample("mug", "test", 5)
    brightness = []
    for light in (replace(sample, key_light=0.2, ambient=0.1), sample, replace(sample, key_light=1.0, ambient=0.6)):
        core = SimulatorCore()
        core.reset(ResetRequest("w", scene_spec(light), 5))
        brightness.append(core.render("w", RenderRequest("external", 80, 60, noise=False)).rgb.mean())
        core.close()
    assert brightness[0] < brightness[1] < brightness[2]
    with pytest.raises(KpamError) as err:
        LightingSpec(np.array([0.0, 0.0, 1.0]))
    assert err.value.code is ErrorCode.INVALID_FIELD and "must point down" in err.value.message


def test_worlds_can_be_deleted_and_idle_ones_expire_when_room_is_needed(monkeypatch):
    clock = [1000.0]
    monkeypatch.setattr(sim_core.time, "monotonic", lambda: clock[0])
    core = SimulatorCore(max_worlds=2, world_ttl_s=60.0)
    scene = single_object_scene("mug", 3)
    core.reset(ResetRequest("a", scene, 0))
    core.reset(ResetRequest("b", scene, 0))
    with pytest.raises(KpamError) as err:
        core.reset(ResetRequest("c", scene, 0))
    assert err.value.code is ErrorCode.OVERSIZE and "DeleteWorldRequest" in err.value.message
    assert core.delete("a").worlds_left == 1
    with pytest.raises(KpamError) as err:
        core.state("a")
    assert err.value.code is ErrorCode.UNKNOWN_WORLD
    core.reset(ResetRequest("c", scene, 0))  # room again
    clock[0] += 30.0
    core.state("c")  # c is used, b is not
    clock[0] += 40.0  # b idle 70 s, c 40 s
    core.reset(ResetRequest("d", scene, 0))
    assert core.world_ids() == ["c", "d"]
    core.close()


def test_one_render_gives_the_renderers_own_rgb_and_depth():
    import mujoco

    from services.simulator.scene_builder import build_model

    model, _ = build_model(single_object_scene("mug", 5))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, WRIST_CAMERA)

    def frames():
        r = mujoco.Renderer(model, 120, 160)
        r.update_scene(data, camera=cam)
        rgb = r.render().copy()
        r.enable_depth_rendering()
        r.update_scene(data, camera=cam)
        depth = r.render().copy()
        r.disable_depth_rendering()
        r.update_scene(data, camera=cam)
        one_pass = render.render_rgbd(r)
        r.close()
        return rgb, depth, one_pass

    rgb, depth, (rgb_1, depth_1) = render._GL_THREAD.submit(frames).result()
    np.testing.assert_array_equal(rgb_1, rgb)
    hit = depth < 0.99 * model.vis.map.zfar * model.stat.extent
    assert hit.sum() > 1000 and np.all(depth_1[~hit] == 0.0)
    np.testing.assert_allclose(depth_1[hit], depth[hit], rtol=1e-6)
