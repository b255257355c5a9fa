"""The regrasp's trigger (services.episodes.pick_place._lies): a mug whose detected axis is more than 45 degrees
from vertical lies; an object without a bottom-to-top axis never does. The stand-up's retries, the turns before it and
the task planned on the mug as it lies where none has a plan, scripted."""

from __future__ import annotations

import numpy as np
import pytest

from common.geometry import make_X, rot_axis_angle
from common.objects.registry import get_category
from common.tasks import load_task
from services.episodes.pick_place import REGRASP_TASK, _lies


@pytest.mark.parametrize("tilt_deg, lies", [(0.0, False), (30.0, False), (44.0, False), (46.0, True), (90.0, True), (180.0, True)])
def test_a_mug_lies_when_its_detected_axis_is_over_45_degrees_from_vertical(tilt_deg, lies):
    tilt = np.radians(tilt_deg)
    bottom = np.array([0.5, 0.1, 0.05])
    keypoints_W = {"bottom_center": bottom, "top_center": bottom + 0.1 * np.array([np.sin(tilt), 0.0, np.cos(tilt)]),
                   "handle_center": bottom + [0.0, 0.06, 0.05]}
    assert _lies(keypoints_W) is lies


def test_a_shoe_never_lies_and_the_regrasp_task_stands_a_mug_upright_on_the_table():
    shoe = get_category("shoe").keypoint_names
    assert not _lies({name: np.array([0.0, 0.0, -0.1 * i]) for i, name in enumerate(shoe)})
    task = load_task(REGRASP_TASK)
    assert task.episode.category == "mug" and task.episode.place_contacts == ("table_top",)
    [upright] = [t for t in task.kpam.terms if t.name == "upright"]
    assert (upright.keypoint_from, upright.keypoint_to, upright.frame) == ("bottom_center", "top_center", "table_surface")
    np.testing.assert_array_equal(upright.axis_F, [0.0, 0.0, 1.0])
    assert {c.name for c in task.episode.success} == {"on_spot", "upright"}


LYING_W = {"bottom_center": np.array([0.5, 0.0, 0.04]), "top_center": np.array([0.6, 0.0, 0.04]),
           "handle_center": np.array([0.55, 0.0, 0.1])}
LYING_TURNED_W = {k: v + [0.0, 0.05, 0.0] for k, v in LYING_W.items()}  # as a turn leaves it: moved, the same heading
STANDING_W = {"bottom_center": np.array([0.5, 0.0, 0.0]), "top_center": np.array([0.5, 0.0, 0.1]),
              "handle_center": np.array([0.55, 0.0, 0.05])}


@pytest.fixture
def stand_ups(monkeypatch):
    """``_stand_up`` with its one stand-up, the recovery and the new look scripted: returns the script (each entry
    what a stand-up does: the keypoints it leaves, or an EpisodeFailed it raises) and the calls made."""
    from services.episodes import pick_place

    script, calls = [], []

    def once(ep, options, scorer, result, clock, keypoints_W, points_W, attempt):
        calls.append("stand up")
        outcome = script.pop(0)
        if isinstance(outcome, Exception):
            raise outcome
        return outcome, points_W

    monkeypatch.setattr(pick_place, "_stand_up_once", once)
    monkeypatch.setattr(pick_place, "_recover", lambda ep: calls.append("recover"))
    monkeypatch.setattr(pick_place, "_look_again", lambda *a: (calls.append("look"), (LYING_W, np.zeros((1, 3))))[1])
    return script, calls


def _run_stand_up():
    from services.episodes.pick_place import _stand_up

    return _stand_up(None, None, None, None, None, LYING_W, np.zeros((1, 3)), 0)


def test_a_stand_up_that_fell_back_over_or_held_nothing_is_tried_once_more(stand_ups):
    from services.episodes.toolkit import EpisodeFailed

    script, calls = stand_ups
    script += [LYING_W, STANDING_W]  # fell back over, then stood
    assert _run_stand_up()[0] is STANDING_W and calls == ["stand up", "stand up"]
    calls.clear()
    script += [EpisodeFailed("grasp", "the gripper closed on nothing"), STANDING_W]
    assert _run_stand_up()[0] is STANDING_W and calls == ["stand up", "recover", "look", "stand up"]


def test_a_stand_up_is_not_retried_past_its_tries_or_after_a_planning_failure(stand_ups):
    from services.episodes.pick_place import STAND_UP_TRIES
    from services.episodes.toolkit import EpisodeFailed

    script, calls = stand_ups
    script += [LYING_W] * STAND_UP_TRIES
    with pytest.raises(EpisodeFailed, match=f"still lies after it was stood up {STAND_UP_TRIES} times"):
        _run_stand_up()
    script.clear()
    calls.clear()
    script += [EpisodeFailed("planning", "no grasp"), STANDING_W]
    with pytest.raises(EpisodeFailed, match="no grasp"):
        _run_stand_up()
    assert calls == ["stand up"]  # nothing was touched: a new look would plan on the same


@pytest.fixture
def turns(monkeypatch):
    """``_turn`` with the plans, their execution and the looks scripted: returns the script of the stand-up plans
    after each turn (a plan, or an EpisodeFailed it raises), the looks after each turn, and the calls made (the
    turn's predicate with each, as the turn's plan was asked)."""
    from services.episodes import pick_place

    plans, looks, calls = [], [], []

    def sub_plan(ep, name, options, scorer, result, clock, keypoints_W, points_W, why="", accept=None):
        if name == pick_place.TURN_TASK:
            calls.append(("plan turn", accept))
            return "turn"
        calls.append("plan stand-up")
        outcome = plans.pop(0)
        if isinstance(outcome, Exception):
            raise outcome
        return outcome

    monkeypatch.setattr(pick_place, "_sub_plan", sub_plan)
    monkeypatch.setattr(pick_place, "_sub_execute", lambda ep, name, plan, result, clock: calls.append(f"do {plan}"))
    monkeypatch.setattr(pick_place, "_look_again", lambda *a: (calls.append("look"), (looks.pop(0), np.zeros((1, 3))))[1])
    return plans, looks, calls


def _run_turn():
    from services.episodes.pick_place import PickPlaceResult, _turn

    result = PickPlaceResult()
    return _turn(None, None, None, result, None, LYING_W, np.zeros((1, 3)), "no grasp", 0), result


def test_a_turn_whose_stand_up_plans_is_the_only_one_and_a_mug_it_tipped_upright_needs_no_stand_up(turns):
    plans, looks, calls = turns
    plans.append("stand-up")
    looks.append(LYING_W)
    (plan, keypoints_W, _), result = _run_turn()
    assert (plan, keypoints_W, result.turned) == ("stand-up", LYING_W, 1)
    assert [c if isinstance(c, str) else c[0] for c in calls] == ["plan turn", "do turn", "look", "plan stand-up"]
    calls.clear()
    looks.append(STANDING_W)
    (plan, keypoints_W, _), _ = _run_turn()
    assert plan is None and keypoints_W is STANDING_W and "plan stand-up" not in calls


def test_where_the_stand_up_after_a_turn_has_no_plan_it_is_turned_once_more_heading_elsewhere(turns):
    from services.episodes.pick_place import TURN_APART, TURN_TRIES, StandUpUnplanned
    from services.episodes.toolkit import EpisodeFailed

    plans, looks, calls = turns
    plans += [EpisodeFailed("planning", "no grasp after the turn")] * TURN_TRIES
    looks += [LYING_W] * (TURN_TRIES - 1) + [LYING_TURNED_W]  # each turn leaves it heading along W's +x
    with pytest.raises(StandUpUnplanned, match="no grasp after the turn") as err:
        _run_turn()
    assert err.value.keypoints_W is LYING_TURNED_W  # where the last look saw it
    assert [c if isinstance(c, str) else c[0] for c in calls] == ["plan turn", "do turn", "look", "plan stand-up"] * TURN_TRIES
    second, asked = calls[4][1], len(calls)  # the second turn's predicate
    assert not second(make_X(rot_axis_angle([0.0, 0.0, 1.0], 0.9 * TURN_APART))) and len(calls) == asked  # unplanned
    plans.append("stand-up")
    assert second(make_X(rot_axis_angle([0.0, 0.0, 1.0], 1.1 * TURN_APART))) and calls[asked:] == ["plan stand-up"]


@pytest.fixture
def attempt(monkeypatch):
    """``_attempt`` on a lying mug whose stand-up has no plan (its last look: LYING_TURNED_W), with the task's plan
    scripted (a plan, or an EpisodeFailed it raises): returns the script and the keypoints each plan was asked on."""
    from types import SimpleNamespace

    from services.episodes import pick_place
    from services.episodes.pick_place import EpisodeOptions, PickPlaceResult, StandUpUnplanned

    plans, asked = [], []

    def stand_up(*a):
        raise StandUpUnplanned("turn (mug_turned_on_table): no grasp", LYING_TURNED_W, np.zeros((2, 3)))

    def plan(ep, options, scorer, result, clock, keypoints_W, points_W):
        asked.append(keypoints_W)
        outcome = plans.pop(0)
        if isinstance(outcome, Exception):
            raise outcome
        return outcome

    monkeypatch.setattr(pick_place, "_perceive", lambda *a: (LYING_W, np.zeros((1, 3))))
    monkeypatch.setattr(pick_place, "_stand_up", stand_up)
    monkeypatch.setattr(pick_place, "_plan", plan)
    monkeypatch.setattr(pick_place, "_execute", lambda ep, plan, result, clock: np.eye(4))
    monkeypatch.setattr(pick_place, "believe_placed", lambda *a: "believed")
    ep = SimpleNamespace(category="mug", X_WG_held=np.eye(4))
    clock = SimpleNamespace(lap=lambda what: None)
    result = PickPlaceResult()

    def run():
        return pick_place._attempt(ep, EpisodeOptions(regrasp=True), None, result, clock, 0)

    return plans, asked, run, result



def test_where_no_stand_up_has_a_plan_the_task_is_planned_on_the_mug_as_it_lies_at_the_last_look(attempt):
    from services.episodes.toolkit import EpisodeFailed

    plans, asked, run, result = attempt
    plans.append("hang it lying")
    assert run() == "believed" and asked == [LYING_TURNED_W] and result.as_it_lies
    plans.append(EpisodeFailed("planning", "no grasp reaches the peg"))
    with pytest.raises(EpisodeFailed, match="turn .*: no grasp; the task as it lies: no grasp reaches the peg") as err:
        run()
    assert err.value.category == "planning"


def test_only_a_planning_failure_of_the_stand_up_leaves_the_mug_to_be_planned_as_it_lies(attempt, monkeypatch):
    from services.episodes import pick_place
    from services.episodes.pick_place import StandUpUnplanned
    from services.episodes.toolkit import EpisodeFailed

    def dropped(*a):
        raise EpisodeFailed("execution", "dropped")

    plans, asked, run, result = attempt
    monkeypatch.setattr(pick_place, "_stand_up", dropped)
    with pytest.raises(EpisodeFailed, match="^dropped$"):
        run()
    assert asked == [] and not result.as_it_lies

    slipped = EpisodeFailed("grasp", "the mug slipped on the lift")
    assert StandUpUnplanned.of(slipped, LYING_W, np.zeros((1, 3))) is slipped
    unplanned = StandUpUnplanned.of(EpisodeFailed("planning", "no grasp"), LYING_W, np.zeros((1, 3)))
    assert isinstance(unplanned, StandUpUnplanned) and unplanned.keypoints_W is LYING_W and unplanned.reason == "no grasp"


def test_a_grasp_whose_lines_a_fixture_blocks_opens_as_narrow_as_its_fingers_still_miss_the_cloud(monkeypatch):
    """Collision-aware: blocked at its opening width and free at its narrowest, the grasp opens narrow from then on;
    blocked at both, or without collision checks, it keeps its width and the reason."""
    from types import SimpleNamespace

    from services.episodes import pick_place

    free_below = [0.03]  # [m] the lines are free at openings under this
    monkeypatch.setattr(pick_place, "_lines_blocked",
                        lambda ep, grasps, i, width, aware: "" if width < free_below[0] else f"blocked at {width:.3f}")

    def grasps():
        return SimpleNamespace(width_open=np.array([0.04, 0.04]), width_narrow=np.array([0.022, 0.04]))

    g = grasps()
    assert pick_place._grasp_lines_blocked(None, g, 0, aware=True) == "" and g.width_open.tolist() == [0.022, 0.04]
    assert pick_place._grasp_lines_blocked(None, g, 1, aware=True) == "blocked at 0.040"  # no narrower opening
    g = grasps()
    assert pick_place._grasp_lines_blocked(None, g, 0, aware=False) == "blocked at 0.040" and g.width_open[0] == 0.04
    free_below[0] = 0.02
    assert pick_place._grasp_lines_blocked(None, g, 0, aware=True) == "blocked at 0.040" and g.width_open[0] == 0.04
