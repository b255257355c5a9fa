"""A lying start: the mug is dropped on its side with its handle clear of the table, and stays where it fell."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from common.geometry import apply
from common.objects.registry import get_category
from common.robot.model import Q_HOME
from common.scenes import MUG_HANDLE_FROM_DOWN_MIN, draw_scene_sample, resting_roll, scene_spec
from services.stacks import local_stack

ROLLS = np.linspace(-np.pi, np.pi, 9)  # [rad] the sample's roll, both ends of the range included
REGION_MARGIN = 0.08  # [m] a mug at rest is this near its drop point (lying, its frame moves by up to its radius)


def _handle_from_down(sample) -> float:
    """[rad] between the dropped mug's handle direction (from its axis, across it) and straight down."""
    cat = get_category("mug")
    keypoints_O = cat.keypoints(cat.sample_params(np.random.default_rng(sample.instance_seed)))
    X_WO = scene_spec(sample).objects[0].X_WO
    bottom, top, handle = (apply(X_WO, keypoints_O[k][None])[0] for k in ("bottom_center", "top_center", "handle_center"))
    axis = (top - bottom) / np.linalg.norm(top - bottom)
    out = (handle - bottom) - ((handle - bottom) @ axis) * axis
    return float(np.arccos(np.clip(-out[2] / np.linalg.norm(out), -1.0, 1.0)))


def test_every_roll_keeps_the_mugs_handle_off_the_bottom_arc():
    sample = draw_scene_sample("mug", "val", 3, lying=True)
    angles = [_handle_from_down(dataclasses.replace(sample, roll=float(r))) for r in ROLLS]
    assert min(angles) >= MUG_HANDLE_FROM_DOWN_MIN - 1e-6
    assert max(angles) == pytest.approx(np.pi, abs=1e-6)  # the middle of the range: handle straight up
    assert resting_roll("shoe", 0.3) == 0.3


@pytest.fixture(scope="module")
def stack():
    stack, bus = local_stack()
    yield stack
    bus.close()


@pytest.mark.parametrize("roll", [-np.pi, -np.pi / 2, 0.0, np.pi])
def test_a_dropped_mug_comes_to_rest_where_it_fell(stack, roll):
    for seed in range(3):
        sample = dataclasses.replace(draw_scene_sample("mug", "val", seed, lying=True), roll=float(roll))
        stack.reset("w", scene_spec(sample), seed)
        stack.hold("w", 2.0, Q_HOME)
        kp = stack.truth("w").objects["mug"].keypoints_W
        centre_W = (kp["bottom_center"] + kp["top_center"]) / 2.0
        assert np.hypot(centre_W[0] - sample.x, centre_W[1] - sample.y) < REGION_MARGIN, seed
        assert abs(kp["top_center"][2] - kp["bottom_center"][2]) < 0.03, seed  # still on its side
