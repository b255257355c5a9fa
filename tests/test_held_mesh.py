"""The held object's mesh as collision-aware carries see it (``_Episode.collision_scene``): carried in the gripper
frame as perceived, and swept about the pads' axis where it may turn in them (a lying mug's)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import trimesh

from common.geometry import apply, make_X, rot_axis_angle
from common.messages import TriangleMesh
from services.episodes.pick_place import HELD_SWING, SWING_STEPS, _Episode

X_WG_HELD = make_X(rot_axis_angle([1.0, 0.0, 0.0], np.pi), [0.5, 0.0, 0.2])  # pointing down
BOX = trimesh.creation.box([0.04, 0.04, 0.1])
BOX_W = TriangleMesh(apply(X_WG_HELD @ make_X(p=[0.0, 0.0, 0.06]), BOX.vertices), BOX.faces)  # hanging below the pads


def _episode(swing: float) -> _Episode:
    ep = _Episode(None, SimpleNamespace(episode=SimpleNamespace(category="mug")), "w", 0)
    ep.X_WG_held, ep.width_held, ep.held_swing = X_WG_HELD, 0.03, swing
    return ep


def test_a_held_mesh_is_carried_in_the_gripper_frame_as_perceived():
    held = _episode(0.0).collision_scene(held_W=BOX_W).held_G
    np.testing.assert_allclose(held.vertices, BOX.vertices + [0.0, 0.0, 0.06], atol=1e-12)
    np.testing.assert_array_equal(held.faces, BOX.faces)


def test_a_mesh_that_may_turn_in_the_pads_is_swept_either_way_about_their_axis():
    held = _episode(HELD_SWING).collision_scene(held_W=BOX_W).held_G
    n, copies = len(BOX.vertices), 2 * SWING_STEPS + 1
    assert len(held.vertices) == copies * n and len(held.faces) == copies * len(BOX.faces)
    at_rest = BOX.vertices + [0.0, 0.0, 0.06]
    for k, angle in enumerate(np.linspace(-HELD_SWING, HELD_SWING, copies)):
        np.testing.assert_allclose(held.vertices[k * n:(k + 1) * n], at_rest @ rot_axis_angle([0.0, 1.0, 0.0], angle).T,
                                   atol=1e-12)
        np.testing.assert_array_equal(held.faces[k * len(BOX.faces):(k + 1) * len(BOX.faces)], BOX.faces + k * n)
    assert np.ptp(held.vertices[:, 0]) > np.ptp(at_rest[:, 0]) + 2 * 0.11 * np.sin(HELD_SWING) - 0.01  # the far end swings



def swept(held: TriangleMesh) -> bool:
    """Whether a held mesh is SWING_STEPS copies either way of one mesh over HELD_SWING about G's y."""
    copies = 2 * SWING_STEPS + 1
    if len(held.vertices) % copies:
        return False
    first, last = np.split(held.vertices, copies)[::copies - 1]
    return bool(np.allclose(last, first @ rot_axis_angle([0.0, 1.0, 0.0], 2 * HELD_SWING).T, atol=1e-9))
