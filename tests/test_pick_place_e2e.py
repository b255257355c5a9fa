"""One kPAM pick-and-place episode per task over the services (separate processes on loopback), with
the shipped weights, on a held-out instance: perception sees only RGB-D, the grasp holds by
friction, success is checked on the ground truth after release."""

from __future__ import annotations

import numpy as np
import pytest

from common.objects.splits import split_of
from common.scenes import draw_scene_sample
from common.tasks import load_task
from services.episodes.client import Stack
from services.episodes.pick_place import EpisodeOptions, run_pick_place

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

# (task, seed): a fixed seed per task, run as `kpam eval` runs it.
EPISODES = [("mug_on_shelf", 0), ("mug_on_rack", 3), ("shoe_on_rack", 0)]


@pytest.mark.parametrize("task, seed", EPISODES)
def test_pick_and_place_episode_succeeds(bus, task, seed):
    scene = draw_scene_sample(load_task(task).episode.category, "test", seed)
    result = run_pick_place(Stack(bus), task, scene, seed, EpisodeOptions(world_id=f"pp-{task}"))
    assert split_of(result.instance_seed) == "test"
    assert result.success, f"{result.failure}: {result.reason}"
    assert not result.failed_checks
    assert set(load_task(task).kpam.keypoints) <= set(result.keypoint_errors)
    assert max(result.keypoint_errors.values()) < 0.03  # [m] the detections this placement was planned on
    assert all(np.isfinite(v) for v in result.placement_errors.values())
