"""Task files' [episode] tables: loading, success checks and placement errors against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import apply, make_X, rot_axis_angle
from common.messages import KpamRequest
from common.tasks import load_task, parse_task, task_names
from common.tasks.episode_spec import InsertionSpec
from services.episodes.task import BoundTask
from services.planner.core import PlannerCore
from tests.kpam.cases import mug_keypoints_W

X_WS = make_X(p=[0.45, -0.42, 0.10])  # shelf_surface as in the standard scene
FRAMES = {"shelf_surface": X_WS}


def on_shelf(tilt: float = 0.0, shift=(0.0, 0.0, 0.0)) -> dict[str, np.ndarray]:
    """Mug keypoints standing at the shelf's centre, tilted about x by ``tilt`` [rad], shifted [m]."""
    R = rot_axis_angle([1, 0, 0], tilt)
    base = X_WS[:3, 3] + np.asarray(shift)
    return {"bottom_center": base, "top_center": base + R @ [0, 0, 0.1], "handle_center": base + R @ [0, 0.07, 0.05]}


@pytest.mark.parametrize("task", task_names())
def test_every_task_file_has_an_episode(task):
    spec = load_task(task).episode
    assert spec.success and spec.category in ("mug", "shoe")
    assert np.linalg.norm(spec.approach_offset_F) > 0.0


def test_shelf_checks_and_placement_errors_by_hand():
    spec = BoundTask(load_task("mug_on_shelf"), FRAMES)
    assert spec.failed_checks(on_shelf()) == []
    assert spec.failed_checks(on_shelf(tilt=np.radians(20.0))) == ["upright"]  # 20 deg > 15 deg
    assert spec.failed_checks(on_shelf(tilt=np.radians(10.0))) == []
    assert spec.failed_checks(on_shelf(shift=(0.0, 0.25, 0.0))) == ["on_shelf"]  # off the 20 cm half-length
    errors = spec.placement_errors(on_shelf(shift=(0.03, 0.0, 0.0)))
    # bottom_center's target is the surface's centre; handle_center's L2 target is (0, 0.07, 0.05) in S
    assert errors["bottom_center"] == pytest.approx(0.03)
    assert errors["handle_center"] == pytest.approx(0.03)


@pytest.mark.parametrize("task", task_names())
def test_only_the_rack_names_a_precise_keypoint(task):
    assert load_task(task).episode.precise_keypoint == ("handle_center" if task == "mug_on_rack" else "")


@pytest.mark.parametrize("task", task_names())
def test_every_placing_task_plans_around_the_completed_mesh_by_default(task):
    completed = ("mug_on_rack", "mug_in_container", "mug_on_shelf", "shoe_on_rack")  # the regrasp's sub-tasks run with
    # their parent's
    assert load_task(task).episode.geometry == ("completed" if task in completed else "none")


@pytest.mark.parametrize("task", task_names())
def test_only_the_stand_up_ranks_a_lying_mugs_rim_grasps_first_and_only_the_turn_and_the_rack_hold_a_handle(task):
    expected = {"mug_upright_on_table": "rim", "mug_turned_on_table": "body_or_handle",
                "mug_on_rack": "body_or_handle"}.get(task, "body")
    assert load_task(task).episode.lying_grasp == expected


def test_approach_shift_is_expressed_in_the_frame():
    X_WP = make_X(rot_axis_angle([0, 0, 1], np.pi / 2), [0.5, 0.48, 0.22])
    spec = BoundTask(load_task("mug_on_rack"), {"rack_peg_tip": X_WP})
    np.testing.assert_allclose(spec.approach_shift_W(), [0.0, 0.10, 0.0], atol=1e-12)


@pytest.mark.parametrize("task", task_names())
def test_only_the_rack_is_a_guarded_insertion(task):
    assert (load_task(task).episode.insertion is not None) == (task == "mug_on_rack")


def test_insertion_offsets_fill_the_ellipse_nearest_first_then_between_the_first_grids_points():
    insertion = InsertionSpec(1.0, np.array([0.0, 0.02, 0.008]), 0.004, np.array([0.0, 0.0, -0.01]))
    offsets = np.array(insertion.offsets_F())
    # grid points with (y / 20 mm)^2 + (z / 8 mm)^2 <= 1: 11 at z = 0, 9 at each z = +-4 mm, 1 at each z = +-8 mm;
    # then the grid shifted by 2 mm along y and z: 10 at each z = +-2 mm, 6 at each z = +-6 mm
    assert len(offsets) == 31 + 32 and len({tuple(o) for o in offsets.round(9)}) == 63
    first, between = offsets[:31], offsets[31:]
    np.testing.assert_array_equal(offsets[0], 0.0)
    assert np.all(offsets[:, 0] == 0.0)  # no search along the approach axis
    for grid, shift in ((first, 0.0), (between, 0.002)):  # [m] multiples of the step, moved by the shift
        steps = (grid[:, 1:] - shift) / 0.004
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    for grid in (first, between):
        norm = (grid[:, 1] / 0.02) ** 2 + (grid[:, 2] / 0.008) ** 2
        assert np.all(norm <= 1.0 + 1e-9) and np.all(np.diff(norm) >= -1e-12)  # each nearest first
        np.testing.assert_allclose(grid.sum(axis=0), 0.0, atol=1e-12)  # symmetric
    X_WP = make_X(rot_axis_angle([0, 0, 1], np.pi / 2), [0.5, 0.48, 0.22])
    spec = BoundTask(load_task("mug_on_rack"), {"rack_peg_tip": X_WP})
    np.testing.assert_allclose(spec.insertion_probe_W(), [0.0, 0.0, -0.015], atol=1e-12)
    np.testing.assert_allclose(spec.insertion_offsets_W()[1], [0.004, 0.0, 0.0], atol=1e-12)


EPISODE = """
name = "t"
keypoints = ["bottom_center", "top_center"]
[[terms]]
name = "p"
kind = "point_target"
keypoint = "bottom_center"
target = [0.0, 0.0, 0.0]
[episode]
category = "mug"
approach_frame = "world"
approach_offset = [0.0, 0.0, 0.1]
"""

OK = '\n[[episode.success]]\nkind = "in_box"\nkeypoint = "top_center"\nlo = [0, 0, 0]\nhi = [1, 1, 1]'


def yaw_search(keypoint: str = "bottom_center", frame: str = "world", angles: str = "[90]", extra: str = "") -> str:
    """An [episode.yaw_search] table (then ``extra`` lines in it)."""
    return f'[episode.yaw_search]\nkeypoint = "{keypoint}"\nframe = "{frame}"\nangles_deg = {angles}' + (f"\n{extra}" if extra else "")


@pytest.mark.parametrize("extra, says", [
    ("", "success"),
    ('[[episode.success]]\nkind = "near"\nkeypoint = "top_center"', "unknown 'near'"),
    ('[[episode.success]]\nkind = "in_box"\nkeypoint = "handle_center"\nlo = [0, 0, 0]\nhi = [1, 1, 1]', "unknown keypoints"),
    ('[[episode.success]]\nkind = "in_box"\nkeypoint = "top_center"\nlo = [0, 0, 2]\nhi = [1, 1, 1]', "exceeds hi"),
    ('[[episode.success]]\nkind = "in_box"\nkeypoint = "top_center"\nlo = [0, 0, 0]\nhi = [1, 1, 1]\ncolour = 1', "unknown keys"),
    ('precise_keypoint = "handle_center"\n[[episode.success]]\nkind = "in_box"\nkeypoint = "top_center"\nlo = [0, 0, 0]\n'
     'hi = [1, 1, 1]', "is not one of the task's keypoints"),
    ('lying_grasp = "side"' + OK, "'side' is not one of ['body', 'rim', 'body_or_handle']"),
    ('geometry = "template"' + OK, "'template' is not one of ['none', 'keypoints', 'completed']"),
    ('[episode.insertion]\nforce = 0.0\nsearch = [0, 0.01, 0.01]\nstep = 0.002\nprobe = [0, 0, -0.01]' + OK, "must be > 0"),
    ('[episode.insertion]\nforce = 1.0\nsearch = [0, -0.01, 0.01]\nstep = 0.002\nprobe = [0, 0, -0.01]' + OK, "semi-axes >= 0"),
    ('[episode.insertion]\nforce = 1.0\nsearch = [0, 0.05, 0.05]\nstep = 0.002\nprobe = [0, 0, -0.01]' + OK, "more than 200"),
    ('[episode.insertion]\nforce = 1.0\nsearch = [1, 1, 1]\nstep = 1e-6\nprobe = [0, 0, -0.01]' + OK, "a search grid of"),
    ('[episode.insertion]\nforce = 1.0\nsearch = [0, 0.01, 0.01]\nstep = 0.002\nprobe = [0, 0, 0]' + OK, "zero-length"),
    (yaw_search(keypoint="top_center") + OK, "no point_target on 'top_center'"),
    (yaw_search(frame="shelf") + OK, "no point_target"),
    (yaw_search(angles="[]") + OK, "non-empty list"),
    (yaw_search(angles="[90, nan]") + OK, "finite numbers"),
    (yaw_search(extra="speed = 1") + OK, "unknown keys"),
    (yaw_search(angles="[90, -270]") + OK, "repeats a turn"),
    (yaw_search(angles="[360]") + OK, "repeats a turn or has none"),
    (yaw_search() + OK, "would change the success check 'in_box[0]'"),  # OK's box holds top_center, which the turn moves
    (yaw_search() + '\n[[episode.success]]\nkind = "axis_within"\nfrom = "bottom_center"\nto = "top_center"\n'
     'axis = [1.0, 0.0, 0.0]\nmax_angle_deg = 10.0', "would change the success check"),
])
def test_bad_episode_tables_are_typed_errors(extra, says):
    with pytest.raises(KpamError) as exc:
        parse_task(EPISODE + extra, "t")
    assert exc.value.code is ErrorCode.INVALID_FIELD and says in exc.value.message


@pytest.mark.parametrize("term, kept", [
    ('kind = "axis_alignment"\nfrom = "bottom_center"\nto = "top_center"\ntarget_axis = [0.0, 0.0, -1.0]\ntolerance = 0.01', True),
    ('kind = "keypoint_l2"\nkeypoints = ["top_center"]\ntargets = [[0.1, 0.0, 0.1]]', True),
    ('kind = "half_space"\nkeypoints = ["top_center"]\nnormal = [0.0, 0.0, 1.0]\noffset = 0.2\ntolerance = 0.001', True),
    ('kind = "axis_alignment"\nfrom = "bottom_center"\nto = "top_center"\ntarget_axis = [1.0, 0.0, 0.0]\ntolerance = 0.01', False),
    ('kind = "half_space"\nkeypoints = ["top_center"]\nnormal = [1.0, 0.0, 0.0]\noffset = 0.2\ntolerance = 0.001', False),
    ('kind = "point_target"\nkeypoint = "top_center"\ntarget = [0.0, 0.0, 0.1]', False),
])
def test_a_yaw_search_is_refused_where_the_turn_would_change_a_constraint(term, kept):
    text = EPISODE.replace("[episode]", f'[[terms]]\nname = "q"\n{term}\n[episode]') + (
        yaw_search() + OK.replace("top_center", "bottom_center"))
    if kept:
        assert parse_task(text, "t").episode.yaw_search.angles == (pytest.approx(np.pi / 2),)
    else:
        with pytest.raises(KpamError) as exc:
            parse_task(text, "t")
        assert exc.value.code is ErrorCode.INVALID_FIELD and "would change the" in exc.value.message


def test_a_turned_shelf_place_keeps_its_constraints_and_turns_the_handle():
    spec = BoundTask(load_task("mug_on_shelf"), FRAMES)
    keypoints_W = mug_keypoints_W(4)
    T_action = PlannerCore().solve_kpam(KpamRequest("mug_on_shelf", keypoints_W, FRAMES)).T_action
    placed = {k: apply(T_action, p) for k, p in keypoints_W.items()}
    turns = spec.yaw_turns(T_action, keypoints_W)
    assert len(turns) == len(spec.episode.yaw_search.angles) == 7
    for T, angle in turns:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        moved = {k: apply(T, p) for k, p in keypoints_W.items()}
        np.testing.assert_allclose(moved["bottom_center"], placed["bottom_center"], atol=1e-12)  # the pivot stays
        axis_before, axis_after = (d["top_center"] - d["bottom_center"] for d in (placed, moved))
        assert axis_after[2] / np.linalg.norm(axis_after) == pytest.approx(axis_before[2] / np.linalg.norm(axis_before), abs=1e-12)  # as upright
        assert spec.failed_checks(moved) == spec.failed_checks(placed) == []
        before, after = (d["handle_center"] - d["bottom_center"] for d in (placed, moved))
        turned = np.arctan2(after[1], after[0]) - np.arctan2(before[1], before[0])
        assert np.angle(np.exp(1j * (turned - angle))) == pytest.approx(0.0, abs=1e-9)
