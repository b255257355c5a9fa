"""Strategies against the failures measured on val trials (docs/results.md, issue 13), each on the val
trial that showed the failure it fixes, in process with the shipped weights."""

from __future__ import annotations

import pytest

from common.objects.splits import split_of
from common.scenes import draw_scene_sample
from services.episodes.pick_place import EpisodeOptions, run_pick_place
from services.evaluate import trial_seed
from services.stacks import local_stack

pytestmark = pytest.mark.slow


def test_a_retreat_caught_on_the_hung_mug_opens_fully_and_backs_out():
    """`kpam eval mug_on_rack --seed 1`, trial 27: the mug hangs on the peg, swings against a finger and
    stops the retreat ("retreat: tracking"); the gripper opens fully and the retreat goes out again."""
    seed = trial_seed(1, 27)
    scene = draw_scene_sample("mug", "val", seed)
    assert split_of(scene.instance_seed) == "val"
    stack, bus = local_stack()
    try:
        result = run_pick_place(stack, "mug_on_rack", scene, seed, EpisodeOptions(geometry="none"))  # ch. 3's pipeline
    finally:
        bus.close()
    assert result.retreat_reopened
    assert result.success, f"{result.failure}: {result.reason}"
