"""Instance points near the workcell's known fixtures (common.objects.fixtures.near_fixtures): the episode drops
them from the object's cloud, which the segmentation can merge with a shelf's side the object lies against."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from common.messages import FixtureKind
from common.objects.fixtures import near_fixtures
from common.scenes import tabletop_fixtures
from services.episodes.pick_place import FIXTURE_MARGIN, _Episode
from services.episodes.toolkit import EpisodeFailed

FIXTURES = tabletop_fixtures()  # the shelf's board: y in [-0.62, -0.22], x in [0.33, 0.57]; the rack's post at (0.5, 0.38)


def test_points_within_the_margin_of_a_fixtures_primitive_are_near_it_and_the_table_is_left_out():
    points_W = np.array([
        [0.40, -0.225, 0.05],  # 5 mm off the shelf's side, under the board
        [0.40, -0.20, 0.05],  # 2 cm off it
        [0.50, 0.38 + 0.012 + 0.008, 0.10],  # 8 mm off the rack's post (radius 12 mm)
        [0.50, 0.38 + 0.012 + 0.015, 0.10],  # 15 mm off it
        [0.65, 0.00, 0.001],  # on the table top
    ])
    np.testing.assert_array_equal(near_fixtures(points_W, FIXTURES, 0.01), [True, False, True, False, False])
    np.testing.assert_array_equal(near_fixtures(points_W, FIXTURES, 0.01, frozenset({FixtureKind.TABLE})),
                                  [False, False, False, False, True])


def test_the_episodes_instance_cloud_leaves_out_a_shelfs_side_it_merged():
    rng = np.random.default_rng(0)
    mug_W = rng.uniform([0.45, -0.20, 0.0], [0.55, -0.12, 0.07], (500, 3))  # clear of the shelf by 2 cm and more
    side_W = np.column_stack([rng.uniform(0.33, 0.43, 200), np.full(200, -0.22), rng.uniform(0.0, 0.07, 200)])
    replies = [SimpleNamespace(points_W=mug_W), SimpleNamespace(points_W=side_W)]
    kept = _Episode.instance_points(SimpleNamespace(fixtures=FIXTURES), replies)
    assert FIXTURE_MARGIN >= 0.005 and len(kept) == len(mug_W)
    np.testing.assert_array_equal(kept, mug_W)


def test_a_cloud_all_on_a_fixture_is_a_perception_failure():
    side_W = np.column_stack([np.linspace(0.33, 0.43, 50), np.full(50, -0.22), np.linspace(0.0, 0.07, 50)])
    with pytest.raises(EpisodeFailed) as exc:
        _Episode.instance_points(SimpleNamespace(fixtures=FIXTURES), [SimpleNamespace(points_W=side_W)])
    assert exc.value.category == "perception" and "50 points" in exc.value.reason
