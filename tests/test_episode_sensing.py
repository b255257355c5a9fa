"""The pick-and-place episode decides from its own sensing: ground truth is read by the scorer alone, a
held grasp is judged by the wrist and the gripper, and the success detector's look agrees with the
depth where the object is and not where it is not."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from common.camera import depth_points_W
from common.messages import ControlMode, ResetRequest, SegmentationRequest, StepRequest
from common.robot.model import Q_HOME
from common.scenes import draw_scene_sample, scene_spec
from services.episodes import scoring
from services.episodes.belief import MIN_CONFIRMED, MIN_COUNTED, depth_agreement
from services.episodes.client import Stack
from services.episodes.pick_place import EpisodeOptions, run_pick_place
from services.simulator.core import SimulatorCore
from services.stacks import local_stack

SEED = 1911245476  # a rack trial (the demo's seed of an earlier session) that is placed


class TruthAudit(Stack):
    """A Stack that records which module asked for each truth read."""

    def __init__(self, stack: Stack):
        super().__init__(stack.bus)
        self.readers: list[str] = []

    def truth(self, world_id):
        self.readers.append(inspect.getmodule(inspect.stack()[1].frame).__name__)
        return super().truth(world_id)

    def segmentation(self, world_id, camera, width=320, height=240):
        raise AssertionError("an episode asked for the ground-truth segmentation")


@pytest.mark.slow
@pytest.mark.parametrize("options", [EpisodeOptions(), EpisodeOptions(keypoints="given", keypoint_offsets_W=({},))],
                         ids=["perception", "given keypoints"])
def test_only_the_scorer_reads_ground_truth(options):
    audit = TruthAudit(local_stack()[0])
    result = run_pick_place(audit, "mug_on_rack", draw_scene_sample("mug", "test", SEED), SEED, options)
    assert result.success and result.believed_success, result.reason + " | " + result.belief
    assert audit.readers and set(audit.readers) == {scoring.__name__}
    assert len(audit.readers) == 2  # the snapshot before perception and the final score


def _settled_view(seed: int):
    """A settled tabletop mug seen by the scene's external camera (the whole table in view): the frame and the
    mug's cloud (from the truth mask: a test label)."""
    core = SimulatorCore()
    core.reset(ResetRequest("w", scene_spec(draw_scene_sample("mug", "test", seed)), seed))
    core.step("w", StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=250))
    from common.messages import RenderRequest

    frame = core.render("w", RenderRequest("external", 320, 240))
    ids = core.segmentation("w", SegmentationRequest("external", 320, 240)).ids
    core.close()
    points_W, _ = depth_points_W(np.where(ids == 1, frame.depth, 0.0), frame.K, frame.X_WC)
    return frame, points_W


@pytest.mark.parametrize("seed", [3, 4])
def test_the_look_confirms_an_object_where_it_is_and_not_where_it_is_not(seed):
    frame, points_W = _settled_view(seed)
    here, counted = depth_agreement(points_W, frame.depth, frame.K, frame.X_WC)
    assert counted > 100 and here > 0.9
    side_W = frame.X_WC[:3, 0]  # the image's x axis in W: beside the mug in the picture
    for shift in (0.15 * side_W + [0.0, 0.0, 0.05], -0.15 * side_W + [0.0, 0.0, 0.05]):  # in the air beside it: seen past
        there, counted = depth_agreement(points_W + shift, frame.depth, frame.K, frame.X_WC)
        assert counted >= MIN_COUNTED and there < MIN_CONFIRMED / 2


@pytest.mark.slow
def test_a_grasp_that_holds_nothing_is_tried_again_from_a_new_look():
    from services.evaluate import trial_seed

    seed = trial_seed(1, 4)  # trial 4 of `kpam eval mug_on_shelf --start lying --geometry none --split val --seed 1`: the
    # pads close on nothing
    scene = draw_scene_sample("mug", "val", seed, lying=True)
    # ch. 3's pipeline (collision-aware, this lying mug's pre-grasp has no path: no grasp is tried)
    once = run_pick_place(local_stack()[0], "mug_on_shelf", scene, seed, EpisodeOptions(geometry="none"))
    assert once.attempts == 1 and once.failure == "grasp" and "closed on nothing" in once.reason
    again = run_pick_place(local_stack()[0], "mug_on_shelf", scene, seed, EpisodeOptions(geometry="none", retries=1))
    assert again.attempts == 2 and again.attempt_outcomes[0]["reason"].startswith("attempt 1: grasp: the gripper closed on nothing")
    assert again.sim_time > once.sim_time  # it looked, planned and moved again
    assert len(again.attempt_outcomes) == 2 and not again.attempt_outcomes[0]["success"]


@pytest.mark.slow
@pytest.mark.parametrize("retry_on", ["belief", "truth"])
def test_a_failed_look_is_retried_with_the_next_attempts_keypoints(retry_on):
    """Given keypoints 30 cm off put the views on the rack, whose depth perception does not see (near a fixture): no
    object, nothing moved toward the mug; the retry gets the true ones."""
    off = {"bottom_center": np.array([0.0, 0.3, 0.0]), "top_center": np.array([0.0, 0.3, 0.0]), "handle_center": np.array([0.0, 0.3, 0.0])}
    options = EpisodeOptions(keypoints="given", keypoint_offsets_W=(off, {}), retries=2, retry_on=retry_on)
    result = run_pick_place(local_stack()[0], "mug_on_shelf", draw_scene_sample("mug", "test", SEED), SEED, options)
    first, second = result.attempt_outcomes
    assert result.attempts == 2 and result.success and second["success"] and second["believed"]
    assert not first["success"] and first["failed_checks"] and not first["believed"] and "attempt 1: perception" in first["reason"]
