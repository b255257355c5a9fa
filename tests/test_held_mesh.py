"""The held object as collision-aware carries see it: the episode's mesh in the gripper frame as perceived, and
the planner's check of a mesh that may turn in the pads (``CollisionScene.held_swing``) at turns either way about
their axis."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from common.errors import ErrorCode, KpamError
from common.geometry import apply, make_X
from common.messages import CollisionScene, TriangleMesh
from common.robot.model import Q_HOME
from common.scenes import tabletop_fixtures
from services.episodes.pick_place import HELD_SWING, _Episode
from services.planner.collision import HELD, MESH_PADDING, PADDING, CollisionWorld
from services.planner.core import PlannerCore

R_DOWN = np.diag([1.0, -1.0, -1.0])  # G's approach (+z) straight down
BOX = trimesh.creation.box([0.08, 0.04, 0.1])  # 8 cm across the pads' axis (G's y is the opening axis)
HANG_G = make_X(p=[0.0, 0.0, 0.06])  # its centre 6 cm below the pads: its bottom 11 cm


def test_the_episode_carries_the_mesh_in_the_gripper_frame_as_perceived_with_its_swing():
    ep = _Episode(None, SimpleNamespace(episode=SimpleNamespace(category="mug")), "w", 0)
    ep.X_WG_held, ep.width_held, ep.held_swing = make_X(R_DOWN, [0.5, 0.0, 0.2]), 0.03, HELD_SWING
    scene = ep.collision_scene(held_W=TriangleMesh(apply(ep.X_WG_held @ HANG_G, BOX.vertices), BOX.faces))
    np.testing.assert_allclose(scene.held_G.vertices, apply(HANG_G, BOX.vertices), atol=1e-12)
    assert (scene.held_swing, scene.gripper_width) == (HELD_SWING, 0.03)


def _held_above_table(clearance: float) -> tuple[np.ndarray, TriangleMesh]:
    """A configuration with the box hanging ``clearance`` [m] above the table top (z = 0), and the box in G."""
    q = PlannerCore().ik.solve(make_X(R_DOWN, [0.55, 0.0, 0.11 + clearance]), Q_HOME).q
    return q, TriangleMesh(apply(HANG_G, BOX.vertices), BOX.faces)


def test_a_held_mesh_that_may_swing_is_checked_at_its_turns_and_not_unpadded():
    # the box's bottom corners dip 4 cm x sin(10 deg) - 11 cm x (1 - cos(10 deg)) = 5.3 mm at a 10 deg turn
    q, held_G = _held_above_table(PADDING + MESH_PADDING + 0.003)
    assert CollisionWorld(CollisionScene(tabletop_fixtures(), held_G=held_G, gripper_width=0.04)).contact(q) is None
    swinging = CollisionWorld(CollisionScene(tabletop_fixtures(), held_G=held_G, gripper_width=0.04, held_swing=HELD_SWING))
    assert str(swinging.contact(q)) == f"{HELD} <-> table_top"
    assert swinging.unpadded().contact(q) is None  # the swing is the hold's uncertainty, as the padding is


def test_a_swing_beyond_its_limit_is_refused():
    with pytest.raises(KpamError) as exc:
        CollisionScene(tabletop_fixtures(), held_swing=1.0)
    assert exc.value.code is ErrorCode.OUT_OF_LIMITS and "CollisionScene.held_swing" in exc.value.message
