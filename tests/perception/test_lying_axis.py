"""The lying-axis refit: a lying mug's end keypoints moved onto the horizontal cylinder of its cloud."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception.lying_axis import MAX_TURN, fit_horizontal_cylinder, refit_lying_ends

RADIUS, LENGTH = 0.04, 0.10  # [m]
BOTTOM_W = np.array([0.55, -0.03, RADIUS])  # [m] a lying mug rests on its side: the axis at its radius


def lying_mug_cloud(yaw: float, rng: np.random.Generator, n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """Points of the upper 200 deg of a lying cylinder's wall (what wrist views from above see) and a
    handle loop standing out of it, 1 mm noise; and the true top end."""
    axis = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    across = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    s = rng.uniform(0.0, LENGTH, n)
    phi = rng.uniform(-np.radians(100.0), np.radians(100.0), n)  # from straight up
    wall = BOTTOM_W + s[:, None] * axis + RADIUS * (np.sin(phi)[:, None] * across + np.cos(phi)[:, None] * up)
    t = rng.uniform(0.0, np.pi, n // 5)
    handle_dir = np.cos(0.4) * up + np.sin(0.4) * across  # the handle 23 deg off straight up
    handle = (BOTTOM_W + (0.5 * LENGTH + 0.03 * np.cos(t))[:, None] * axis
              + (RADIUS + 0.03 * np.sin(t))[:, None] * handle_dir)
    cloud = np.vstack([wall, handle]) + rng.normal(0.0, 0.001, (n + n // 5, 3))
    return cloud, BOTTOM_W + LENGTH * axis


def collapsed_detection(top_W: np.ndarray, turn: float) -> dict[str, np.ndarray]:
    """Ends pulled 60 % of the way to the middle, the axis turned by ``turn`` [rad] about the vertical."""
    mid = (BOTTOM_W + top_W) / 2.0
    c, s = np.cos(turn), np.sin(turn)
    half = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ (top_W - mid) * 0.4
    return {"bottom_center": mid - half, "top_center": mid + half, "handle_center": mid + [0.0, 0.0, 0.07]}


@pytest.mark.parametrize("yaw", [0.3, 1.9, -2.4])
def test_the_cylinder_fit_finds_a_lying_axis_beside_its_handle(yaw):
    cloud, top_W = lying_mug_cloud(yaw, np.random.default_rng(1))
    fit = fit_horizontal_cylinder(cloud)
    true_axis = (top_W - BOTTOM_W) / LENGTH
    assert np.degrees(np.arccos(abs(fit.axis_W @ true_axis))) < 5.0 + 1e-9  # 5 deg steps
    assert fit.radius == pytest.approx(RADIUS, abs=0.004) and fit.cost < 0.002
    to_axis = (fit.p_W - BOTTOM_W) - ((fit.p_W - BOTTOM_W) @ true_axis) * true_axis
    assert np.linalg.norm(to_axis) < 0.004  # [m] the fitted axis line runs through the true one


@pytest.mark.parametrize("yaw", [0.3, 1.9, -2.4])
def test_collapsed_ends_move_out_to_the_cloud_and_keep_the_detected_order(yaw):
    cloud, top_W = lying_mug_cloud(yaw, np.random.default_rng(2))
    detected = collapsed_detection(top_W, np.radians(25.0))
    refit, used = refit_lying_ends("mug", detected, cloud)
    assert used
    assert np.linalg.norm(refit["bottom_center"] - BOTTOM_W) < 0.008  # [m] (detected: 3+ cm off)
    assert np.linalg.norm(refit["top_center"] - top_W) < 0.008
    np.testing.assert_array_equal(refit["handle_center"], detected["handle_center"])
    swapped = {**detected, "bottom_center": detected["top_center"], "top_center": detected["bottom_center"]}
    flipped, _ = refit_lying_ends("mug", swapped, cloud)
    assert np.linalg.norm(flipped["bottom_center"] - top_W) < 0.008  # the network decides which end is which


def bottom_disk(top_W: np.ndarray, rng: np.random.Generator, n: int = 400) -> np.ndarray:
    """Points of the closed end's face, a disk across the axis at BOTTOM_W, 1 mm noise."""
    axis = (top_W - BOTTOM_W) / LENGTH
    u = np.cross(axis, [0.0, 0.0, 1.0])
    r, phi = RADIUS * np.sqrt(rng.uniform(0.0, 1.0, n)), rng.uniform(-np.pi, np.pi, n)
    disk = BOTTOM_W + r[:, None] * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * np.array([0.0, 0.0, 1.0]))
    return disk + rng.normal(0.0, 0.001, (n, 3))


@pytest.mark.parametrize("yaw", [0.3, 1.9, -2.4])
def test_a_seen_bottom_face_puts_swapped_ends_right(yaw):
    rng = np.random.default_rng(4)
    wall, top_W = lying_mug_cloud(yaw, rng)
    cloud = np.vstack([wall, bottom_disk(top_W, rng)])
    detected = collapsed_detection(top_W, np.radians(25.0))
    swapped = {**detected, "bottom_center": detected["top_center"], "top_center": detected["bottom_center"]}
    for keypoints_W in (detected, swapped):
        refit, used = refit_lying_ends("mug", keypoints_W, cloud)
        assert used
        assert np.linalg.norm(refit["bottom_center"] - BOTTOM_W) < 0.008  # [m] at the face, whatever the network said
        assert np.linalg.norm(refit["top_center"] - top_W) < 0.008


def test_the_detection_stands_where_the_refit_does_not_apply():
    rng = np.random.default_rng(3)
    cloud, top_W = lying_mug_cloud(0.7, rng)
    lying = collapsed_detection(top_W, 0.0)
    upright = {**lying, "top_center": lying["bottom_center"] + [0.0, 0.0, LENGTH]}
    blob = rng.uniform([0.45, -0.1, 0.0], [0.6, 0.1, 0.12], (3000, 3))  # no circular profile in any direction
    line = np.column_stack([np.linspace(0.5, 0.6, 300), np.zeros(300), np.full(300, 0.04)])  # one spot in profile
    with_nan = cloud.copy()
    with_nan[::2] = np.nan  # half the points unusable: the rest still fit
    assert refit_lying_ends("mug", lying, with_nan)[1]
    turned = collapsed_detection(top_W, np.radians(80.0))  # the detection's order of the ends says nothing
    cases = {"upright": ("mug", upright, cloud), "no cylinder": ("mug", lying, blob), "a line": ("mug", lying, line),
             "one point": ("mug", lying, np.tile(BOTTOM_W, (300, 1))), "all NaN": ("mug", lying, np.full((300, 3), np.nan)),
             "axis far from the detection": ("mug", turned, cloud),
             "few points": ("mug", lying, cloud[:150]), "a category that never lies": ("shoe", lying, cloud)}
    for what, (category, keypoints_W, points_W) in cases.items():
        same, used = refit_lying_ends(category, keypoints_W, points_W)
        assert not used and all(np.array_equal(same[k], keypoints_W[k]) for k in keypoints_W), what


def test_the_views_that_agree_with_the_fit_decide_the_order_where_the_others_collapsed():
    cloud, top_W = lying_mug_cloud(1.9, np.random.default_rng(5))
    right = {"bottom_center": BOTTOM_W + [0.004, 0.0, 0.0], "top_center": top_W + [0.0, 0.004, 0.0],
             "handle_center": (BOTTOM_W + top_W) / 2.0 + [0.0, 0.0, 0.07]}
    turned = collapsed_detection(top_W, np.radians(80.0))  # its own axis says nothing, its order less
    swapped = {**turned, "bottom_center": turned["top_center"], "top_center": turned["bottom_center"]}
    views = {k: np.stack([turned[k], right[k], swapped[k]]) for k in right}
    median = {k: np.median(v, axis=0) for k, v in views.items()}
    axis = median["top_center"] - median["bottom_center"]
    true_axis = (top_W - BOTTOM_W) / LENGTH
    assert abs(axis @ true_axis) < np.cos(MAX_TURN) * np.linalg.norm(axis)  # the median of all three: no axis
    refit, used = refit_lying_ends("mug", views, cloud)
    assert used
    assert np.linalg.norm(refit["bottom_center"] - BOTTOM_W) < 0.008  # [m]
    assert np.linalg.norm(refit["top_center"] - top_W) < 0.008
    np.testing.assert_array_equal(refit["handle_center"], right["handle_center"])  # the agreeing view's
