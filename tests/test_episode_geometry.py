"""Episodes with collision-aware planning (kPAM-SC, thesis ch. 4): the overview, the pre-grasp and the transfer are
FREE paths around the fixtures, the object and, once held, its completed mesh; a lying mug stood up first (regrasp)."""

from __future__ import annotations

import pytest

from common.messages import PathKind
from common.scenes import draw_scene_sample
from services.episodes.pick_place import HELD_SWING, EpisodeOptions, run_pick_place
from services.stacks import local_stack

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def stack():
    return local_stack()[0]


class Spy:
    """The stack, recording every plan request's kind and collision scene."""

    def __init__(self, stack):
        self.stack, self.plans = stack, []

    def plan(self, q_start, X_WG_goal, kind=PathKind.JOINT, seed=0, collision=None, q_seed_goal=None):
        self.plans.append((kind, collision))
        return self.stack.plan(q_start, X_WG_goal, kind, seed, collision, q_seed_goal)

    def __getattr__(self, name):
        return getattr(self.stack, name)


@pytest.mark.parametrize("task, seed", [("mug_in_container", 1), ("mug_on_rack", 1)])
def test_a_kpam_sc_episode_places_a_val_mug_with_free_paths_and_its_completed_mesh(stack, task, seed):
    spy = Spy(stack)
    result = run_pick_place(spy, task, draw_scene_sample("mug", "val", seed), seed, EpisodeOptions(geometry="completed"))
    assert result.success, result.reason
    assert result.geometry == "completed" and result.completion_latency_s > 0
    free = [scene for kind, scene in spy.plans if kind is PathKind.FREE]
    assert len(free) == 3  # the overview around the fixtures, the pre-grasp around the object's mesh, the transfer carrying it
    overview, pre_grasp, transfer = free
    assert not overview.obstacles_W and overview.held_G is None
    assert len(pre_grasp.obstacles_W) == 1 and pre_grasp.held_G is None
    assert transfer.held_G is not None and not transfer.obstacles_W


def test_a_lying_val_mug_is_stood_up_on_the_table_looked_at_again_and_hung_on_the_rack(stack):
    from services.evaluate import trial_seed

    seed = trial_seed(1, 17)  # trial 17 of `kpam eval mug_on_rack --start lying --split val --seed 1`
    scene = draw_scene_sample("mug", "val", seed, lying=True)
    spy = Spy(stack)
    result = run_pick_place(spy, "mug_on_rack", scene, seed, EpisodeOptions(geometry="completed", regrasp=True))
    assert result.success, result.reason
    assert result.lying and result.regrasped == 1
    stand_up, hang = [c for kind, c in spy.plans if kind is PathKind.FREE and c.held_G is not None]
    assert (stand_up.held_swing, hang.held_swing) == (HELD_SWING, 0.0)  # carried lying, it may turn in the pads
    places = [m for m in result.claimed_moves if m["what"] == "place"]
    assert places[0]["place_contacts"] == ["table_top"]  # stood up on the table (the rack's own place is a search)
    assert not result.collisions  # setting it down on the table is the stand-up's place, not a collision
    assert [m["what"] for m in result.claimed_moves].count("pre-grasp") == 2


def test_a_lying_mug_no_grasp_can_stand_up_is_turned_first_then_stood_up_and_hung_on_the_rack(stack):
    from services.evaluate import trial_seed

    seed = trial_seed(11, 35)  # trial 35 of `kpam eval mug_on_rack --start lying --split val --seed 11`: no rim grasp stands it up as it lies
    scene = draw_scene_sample("mug", "val", seed, lying=True)
    result = run_pick_place(stack, "mug_on_rack", scene, seed, EpisodeOptions(geometry="completed", regrasp=True))
    assert result.success, result.reason
    assert result.turned == 1 and result.regrasped == 1
    places = [m["place_contacts"] for m in result.claimed_moves if m["what"] == "place"]
    assert places[:2] == [["table_top"], ["table_top"]]  # turned lying on the table, then stood up on it
    assert [m["what"] for m in result.claimed_moves].count("pre-grasp") == 3
    assert not result.collisions

