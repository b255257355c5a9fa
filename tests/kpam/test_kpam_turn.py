"""A ``[turn]`` task: T_action in closed form, a turn about the vertical and a shift on the table that keep a lying
mug's height and tilt, and its yaw search, which turns the axis about the spot; malformed turns are INVALID_FIELD
naming the field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import apply, make_X, rot_axis_angle
from common.messages import KpamRequest
from common.tasks import load_task, parse_task
from services.episodes.task import BoundTask
from services.planner.core import PlannerCore

REPO_TASKS = Path(__file__).parents[2] / "common" / "tasks"
TABLE = {"table_surface": make_X(p=[0.65, 0.0, 0.0])}
TURN = """
name = "t"
keypoints = ["a", "b"]

[turn]
frame = "table_surface"
from = "a"
to = "b"
axis = [-1.0, 1.0]
target = [-0.07, 0.0]
"""


def lying_mug_W(yaw: float, tilt: float) -> dict[str, np.ndarray]:
    """A lying mug's keypoints [m]: bottom at (0.44, -0.09, 4.5 cm), 10 cm to the top, its axis ``tilt`` [rad] below
    horizontal and turned ``yaw`` [rad] about +z; the handle above the axis."""
    R = rot_axis_angle([0.0, 0.0, 1.0], yaw) @ rot_axis_angle([0.0, 1.0, 0.0], tilt)
    X = make_X(R, [0.44, -0.09, 0.045])
    return {k: apply(X, p) for k, p in {"bottom_center": np.zeros(3), "top_center": [0.1, 0.0, 0.0],
                                         "handle_center": [0.05, 0.0, 0.04]}.items()}


@pytest.mark.parametrize("yaw", [-2.0, -np.pi / 2, 0.3, 3.0])
def test_a_turn_sets_a_lying_mug_down_turned_in_place_of_the_table_at_its_own_height(yaw):
    keypoints_W = lying_mug_W(yaw, tilt=0.08)
    T = PlannerCore().solve_kpam(KpamRequest("mug_turned_on_table", keypoints_W, TABLE)).T_action
    moved = {k: apply(T, p) for k, p in keypoints_W.items()}
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, 1.0], atol=1e-12)  # a turn about the vertical only
    for k in keypoints_W:
        assert moved[k][2] == pytest.approx(keypoints_W[k][2], abs=1e-12)  # height and tilt kept: it rests as it lay
    np.testing.assert_allclose(moved["bottom_center"][:2], [0.58, 0.0], atol=1e-12)
    axis_xy = (moved["top_center"] - moved["bottom_center"])[:2]
    np.testing.assert_allclose(axis_xy / np.linalg.norm(axis_xy), np.array([-1.0, 1.0]) / np.sqrt(2), atol=1e-12)
    assert load_task("mug_turned_on_table").kpam.terms == ()


def test_a_standing_axis_cannot_be_turned():
    standing = {"a": np.array([0.5, 0.0, 0.0]), "b": np.array([0.5, 0.0, 0.1])}
    with pytest.raises(KpamError) as err:
        PlannerCore().solve_kpam(KpamRequest(keypoints_W=standing, fixture_frames=TABLE, spec_toml=TURN))
    assert err.value.code is ErrorCode.INVALID_FIELD and "a -> b is vertical" in err.value.message


@pytest.mark.parametrize("edit, where, why", [
    (('to = "b"', 'to = "a"'), "spec.turn.to", "two different keypoints"),
    (('to = "b"', 'to = "z"'), "spec.turn", "unknown keypoints ['z']"),
    (("axis = [-1.0, 1.0]", "axis = [0.0, 0.0]"), "spec.turn.axis", "zero-length"),
    (("axis = [-1.0, 1.0]", "axis = [-1.0, 1.0, 0.0]"), "spec.turn.axis", "shape (2,)"),
    (("target = [-0.07, 0.0]", "targt = [-0.07, 0.0]"), "spec.turn.target", "missing"),
    (("[turn]", '[[terms]]\nname = "x"\nkind = "point_target"\nkeypoint = "a"\ntarget = [0, 0, 0]\n\n[turn]'), "spec.turn",
     "either [[terms]] or a [turn]"),
])
def test_a_malformed_turn_names_the_field(edit, where, why):
    with pytest.raises(KpamError) as err:
        parse_task(TURN.replace(*edit, 1))
    assert err.value.code is ErrorCode.INVALID_FIELD
    assert err.value.message.startswith(where) and why in err.value.message, err.value.message


def test_the_turns_yaw_search_turns_its_axis_about_the_spot_and_keeps_the_spot_and_the_height():
    keypoints_W = lying_mug_W(0.3, tilt=0.08)
    spec = BoundTask(load_task("mug_turned_on_table"), TABLE)
    T = PlannerCore().solve_kpam(KpamRequest("mug_turned_on_table", keypoints_W, TABLE)).T_action
    directions = []
    for T_turned, _ in [(T, 0.0), *spec.yaw_turns(T, keypoints_W)]:
        moved = {k: apply(T_turned, p) for k, p in keypoints_W.items()}
        np.testing.assert_allclose(moved["bottom_center"], apply(T, keypoints_W["bottom_center"]), atol=1e-12)
        assert moved["top_center"][2] == pytest.approx(keypoints_W["top_center"][2], abs=1e-12)
        assert spec.failed_checks(moved) == []
        axis_xy = (moved["top_center"] - moved["bottom_center"])[:2]
        directions.append(round(float(np.degrees(np.arctan2(axis_xy[1], axis_xy[0]))) % 360))
    assert directions == [135, 90, 180, 45, 225]  # the robot's left front, then +y, -x, (1, 1), (-1, -1)


def test_a_turns_yaw_search_about_another_keypoint_is_refused():
    text = (REPO_TASKS / "mug_turned_on_table.toml").read_text().replace(
        'keypoint = "bottom_center"\nframe = "table_surface"\nangles', 'keypoint = "top_center"\nframe = "table_surface"\nangles')
    with pytest.raises(KpamError) as exc:
        parse_task(text, "t")
    assert exc.value.code is ErrorCode.INVALID_FIELD and "only a search about there keeps it" in exc.value.message
