"""The place's choice of grasp (services.episodes.pick_place._placeable) against a scripted planner: with a task's
[episode.yaw_search], kPAM's T_action for every grasp first, then the turns in the task file's order;
grasps whose gripper would reach below the task's support_frame skipped; within a turn, those whose approach has
reach to spare first."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import make_X, rot_axis_angle
from common.messages import FixtureKind, FixtureSpec
from services.episodes.pick_place import (APPROACH_TRIES, LIFT_HEIGHTS, REACH_SPARE, _Episode, _free_pre_grasp,
                                         _placeable, _placeables)
from services.episodes.toolkit import EpisodeFailed
from common.tasks import load_task
from services.episodes.task import BoundTask
from tests.kpam.cases import FRAMES as KPAM_FRAMES

FRAMES = {**KPAM_FRAMES, "shelf_surface": make_X(p=[0.45, -0.42, 0.0])}  # the board at the table's height here
SHELF = BoundTask(load_task("mug_on_shelf"), FRAMES)
KEYPOINTS_W = {"bottom_center": np.array([0.5, 0.0, 0.04]), "top_center": np.array([0.6, 0.0, 0.04]),
               "handle_center": np.array([0.55, 0.0, 0.10])}
# two body grasps from above, the hand's x along the mug's axis (W's x) or turned 180 degrees about the vertical
GRASPS = SimpleNamespace(X_WG=np.array([make_X(rot_axis_angle([0, 0, 1], yaw) @ np.diag([1.0, -1.0, -1.0]), [0.55, 0.0, 0.05])
                                        for yaw in (0.0, np.pi)]), q=np.zeros((2, 7)), width_open=np.array([0.09, 0.07]),
                         width_narrow=np.array([0.09, 0.07]), settle_G=np.tile(np.eye(4), (2, 1, 1)))
GRASPS.X_WG_pre = GRASPS.X_WG + make_X(p=[0.0, 0.0, 0.1]) - np.eye(4)  # 10 cm above
SPARE_IK = 2  # IK calls of _reach_spared for a placeable found (its approach nearer to the base and farther)


class ScriptedPlanner:
    """Reaches an approach pose only where the hand's x points within 10 degrees of ``reach_yaw`` [rad]
    about W's z (None: nowhere) and the hand is at most ``reach_r`` [m] from W's z axis; every line has a path
    but those to the goal poses ``blocked``, and those to ``hits`` where checked against a collision scene (they
    run into a fixture). Records the approach yaws asked and the collision scenes of the lines."""

    def __init__(self, reach_yaw: float | None, blocked=(), reach_r: float = np.inf, hits=()):
        self.reach_yaw, self.asked, self.blocked, self.reach_r = reach_yaw, [], list(blocked), reach_r
        self.hits, self.scenes = list(hits), []

    def ik(self, X_WG, q_seed=None, seed=0):
        yaw = float(np.arctan2(X_WG[1, 0], X_WG[0, 0]))
        self.asked.append(yaw)
        if (self.reach_yaw is None or abs(np.angle(np.exp(1j * (yaw - self.reach_yaw)))) > np.radians(10.0)
                or np.linalg.norm(X_WG[:2, 3]) > self.reach_r):
            raise KpamError(ErrorCode.UNREACHABLE, "scripted")
        return SimpleNamespace(q=np.zeros(7))

    def plan(self, q, X_WG, kind, seed=0, collision=None):
        self.scenes.append(collision)
        if any(np.allclose(X_WG, X) for X in self.blocked):
            raise KpamError(ErrorCode.UNREACHABLE, "Cartesian path breaks at 50% of the way (scripted)")
        if collision is not None and any(np.allclose(X_WG, X) for X in self.hits):
            raise KpamError(ErrorCode.UNREACHABLE, "collides at 40% of the way: wsg_base_col <-> shelf_board (scripted)")
        return SimpleNamespace(path=np.zeros((2, 7)))


def _place(planner: ScriptedPlanner, spec=SHELF, T_action=np.eye(4)):
    return _placeable(SimpleNamespace(stack=planner, task=spec, seed=0), GRASPS, T_action, KEYPOINTS_W)


def test_a_grasp_that_reaches_at_kpams_yaw_is_taken_without_turning():
    planner = ScriptedPlanner(reach_yaw=np.pi)
    i, T, turn, _ = _place(planner)
    assert (i, turn) == (1, 0.0) and np.array_equal(T, np.eye(4))
    assert len(planner.asked) == 2 + SPARE_IK  # both grasps at kPAM's yaw, no turn tried


def test_where_no_grasp_reaches_at_kpams_yaw_the_first_turn_that_reaches_is_taken():
    planner = ScriptedPlanner(reach_yaw=np.radians(90.0))
    i, T, turn, _ = _place(planner)
    angles = list(SHELF.episode.yaw_search.angles)
    assert turn == pytest.approx(np.radians(90.0)) and i == 0
    assert len(planner.asked) == 2 * (1 + angles.index(turn)) + 1 + SPARE_IK  # kPAM's and the earlier turns first
    pivot = KEYPOINTS_W["bottom_center"]
    np.testing.assert_allclose(T[:3, :3], rot_axis_angle([0, 0, 1], turn), atol=1e-12)  # about the shelf's z
    np.testing.assert_allclose(T[:3, :3] @ pivot + T[:3, 3], pivot, atol=1e-12)  # through where kPAM puts the bottom


def test_no_reach_at_any_yaw_is_a_planning_failure_naming_the_yaws():
    with pytest.raises(EpisodeFailed) as exc:
        _place(ScriptedPlanner(reach_yaw=None))
    assert exc.value.category == "planning" and f"at {1 + len(SHELF.episode.yaw_search.angles)} yaws" in exc.value.reason


def test_a_task_without_a_yaw_search_tries_kpams_yaw_only():
    rack = BoundTask(load_task("mug_on_rack"), FRAMES)
    assert rack.episode.yaw_search is None
    planner = ScriptedPlanner(reach_yaw=np.radians(90.0))
    with pytest.raises(EpisodeFailed):
        _place(planner, spec=rack)
    assert len(planner.asked) == 2


def test_a_grasp_whose_gripper_would_reach_below_the_support_is_skipped():
    assert SHELF.episode.support_frame == "shelf_surface"
    low = SimpleNamespace(**{**vars(GRASPS), "X_WG": GRASPS.X_WG.copy()})
    low.X_WG[0, 2, 3] = 0.015  # [m] the pads' centre 1.5 cm above the board: the fingertips 0.3 cm below it
    planner = ScriptedPlanner(reach_yaw=0.0)  # only the low grasp's yaw reaches, untouched by the turns
    i, _, turn, _ = _placeable(SimpleNamespace(stack=planner, task=SHELF, seed=0), low, np.eye(4), KEYPOINTS_W)
    assert i == 1 and turn == pytest.approx(np.pi)  # the other grasp, turned to the reachable yaw
    assert len(planner.asked) == 2 + list(SHELF.episode.yaw_search.angles).index(turn) + SPARE_IK  # the low one: no IK
    both = SimpleNamespace(**{**vars(GRASPS), "X_WG": low.X_WG.copy()})
    both.X_WG[1, 2, 3] = 0.015
    with pytest.raises(EpisodeFailed) as exc:
        _placeable(SimpleNamespace(stack=planner, task=SHELF, seed=0), both, np.eye(4), KEYPOINTS_W)
    assert exc.value.category == "planning" and "-0.3 cm above the shelf_surface" in exc.value.reason
    rack = BoundTask(load_task("mug_on_rack"), FRAMES)
    assert rack.episode.support_frame == "" and rack.height_over_support(np.zeros((1, 3))) == float("inf")


def test_a_grasp_whose_lift_or_approach_line_breaks_is_skipped_before_any_place_ik():
    lift_0 = GRASPS.X_WG[0] + make_X(p=[0.0, 0.0, LIFT_HEIGHTS[-1]]) - np.eye(4)
    planner = ScriptedPlanner(reach_yaw=None, blocked=[lift_0])
    with pytest.raises(EpisodeFailed):
        _place(planner)
    assert len(planner.asked) == 1 + len(SHELF.episode.yaw_search.angles)  # grasp 1's approach poses only
    planner = ScriptedPlanner(reach_yaw=0.0, blocked=[lift_0, GRASPS.X_WG_pre[1]])
    with pytest.raises(EpisodeFailed) as exc:
        _place(planner)
    assert planner.asked == [] and exc.value.reason.endswith("(last: grasp approach: Cartesian path breaks at 50% "
                                                             "of the way (scripted))")


def test_a_grasp_whose_approach_has_reach_to_spare_is_taken_before_one_at_the_edge_of_reach():
    rack = BoundTask(load_task("mug_on_rack"), FRAMES)  # no yaw search
    near = SimpleNamespace(**{**vars(GRASPS), "X_WG": GRASPS.X_WG.copy(), "X_WG_pre": GRASPS.X_WG_pre.copy()})
    near.X_WG[1] = GRASPS.X_WG[0] @ make_X(p=[-0.03, 0.0, 0.0])  # the same hand 3 cm nearer to the base
    near.X_WG_pre[1] = near.X_WG[1] + make_X(p=[0.0, 0.0, 0.1]) - np.eye(4)
    r_far = np.linalg.norm(near.X_WG[0][:2, 3] + rack.approach_shift_W()[:2])  # [m] grasp 0's approach
    episode = SimpleNamespace(stack=ScriptedPlanner(reach_yaw=0.0, reach_r=r_far + REACH_SPARE / 2), task=rack, seed=0)
    assert _placeable(episode, near, np.eye(4), KEYPOINTS_W).chosen == 1  # grasp 0 reaches, with 2.5 mm to spare
    episode.stack = ScriptedPlanner(reach_yaw=0.0, reach_r=r_far + REACH_SPARE * 2)
    assert _placeable(episode, near, np.eye(4), KEYPOINTS_W).chosen == 0
    alone = SimpleNamespace(**{k: v[:1] for k, v in vars(near).items()})
    episode.stack = ScriptedPlanner(reach_yaw=0.0, reach_r=r_far + REACH_SPARE / 2)
    assert _placeable(episode, alone, np.eye(4), KEYPOINTS_W).chosen == 0  # without spare, still taken


class PreGraspEpisode(SimpleNamespace):
    """A collision-aware episode whose pre-grasp FREE paths exist only for the grasps in ``free`` (indices)."""

    def plan(self, X_WG, kind, what, collision=None, q_seed_goal=None):
        i = next(k for k, X in enumerate(GRASPS.X_WG_pre) if np.array_equal(X, X_WG))
        self.asked.append(i)
        if i not in self.free:
            raise EpisodeFailed("planning", f"{what}: unreachable: scripted for grasp {i}")
        return np.full((2, 7), float(i))

    def robot_scene(self, width, table=True):
        return None

    def collision_scene(self, obstacles_W, gripper_width):
        self.widths.append(gripper_width)
        return None


def _pre_grasp_episode(free):
    return PreGraspEpisode(stack=ScriptedPlanner(reach_yaw=0.0), task=SHELF, seed=0, free=free, asked=[], widths=[],
                           fixtures=[])


def test_a_placeable_grasp_without_a_free_pre_grasp_gives_way_to_the_next_placeable_one():
    ep = _pre_grasp_episode(free={1})
    (i, _, turn, _), path = _free_pre_grasp(ep, GRASPS, np.eye(4), KEYPOINTS_W, obstacles_W=[])
    # grasp 0 reaches at kPAM's yaw but its pre-grasp has no path; grasp 1 reaches once turned by 180 degrees
    assert (i, ep.asked) == (1, [0, 1]) and turn == pytest.approx(np.pi) and np.all(path == 1.0)
    assert ep.widths == [0.09, 0.07]  # each planned with the fingers as the pick opens them for it


def test_where_no_placeable_grasp_has_a_free_pre_grasp_the_last_pre_grasp_failure_is_the_episodes():
    ep = _pre_grasp_episode(free=set())
    with pytest.raises(EpisodeFailed) as exc:
        _free_pre_grasp(ep, GRASPS, np.eye(4), KEYPOINTS_W, obstacles_W=[])
    assert exc.value.category == "planning" and exc.value.reason == "pre-grasp: unreachable: scripted for grasp 1"
    assert ep.asked == [0, 1]  # each placeable grasp's pre-grasp planned once (the turns yield them again)


class ConfigurationPlanner(ScriptedPlanner):
    """Reaches every approach pose in the configuration it is seeded with; the place line (to a grasp pose: T_action
    is the identity) has a path only from an approach configuration whose first joint is positive (the others put,
    say, the wrist camera in the table); every other line has one."""

    def ik(self, X_WG, q_seed=None, seed=0):
        self.asked.append(np.array(q_seed))
        return SimpleNamespace(q=np.array(q_seed))

    def plan(self, q, X_WG, kind, seed=0, collision=None):
        if q[0] <= 0.0 and any(np.allclose(X_WG, X) for X in GRASPS.X_WG):
            raise KpamError(ErrorCode.UNREACHABLE, "the cartesian path collides (scripted)")
        return SimpleNamespace(path=np.tile(q, (2, 1)))


def _aware_episode(planner):
    return SimpleNamespace(stack=planner, task=BoundTask(load_task("mug_on_rack"), FRAMES), seed=3,
                           robot_scene=lambda width, table=True: None, fixtures=[])


def test_collision_aware_a_blocked_place_line_is_tried_again_from_other_arm_configurations():
    planner = ConfigurationPlanner(reach_yaw=0.0)
    placeable = _placeable(_aware_episode(planner), GRASPS, np.eye(4), KEYPOINTS_W, aware=True)
    assert placeable.chosen == 0 and planner.asked[0][0] == 0.0  # the grasp's own configuration first
    assert 1 < len(planner.asked) - SPARE_IK <= APPROACH_TRIES  # then random ones, until one's place line has a path
    np.testing.assert_array_equal(placeable.q_approach, planner.asked[-1])  # the transfer is seeded with it
    assert placeable.q_approach[0] > 0.0
    unaware = ConfigurationPlanner(reach_yaw=0.0)
    with pytest.raises(EpisodeFailed):  # without the fixtures, the grasp's own configuration only
        _placeable(_aware_episode(unaware), GRASPS, np.eye(4), KEYPOINTS_W)
    assert len(unaware.asked) == len(GRASPS.X_WG)


class ReachEverywhere(ScriptedPlanner):
    def ik(self, X_WG, q_seed=None, seed=0):
        self.asked.append(float(np.arctan2(X_WG[1, 0], X_WG[0, 0])))
        return SimpleNamespace(q=np.zeros(7))


def _turn_of(T_action: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(T_action[1, 0], T_action[0, 0])))


def test_with_a_predicate_the_first_turn_it_accepts_is_taken_asking_it_once_per_turn():
    asked = []

    def accept(T_action):
        asked.append(round(_turn_of(T_action)))
        return asked[-1] == 90

    ep = SimpleNamespace(stack=ReachEverywhere(reach_yaw=0.0), task=SHELF, seed=0)
    i, _, turn, _ = _placeable(ep, GRASPS, np.eye(4), KEYPOINTS_W, accept=accept)
    assert (i, turn) == (0, pytest.approx(np.radians(90.0))) and asked == [0, 45, -45, 90]


def test_where_the_predicate_accepts_no_turn_the_first_placeable_is_taken():
    asked = []
    ep = _pre_grasp_episode(free={1})
    ep.stack = ReachEverywhere(reach_yaw=0.0)
    (i, _, turn, _), path = _free_pre_grasp(ep, GRASPS, np.eye(4), KEYPOINTS_W, [],
                                            accept=lambda T: asked.append(_turn_of(T)) or False)
    assert (i, turn) == (1, 0.0) and np.all(path == 1.0)  # grasp 0 has no free pre-grasp
    assert len(asked) == 1 + len(SHELF.episode.yaw_search.angles)  # every turn asked, each once
    assert ep.asked == [0, 1]  # each grasp's pre-grasp planned once over all the turns


def test_aware_a_grasp_whose_approach_line_runs_into_a_fixture_is_skipped_the_table_aside():
    """The grasp approach the pick follows unplanned is checked against the fixtures (the table aside: the grasp
    keeps its fingers TABLE_MARGIN above it), with the fingers at the grasp's opening width; unaware, it is not."""
    fixtures = [FixtureSpec(FixtureKind.TABLE, "table", np.eye(4)),
                FixtureSpec(FixtureKind.SHELF, "shelf", FRAMES["shelf_surface"])]
    planner = ScriptedPlanner(reach_yaw=0.0, hits=[GRASPS.X_WG_pre[0]])  # grasp 0 reaches at kPAM's yaw
    episode = SimpleNamespace(stack=planner, task=SHELF, seed=0, fixtures=fixtures)
    # the grasp lines' scene is the episode's own (no table); the place lines' stands aside (None)
    episode.robot_scene = lambda width, table=True: None if table else _Episode.robot_scene(episode, width, table)
    assert _placeable(episode, GRASPS, np.eye(4), KEYPOINTS_W).chosen == 0
    planner.scenes.clear()
    first = next(_placeables(episode, GRASPS, np.eye(4), KEYPOINTS_W, aware=True))
    assert first.chosen == 1 and first.turn == pytest.approx(np.pi)  # the other grasp, turned to the reachable yaw
    grasp_line_scenes = [c for c in planner.scenes if c is not None]
    assert [[f.name for f in c.fixtures] for c in grasp_line_scenes[:3]] == [["shelf"]] * 3  # 0's approach; 1's both
    assert [c.gripper_width for c in grasp_line_scenes[:3]] == [0.09, 0.07, 0.07]
