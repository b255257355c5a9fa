"""Task specs: the three task files load, frames resolve, and every malformed spec is INVALID_FIELD naming its field."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import make_X, rot_axis_angle
from common.tasks import load_task, parse_task
from common.tasks.kpam_spec import TermKind
from services.planner.kpam.build import build_terms
from services.planner.kpam.terms import HalfSpace, PointTarget
from tests.kpam.cases import FRAMES, mug_keypoints_W

SPEC = """
name = "t"
keypoints = ["a", "b"]

[[terms]]
name = "a_on_target"
kind = "point_target"
keypoint = "a"
frame = "site"
target = [0.0, 0.0, 0.1]

[[terms]]
name = "above"
kind = "half_space"
keypoints = ["a", "b"]
frame = "site"
normal = [0.0, 0.0, -2.0]
offset = 0.0
"""
KEYPOINTS = {"a": np.zeros(3), "b": np.ones(3)}


def test_the_task_files_load():
    assert [k for k in load_task("mug_on_shelf").kpam.keypoints] == ["bottom_center", "top_center", "handle_center"]
    assert [t.kind for t in load_task("mug_on_rack").kpam.terms] == [TermKind.POINT_TARGET, TermKind.KEYPOINT_L2]
    shoe = load_task("shoe_on_rack").kpam
    assert [t.kind for t in shoe.terms] == [TermKind.KEYPOINT_L2, TermKind.POINT_TO_PLANE, TermKind.HALF_SPACE]
    assert shoe.keypoints[0] == "toe" and shoe.keypoints[2] == "heel_bottom"
    build_terms(load_task("mug_on_shelf").kpam, mug_keypoints_W(0), {}, FRAMES)


def test_targets_are_expressed_in_their_frame():
    X_WF = make_X(rot_axis_angle([1, 0, 0], np.pi), [1.0, 2.0, 3.0])  # upside down at (1, 2, 3)
    terms, p_W = build_terms(parse_task(SPEC).kpam, KEYPOINTS, {}, {"site": X_WF})
    point, half = terms
    assert isinstance(point, PointTarget) and np.allclose(point.target_W, [1.0, 2.0, 2.9])
    # -z_F <= 0 is z_W <= 3 in W: normal +z_W, offset 3, the normal normalised
    assert isinstance(half, HalfSpace) and np.allclose(half.normal_W, [0, 0, 1]) and half.offset == pytest.approx(3.0)
    assert np.array_equal(p_W, [KEYPOINTS["a"], KEYPOINTS["b"]])


def _error(text=None, build=None, task=None):
    with pytest.raises(KpamError) as err:
        if task is not None:
            load_task(task)
        else:
            spec = parse_task(text).kpam
            build_terms(spec, *(build or (KEYPOINTS, {}, {"site": np.eye(4)})))
    assert err.value.code is ErrorCode.INVALID_FIELD
    return err.value.message


@pytest.mark.parametrize("edit, where, why", [
    (('kind = "point_target"', 'kind = "teleport"'), "spec.terms[0].kind", "unknown kind 'teleport'"),
    (('keypoint = "a"', 'keypoint = "z"'), "spec.terms[0]", "unknown keypoints ['z']"),
    (("normal = [0.0, 0.0, -2.0]", "normal = [0.0, 0.0, 0.0]"), "spec.terms[1].normal", "zero-length"),
    (("target = [0.0, 0.0, 0.1]", "target = [0.0, 0.1]"), "spec.terms[0].target", "shape (3,)"),
    (("target = [0.0, 0.0, 0.1]", ""), "spec.terms[0].target", "missing"),
    (("offset = 0.0", "ofset = 0.0"), "spec.terms[1]", "unknown keys ['ofset']"),
    (('name = "above"', 'name = "a_on_target"'), "spec.terms[1].name", "repeats"),
    (("[[terms]]", "[terms"), "spec", "not valid TOML"),
])
def test_malformed_spec_names_the_field(edit, where, why):
    message = _error(SPEC.replace(*edit, 1))
    assert message.startswith(where) and why in message


def test_zero_length_axis_is_refused():
    spec = SPEC + '\n[[terms]]\nname = "up"\nkind = "axis_alignment"\nfrom = "a"\nto = "b"\ntarget_axis = [0, 0, 0]\n'
    assert "spec.terms[2].target_axis" in _error(spec) and "zero-length" in _error(spec)
    same = spec.replace('to = "b"', 'to = "a"').replace("[0, 0, 0]", "[0, 0, 1]")
    assert "spec.terms[2].to" in _error(same)
    coincide = spec.replace("[0, 0, 0]", "[0, 0, 1]")
    assert "coincide" in _error(coincide, build=({"a": np.zeros(3), "b": np.zeros(3)}, {}, {"site": np.eye(4)}))


def test_missing_frame_and_keypoint_are_refused():
    assert "frame 'site' missing" in _error(SPEC, build=(KEYPOINTS, {}, {}))
    assert "needs keypoints ['b']" in _error(SPEC, build=({"a": np.zeros(3)}, {}, {"site": np.eye(4)}))


def test_contradictory_point_targets_are_refused():
    twice = SPEC + '\n[[terms]]\nname = "a_elsewhere"\nkind = "point_target"\nkeypoint = "a"\ntarget = [0.0, 0.0, 0.5]\n'
    message = _error(twice)
    assert message.startswith("spec.terms[2].target") and "contradicts spec.terms[0]" in message


def test_unknown_task_lists_the_known_ones():
    assert "mug_on_shelf" in _error(task="mug_on_the_moon")
