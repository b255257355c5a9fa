"""The scorer's keypoint errors against the truth snapshot, and the failure they blame."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from common.messages import ObjectTruth, WorldTruth
from services.episodes.pick_place import PickPlaceResult, _blame
from services.episodes.scoring import Scorer


def _scorer(bottom_W) -> Scorer:
    truth = WorldTruth("w", 1.0, {"mug": ObjectTruth("mug", np.eye(4), {"bottom_center": np.array(bottom_W, float)})})
    scorer = Scorer(SimpleNamespace(truth=lambda world_id: truth), "w", None, "mug")
    scorer.snapshot()
    return scorer


def test_keypoint_errors_are_distances_to_the_snapshot_and_blame_perception_beyond_its_tolerance():
    errors = _scorer([0.5, 0.0, 0.03]).keypoint_errors({"bottom_center": np.array([0.5, 0.06, 0.03])})
    assert errors == {"bottom_center": pytest.approx(0.06)}
    assert _blame(PickPlaceResult(keypoint_errors=errors), "execution") == "perception"


def test_an_object_fallen_off_the_table_has_no_keypoint_errors_and_the_phase_is_blamed():
    scorer = _scorer([0.5, 0.0, -4000.0])  # no floor: it falls on for the rest of the episode
    errors = scorer.keypoint_errors({"bottom_center": np.array([0.5, 0.0, 0.03])})
    assert errors == {} and _blame(PickPlaceResult(keypoint_errors=errors), "execution") == "execution"
