"""Scenarios `pipeline/<task>` and `pipeline/<task>-lying`: the manipulation pipeline as a risk
scenario (thesis sec. 8.2).

- X, continuous: the object's pose on the table, (x [m], y [m], yaw [rad]) uniform over the
  workcell's object region (``common.scenes.object_region``), upright; the ``-lying`` scenarios add
  the roll about the object's own axis [rad] of a start on its side (dropped, it rolls to rest).
- Y, empirical: N_INSTANCES held-out instances, the first instance seeds of the ``test`` split,
  embedded for the kNN graph by their shape parameters, each scaled to [0, 1] over Y.
- r(x, y; seed): one physical pick-and-place episode on the scene the seam builds from (x, y)
  (``SceneSample``; its texture from the rollout seed), with the true keypoints given (no keypoint
  network: ``keypoints="given"``, zero offsets until the keypoint-error models exist), on this
  process's own stack of service cores. The risk is the largest placed-keypoint error [m] of a
  placed episode, RISK_NOT_PLACED for any other (a planning, grasp or execution failure, a task
  check that fails after release). Failure: r >= THRESHOLD, the thesis's 4 cm.

Registered when this module is imported (``services.risk.scenarios.PLUGIN_MODULES``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from common.objects.registry import get_category
from common.objects.splits import split_range
from common.scenes import SceneSample, object_region
from services.risk.empirical import EmpiricalSet
from services.risk.priors import BoxUniform
from services.risk.scenarios import Scenario, register

TASKS = {"mug_on_shelf": "mug", "mug_on_rack": "mug", "shoe_on_rack": "shoe"}  # task -> category
LYING_TASKS = ("mug_on_shelf",)  # tasks that also start lying (thesis fig. 3-8)
N_INSTANCES = 500
THRESHOLD = 0.04  # [m] a placed keypoint this far from its target is a failure (thesis 8.2)
RISK_NOT_PLACED = 1.0  # [m] the risk of an episode that did not place the object
WORLD_ID = "risk"


def instance_seeds(n: int = N_INSTANCES) -> np.ndarray:
    """Y: the first ``n`` instance seeds of the test split."""
    return np.arange(split_range("test").start, split_range("test").start + n)


def shape_embedding(category: str, seeds: np.ndarray) -> np.ndarray:
    """(len(seeds), n_params): each instance's shape parameters, scaled to [0, 1] over the set."""
    sample = get_category(category).sample_params
    params = np.array([dataclasses.astuple(sample(np.random.default_rng(int(s)))) for s in seeds], float)
    lo, span = params.min(axis=0), np.ptp(params, axis=0)
    return (params - lo) / np.where(span > 0, span, 1.0)


def pose_prior(category: str, lying: bool = False) -> BoxUniform:
    """Uniform over (x, y, yaw) in the object region, and the roll of a lying start."""
    (x_lo, x_hi), (y_lo, y_hi) = object_region(category)
    lo, hi = [x_lo, y_lo, -np.pi], [x_hi, y_hi, np.pi]
    return BoxUniform(np.array(lo + [-np.pi] * lying), np.array(hi + [np.pi] * lying))


def scene_of(category: str, x: np.ndarray, instance_seed: int, seed: int) -> SceneSample:
    """The seam: the scene of pose ``x`` (with a fourth coordinate, the roll of a lying start) and
    instance ``instance_seed``; the texture from the rollout seed."""
    texture_seed = int(np.random.default_rng([seed, 1]).integers(0, 2**62))
    lying = len(x) == 4
    return SceneSample(category, int(instance_seed), texture_seed, float(x[0]), float(x[1]), float(x[2]), lying,
                       float(x[3]) if lying else 0.0)


def risk_of(result) -> float:
    """The largest placed-keypoint error [m] of a placed episode, RISK_NOT_PLACED otherwise."""
    if not result.success or not result.placement_errors:
        return RISK_NOT_PLACED
    return float(max(result.placement_errors.values()))


class PipelineRisk:
    """r(x, y; seed) over full episodes on a stack of this process's own service cores."""

    def __init__(self, task: str, seeds: np.ndarray):
        from services.stacks import local_stack  # the service cores: loaded only where risks are evaluated

        self.task, self.category, self.seeds = task, TASKS[task], seeds
        self.stack, _ = local_stack()

    def rollout(self, x: np.ndarray, y: int, seed: int):
        from services.episodes.pick_place import EpisodeOptions, run_pick_place

        zero = {k: np.zeros(3) for k in get_category(self.category).keypoint_names}  # [m] the true keypoints
        options = EpisodeOptions(keypoints="given", keypoint_offsets_W=zero, world_id=WORLD_ID)
        return run_pick_place(self.stack, self.task, scene_of(self.category, x, self.seeds[y], seed), int(seed), options)

    def __call__(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        return self.with_details(xs, ys, seeds)[0]

    def with_details(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> tuple[np.ndarray, list[dict]]:
        """The risks and, per rollout, what the campaign stores with it (``rollout_details``)."""
        results = [self.rollout(x, int(y), int(s)) for x, y, s in zip(xs, ys, seeds)]
        return np.array([risk_of(r) for r in results]), [rollout_details(r) for r in results]


def rollout_details(result) -> dict:
    """A rollout's outcome as stored with its risk: success, failure category and reason, placement errors [m],
    simulated and wall time [s], the instance."""
    return {"success": result.success, "failure": result.failure, "reason": result.reason[:300],
            "placement_errors_m": {k: round(float(v), 6) for k, v in result.placement_errors.items()},
            "sim_time_s": round(result.sim_time, 3), "wall_time_s": round(result.wall_time, 3),
            "instance_seed": result.instance_seed}


def pipeline_scenario(task: str, lying: bool = False) -> Scenario:
    seeds = instance_seeds()
    return Scenario(name=f"pipeline/{task}{'-lying' if lying else ''}", x_prior=pose_prior(TASKS[task], lying),
                    y_set=EmpiricalSet(len(seeds)), y_embedding=shape_embedding(TASKS[task], seeds), threshold=THRESHOLD,
                    make_risk=lambda: PipelineRisk(task, seeds))


def _factory(task: str, lying: bool) -> Callable[[], Scenario]:
    return lambda: pipeline_scenario(task, lying)


for _task in TASKS:
    register(f"pipeline/{_task}", _factory(_task, False))
for _task in LYING_TASKS:
    register(f"pipeline/{_task}-lying", _factory(_task, True))
