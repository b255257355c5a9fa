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
    assert split_of(result.instance_seed) == "test" and result.geometry == load_task(task).episode.geometry  # the task's
    assert result.success, f"{result.failure}: {result.reason}"
    assert not result.failed_checks
    assert set(load_task(task).kpam.keypoints) <= set(result.keypoint_errors)
    assert max(result.keypoint_errors.values()) < 0.03  # [m] the detections this placement was planned on
    assert all(np.isfinite(v) for v in result.placement_errors.values())


def test_the_same_scene_and_seed_give_the_same_rollout_in_process_and_over_the_bus(bus):
    """The scene seam: a SceneSample and a seed fix the rollout, whichever way the services are reached."""
    from services.stacks import local_stack

    seed = 3
    scene = draw_scene_sample("mug", "test", seed)
    options = EpisodeOptions(keypoints="given", keypoint_offsets_W=({"handle_center": np.array([0.0, 0.004, 0.0])},))
    local = run_pick_place(local_stack()[0], "mug_on_rack", scene, seed, options)
    remote = run_pick_place(Stack(bus), "mug_on_rack", scene, seed, EpisodeOptions(**{**vars(options), "world_id": "seam"}))
    assert (remote.success, remote.reason, remote.belief) == (local.success, local.reason, local.belief)
    assert remote.sim_time == local.sim_time  # the same physics steps
    assert remote.placement_errors == local.placement_errors  # bit for bit: the object ends in the same pose
    assert remote.keypoint_errors == local.keypoint_errors
