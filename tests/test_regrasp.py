"""The regrasp's trigger (services.episodes.pick_place._lies): a mug whose detected axis is more than 45 degrees
from vertical lies; an object without a bottom-to-top axis never does."""

from __future__ import annotations

import numpy as np
import pytest

from common.objects.registry import get_category
from common.tasks import load_task
from services.episodes.pick_place import REGRASP_TASK, _lies


@pytest.mark.parametrize("tilt_deg, lies", [(0.0, False), (30.0, False), (44.0, False), (46.0, True), (90.0, True), (180.0, True)])
def test_a_mug_lies_when_its_detected_axis_is_over_45_degrees_from_vertical(tilt_deg, lies):
    tilt = np.radians(tilt_deg)
    bottom = np.array([0.5, 0.1, 0.05])
    keypoints_W = {"bottom_center": bottom, "top_center": bottom + 0.1 * np.array([np.sin(tilt), 0.0, np.cos(tilt)]),
                   "handle_center": bottom + [0.0, 0.06, 0.05]}
    assert _lies(keypoints_W) is lies


def test_a_shoe_never_lies_and_the_regrasp_task_stands_a_mug_upright_on_the_table():
    shoe = get_category("shoe").keypoint_names
    assert not _lies({name: np.array([0.0, 0.0, -0.1 * i]) for i, name in enumerate(shoe)})
    task = load_task(REGRASP_TASK)
    assert task.episode.category == "mug" and task.episode.place_contacts == ("table_top",)
    [upright] = [t for t in task.kpam.terms if t.name == "upright"]
    assert (upright.keypoint_from, upright.keypoint_to, upright.frame) == ("bottom_center", "top_center", "table_surface")
    np.testing.assert_array_equal(upright.axis_F, [0.0, 0.0, 1.0])
    assert {c.name for c in task.episode.success} == {"on_spot", "upright"}
