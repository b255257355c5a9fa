"""The pick's own judgement of a held object (services.episodes.pick_place._pick) against a scripted
controller: the wrist must feel the object's weight after the lift and the pads must be apart; the object is
then carried as the grasp says it hangs."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from common.geometry import make_X, rot_axis_angle
from services.episodes.pick_place import HELD_LOAD_MIN, HELD_WIDTH_MIN, _pick
from services.episodes.toolkit import EpisodeFailed

R_WG = rot_axis_angle([1, 0, 0], np.pi)  # the gripper pointing down: G's z is -z_W
GRIPPER_WEIGHT = 10.6  # [N] what the wrist reads of the gripper alone


def state(weight: float, width: float) -> SimpleNamespace:
    """A robot state whose wrist reads ``weight`` [N] along +z_W (in S, aligned with G) and whose pads are ``width`` apart."""
    return SimpleNamespace(X_WG=make_X(R_WG, [0.5, 0.0, 0.1]), wrench_S=np.r_[R_WG.T @ [0.0, 0.0, weight], np.zeros(3)],
                           gripper_width=width, q_cmd=np.zeros(7))


class ScriptedEpisode:
    def __init__(self, lifted):
        self.world_id, self.q, self.X_WG_held = "w", np.zeros(7), np.eye(4)
        self.lifted = lifted
        self.stack = SimpleNamespace(gripper=lambda world_id, width, force=40.0: SimpleNamespace(stalled=True, state=lifted))

    def move(self, X_WG, kind, what, category, speed=1.0, collision=None, q_seed_goal=None, claim=False):
        return SimpleNamespace(state=self.lifted if what == "lift" else state(GRIPPER_WEIGHT, 0.05))

    def plan(self, X_WG, kind, what, collision=None, q_seed_goal=None):
        return what  # the path stands for its move

    def follow(self, path, what, category, speed=1.0, claim=False):
        return self.move(None, None, what, category, speed)


GRASPS = SimpleNamespace(X_WG=[make_X(R_WG, [0.5, 0.0, 0.1])], X_WG_pre=[make_X(R_WG, [0.5, 0.0, 0.2])], width_open=[0.05],
                        settle_G=[np.eye(4)])


def test_a_lifted_mug_is_held():
    _pick(ScriptedEpisode(state(GRIPPER_WEIGHT + 1.5, 0.004)), GRASPS, 0, None)  # a 0.15 kg mug pinched by its 4 mm rim


def test_the_object_is_carried_as_the_grasp_says_it_hangs():
    """A pitched shoe grasp turns the shoe 20 deg in the pads: the gripper that holds it where it was perceived is
    the measured one, less that turn (the place pose, the carried mesh and the belief all start from it)."""
    ep = ScriptedEpisode(state(GRIPPER_WEIGHT + 3.0, 0.02))
    settle_G = make_X(rot_axis_angle([1.0, 0.0, 0.0], np.radians(20.0)))
    _pick(ep, SimpleNamespace(**{**vars(GRASPS), "settle_G": [settle_G]}), 0, None)
    p_O = np.array([0.0, 0.1, 0.05, 1.0])  # [m] a point of the object, in G at the close
    assert np.allclose(ep.X_WG_held @ settle_G @ p_O, ep.lifted.X_WG @ p_O)  # as closed, before the lift
    assert not np.allclose(ep.X_WG_held, ep.lifted.X_WG)


@pytest.mark.parametrize("lifted, says", [
    (state(GRIPPER_WEIGHT + HELD_LOAD_MIN / 2, 0.004), "the wrist feels 0.25 N"),  # it stayed on the table
    (state(GRIPPER_WEIGHT + 2.0, HELD_WIDTH_MIN / 2), "the pads are 1 mm apart"),  # closed past it: caught on a finger
])
def test_an_object_left_behind_or_caught_is_not_held(lifted, says):
    with pytest.raises(EpisodeFailed) as exc:
        _pick(ScriptedEpisode(lifted), GRASPS, 0, None)
    assert exc.value.category == "grasp" and says in exc.value.reason
