"""Carmine-like RGB-D noise: z^2 growth, disparity quantisation, dropped edges, seeding, the core hook."""

import numpy as np
import pytest

from common.messages import RenderRequest, ResetRequest
from common.robot.model import camera_intrinsics
from common.scenes import single_object_scene
from services.simulator.core import SimulatorCore
from services.simulator.sensor_noise import SensorNoise, edge_pixels

W, H = 320, 240
K = camera_intrinsics(W, H, 49.134343)  # the wrist camera's intrinsics at 320x240
RGB = np.full((H, W, 3), 128, dtype=np.uint8)


def _plane(z: float) -> np.ndarray:
    return np.full((H, W), z, dtype=np.float32)


def _depth_error_rms(noise: SensorNoise, z: float, spread: float = 0.0, seed: int = 0) -> float:
    """RMS depth error [m] on a plane facing the camera at z [m], ramped by +-spread * z across the
    image (so quantisation is seen at every phase of its steps)."""
    truth = (z * (1.0 + spread * np.linspace(-1.0, 1.0, W, dtype=np.float32)))[None].repeat(H, 0)
    _, depth = noise.apply(RGB, truth, K, np.random.default_rng(seed))
    valid = depth > 0
    assert valid.mean() > 0.99  # a plane inside the range keeps its pixels
    return float(np.sqrt(np.mean((depth[valid] - truth[valid]) ** 2)))


def test_depth_noise_std_is_k_z_squared_and_grows_like_z_squared():
    noise = SensorNoise(disparity_step=0.0)
    for z in (0.5, 1.2):
        assert _depth_error_rms(noise, z) == pytest.approx(noise.depth_k * z**2, rel=0.05)
    # With quantisation on, the total error still scales like z^2 (both live in disparity).
    ratio = _depth_error_rms(SensorNoise(), 1.2, 0.05) / _depth_error_rms(SensorNoise(), 0.5, 0.05)
    assert ratio == pytest.approx((1.2 / 0.5) ** 2, rel=0.1)


def test_disparity_quantisation_gives_depth_steps_of_z2_over_8fb():
    noise = SensorNoise(depth_k=0.0)
    z = np.linspace(0.9, 1.1, W, dtype=np.float32)[None].repeat(H, 0)  # a ramp in depth
    _, depth = noise.apply(RGB, z, K, np.random.default_rng(0))
    levels = np.unique(depth[depth > 0])
    fb = K[0, 0] * noise.baseline
    np.testing.assert_allclose(fb / levels, np.rint(fb / levels * 8.0) / 8.0, atol=1e-4)  # disparities on the 1/8 px grid
    steps = np.diff(levels)
    mid = 0.5 * (levels[1:] + levels[:-1])
    np.testing.assert_allclose(steps, mid**2 / (8.0 * fb), rtol=0.02)
    assert steps.min() > 5e-3  # about 6.3 mm at 1 m for f = 262.5 px, b = 7.5 cm


def test_pixels_on_the_far_side_of_a_depth_edge_are_dropped():
    depth = _plane(1.0)
    depth[100:140, 140:180] = 0.6  # a box in front of a wall
    _, noisy = SensorNoise().apply(RGB, depth, K, np.random.default_rng(0))
    width = 1  # 2 px at 640, scaled to 320
    ring = np.zeros((H, W), bool)
    ring[100 - width:140 + width, 140 - width:180 + width] = True
    ring[100:140, 140:180] = False
    assert np.all(noisy[ring] == 0.0)  # the wall next to the box
    assert np.all(noisy[102:138, 142:178] > 0.0)  # the box's face itself stays
    assert np.all(noisy[:90] > 0.0)
    assert edge_pixels(depth, 0.03, width).sum() == ring.sum()


def test_grazing_surfaces_and_out_of_range_depth_are_dropped():
    u = np.arange(W, dtype=np.float32)
    slope = (u - K[0, 2]) / K[0, 0]  # x / z along a row
    steep = (0.8 / (1.0 + 12.0 * slope))[None].repeat(H, 0)  # a plane z = 0.8 - 12 x: incidence ~85 deg
    steep[:, slope < -0.05] = 0.0
    _, noisy = SensorNoise().apply(RGB, steep, K, np.random.default_rng(0))
    assert (noisy[:, slope > 0.02] == 0).mean() > 0.95
    _, noisy = SensorNoise().apply(RGB, _plane(0.3), K, np.random.default_rng(0))
    assert np.all(noisy == 0)  # nearer than the Carmine 1.09's 0.35 m


def test_rgb_stays_uint8_in_range_and_changes_mildly():
    rgb = np.random.default_rng(1).integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    out, depth = SensorNoise().apply(rgb, None, K, np.random.default_rng(0))
    assert depth is None and out.dtype == np.uint8 and out.shape == rgb.shape
    diff = out.astype(int) - rgb.astype(int)
    assert 0 < np.abs(diff).mean() < 20


def _core_with_a_mug(seed: int) -> SimulatorCore:
    core = SimulatorCore()
    core.reset(ResetRequest("w", single_object_scene("mug", 0), seed=seed))
    return core


def test_the_core_renders_seeded_noise_and_the_exact_render_on_request():
    def frames(seed: int):
        core = _core_with_a_mug(seed)
        noisy = [core.render("w", RenderRequest("external", 160, 120)) for _ in range(2)]
        clean = core.render("w", RenderRequest("external", 160, 120, noise=False))
        state = core.state("w")
        core.close()
        return noisy, clean, state

    (a1, a2), clean, state = frames(3)
    (b1, b2), clean_b, state_b = frames(3)
    (c1, _), _, _ = frames(4)
    assert np.array_equal(a1.depth, b1.depth) and np.array_equal(a1.rgb, b1.rgb)  # same seed: same frames
    assert np.array_equal(a2.depth, b2.depth)
    assert not np.array_equal(a1.depth, a2.depth)  # the generator advances per frame
    assert not np.array_equal(a1.depth, c1.depth)  # another seed, other noise
    np.testing.assert_array_equal(clean.depth, clean_b.depth)
    np.testing.assert_array_equal(state.q, state_b.q)  # rendering noise never touches the physics
    exact = SimulatorCore()
    exact.reset(ResetRequest("w", single_object_scene("mug", 0), seed=99))
    reference = exact.render("w", RenderRequest("external", 160, 120, noise=False))
    exact.close()
    np.testing.assert_array_equal(clean.rgb, reference.rgb)  # noise=False: the seed does not matter
    np.testing.assert_array_equal(clean.depth, reference.depth)
    assert clean.rgb.dtype == a1.rgb.dtype == np.uint8
