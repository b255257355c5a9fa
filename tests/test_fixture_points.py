"""Points near the workcell's known fixtures (common.objects.fixtures.near_fixtures): the episode hides their depth
from perception, whose segmentation can merge a shelf's side or the bin's wall with an object against it."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from common.camera import depth_points_W
from common.messages import FixtureKind
from common.objects.fixtures import near_fixtures
from common.scenes import tabletop_fixtures
from services.episodes.pick_place import FIXTURE_MARGIN, _Episode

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


def test_an_instance_against_a_fixture_is_detected_again_without_the_fixtures_depth():
    """A wrist-camera frame looking down at the shelf and the table beside it. Where the instance's cloud is clear of
    the fixtures, the frame is sent once, as it is; where it reaches within FIXTURE_MARGIN of the shelf, it is sent
    again with no depth at the pixels within that margin, the frame's own elsewhere, the frame itself left as it was."""
    K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 32.0], [0.0, 0.0, 1.0]])
    X_WC = np.eye(4)
    X_WC[:3, :3] = np.column_stack([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # looking down
    X_WC[:3, 3] = [0.40, -0.10, 0.50]
    depth = np.full((64, 64), 0.45)  # the points 5 cm up, y from 0.19 down to -0.38 (under the shelf's board)
    frame = SimpleNamespace(rgb=np.zeros((64, 64, 3), np.uint8), depth=depth, K=K, X_WC=X_WC)
    points_W, pixels = depth_points_W(depth, K, X_WC)
    near = near_fixtures(points_W, FIXTURES, FIXTURE_MARGIN)
    assert 0 < near.sum() < len(near)  # the frame sees both
    for instance_W, sends in ((points_W[~near], 1), (points_W, 2)):
        sent = []
        stack = SimpleNamespace(detect=lambda req: sent.append(req) or SimpleNamespace(points_W=instance_W))
        _episode(stack).detect(frame)
        assert len(sent) == sends and sent[0].depth is depth
    hidden = sent[1].depth[tuple(pixels.T)] == 0.0
    np.testing.assert_array_equal(hidden, near)
    np.testing.assert_array_equal(sent[1].depth[tuple(pixels[~near].T)], 0.45)
    assert np.all(frame.depth == 0.45)


def _episode(stack):
    """An _Episode's detect as bound to ``stack`` and the workcell's fixtures, nothing else of it set."""
    ep = _Episode.__new__(_Episode)
    ep.category, ep.fixtures, ep.stack = "mug", FIXTURES, stack
    return ep
