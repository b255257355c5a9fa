"""Scenarios `pipeline/<task>[-lying][/<model>]`: the manipulation pipeline as a risk scenario (thesis sec. 8.2).

- X, continuous: the object's pose on the table, (x [m], y [m], yaw [rad]) uniform over the
  workcell's object region (``common.scenes.object_region``), upright; the ``-lying`` scenarios add
  the roll about the object's own axis [rad] of a start on its side (dropped, it falls to rest: ``common.scenes.resting_roll``).
- Y, empirical: N_INSTANCES held-out instances, the first instance seeds of the ``test`` split,
  embedded for the kNN graph by their shape parameters, each scaled to [0, 1] over Y.
- r(x, y; seed): one physical pick-and-place episode on the scene the seam builds from (x, y)
  (``SceneSample``; its texture from the rollout seed), on the worker's stack
  (``services.risk.rollout_stack``). The keypoints planned on are the true ones (the thesis's
  baseline); with ``/<model>``, the true ones plus an error that the keypoint-error model
  (``services.risk.error_models``, weights in ``services/risk/error_models/``) draws at (x, y) from
  the rollout seed; with ``/perception``, the deployed perception's (the direct Monte Carlo that the
  factorisation, eqs. 8.6–8.7, is checked against). The episode retries up to RETRIES times on its
  own failure detection, each attempt with a fresh draw, and every attempt's outcome is stored
  (fig. 8-4); the risk is the first attempt's: the largest placed-keypoint error [m] where the
  task's checks pass, RISK_NOT_PLACED otherwise (a planning, grasp or execution failure, a task
  check that fails after release). Failure: r >= THRESHOLD, the thesis's 4 cm.

Registered when this module is imported (``services.risk.scenarios.PLUGIN_MODULES``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common.geometry import apply
from common.objects.registry import get_category
from common.objects.splits import split_range
from common.scenes import SceneSample, object_region
from services.episodes.scoring import PLACEMENT_TOL
from services.risk.empirical import EmpiricalSet
from services.risk.priors import BoxUniform
from services.risk.scenarios import Scenario, register

TASKS = {"mug_on_shelf": "mug", "mug_on_rack": "mug", "shoe_on_rack": "shoe"}  # task -> category
LYING_TASKS = ("mug_on_shelf",)  # tasks that also start lying (thesis fig. 3-8)
N_INSTANCES = 500
THRESHOLD = PLACEMENT_TOL  # [m] a placed keypoint this far from its target is a failure (thesis 8.2)
RISK_NOT_PLACED = 1.0  # [m] the risk of an attempt that did not place the object
RETRIES = 3  # attempts after a first that the episode believes failed (thesis fig. 8-4: 0 to 3 retries)
ERROR_MODELS = ("isotropic", "full", "conditional")  # services.risk.error_models.MODELS (imported only where risks run)
MODEL_CATEGORY = "mug"  # the shipped error models' (fitted on perception/mug_on_shelf)
PERCEPTION = "perception"  # in place of a model: the deployed perception in the loop (the direct, unfactorised rollout)
WORLD_ID = "risk"
GEOMETRY = "none"  # the planner's knowledge of the object in every rollout (thesis ch. 8 runs the ch. 3 pipeline), fixed
# whatever a task's default (its stored rollouts were made so)
ROLLOUT_VERSION = 2  # raised whenever a rollout of the same (x, y, seed) would change: 2, the given keypoints' grasp
# cloud from the N_VIEWS aimed views (1: from one view); ``kpam reproduce`` reuses stored rows of this version only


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


def target_floors_m(task: str, seeds: np.ndarray) -> np.ndarray:
    """(len(seeds),) [m] per instance: the largest placement error (``BoundTask.placement_errors``) of the object set
    down exactly where kPAM's optimum on its true keypoints puts it. An instance whose floor is THRESHOLD or more
    fails by the failure's definition, however well the pipeline works: its geometry keeps a keypoint from its
    target (a handle farther out or higher than the task's handle target allows)."""
    from common.tasks import load_task
    from services.episodes.task import BoundTask
    from services.planner.kpam.build import build_terms
    from services.planner.kpam.solver import solve

    spec = load_task(task)
    category = get_category(TASKS[task])
    X_WF = {term.frame: np.eye(4) for term in spec.kpam.terms}  # the task's frames at W
    bound = BoundTask(spec, X_WF)
    floors = []
    for s in seeds:
        keypoints = category.keypoints(category.sample_params(np.random.default_rng(int(s))))
        terms, p_W = build_terms(spec.kpam, keypoints, {}, X_WF)
        T_action = solve(terms, p_W, allow_infeasible=True).T_action
        floors.append(max(bound.placement_errors({k: apply(T_action, p) for k, p in keypoints.items()}).values()))
    return np.array(floors)


def outcome_risk(outcome: dict) -> float:
    """An attempt's risk (``scoring.attempt_outcome``): its largest placed-keypoint error [m] where the task's
    checks pass, RISK_NOT_PLACED otherwise."""
    return RISK_NOT_PLACED if outcome["failed_checks"] else float(outcome["max_error_m"])


def risk_of(result) -> float:
    """The first attempt's risk."""
    return outcome_risk(result.attempt_outcomes[0])


def failed_after(detail: dict, retries: int) -> bool:
    """Whether a stored rollout (``rollout_details``) fails with at most ``retries`` retries: the outcome of
    the attempt it stopped at; one whose evaluation failed (no attempts stored) fails at every count (the NaN policy)."""
    outcomes = (detail or {}).get("attempts")
    if not outcomes:
        return True
    return not outcome_risk(outcomes[min(retries, len(outcomes) - 1)]) < THRESHOLD  # NaN fails


def error_seed(seed: int, attempt: int) -> int:
    """The seed of a rollout's keypoint-error draw for one attempt."""
    return int(np.random.default_rng([int(seed), 2, attempt]).integers(0, 2**62))


class PipelineRisk:
    """r(x, y; seed) over full episodes on the worker's stack (``rollout_stack``)."""

    def __init__(self, task: str, seeds: np.ndarray, error_model: str | None = None, retry_on: str = "belief"):
        from services.risk.rollout_stack import rollout_stack

        self.task, self.category, self.seeds, self.retry_on = task, TASKS[task], seeds, retry_on
        self.stack = rollout_stack()
        self.errors, self.perceive = None, error_model == PERCEPTION
        if error_model is not None and not self.perceive:
            from services.risk.error_models import WEIGHTS_DIR, load_error_model

            self.errors = load_error_model(WEIGHTS_DIR / f"{error_model}.pt")

    def offsets_W(self, x: np.ndarray, y: int, seed: int) -> tuple[dict[str, np.ndarray], ...]:
        """Per attempt, the errors [m] added to the true keypoints; every attempt's drawn at the start pose x (a retry
        after the object moved sees it elsewhere: an approximation of the retries' errors)."""
        if self.errors is None:
            return ({k: np.zeros(3) for k in get_category(self.category).keypoint_names},)
        return tuple(self.errors.offsets_W(x, y, error_seed(seed, a)) for a in range(RETRIES + 1))

    def rollout(self, x: np.ndarray, y: int, seed: int, video: Path | None = None):
        from services.episodes.pick_place import EpisodeOptions, run_pick_place

        keypoints = dict(keypoints="perception") if self.perceive else dict(keypoints="given", keypoint_offsets_W=self.offsets_W(x, y, seed))
        options = EpisodeOptions(**keypoints, geometry=GEOMETRY, retries=RETRIES, retry_on=self.retry_on, world_id=WORLD_ID,
                                 video=video)
        return run_pick_place(self.stack, self.task, scene_of(self.category, x, self.seeds[y], seed), int(seed), options)

    def __call__(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        return self.with_details(xs, ys, seeds)[0]

    def replay(self, x: np.ndarray, y: int, seed: int, video: Path) -> tuple[float, dict]:
        """One rollout again, recorded: its risk and details."""
        result = self.rollout(x, y, seed, video)
        return risk_of(result), rollout_details(result)

    def with_details(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> tuple[np.ndarray, list[dict]]:
        """The risks and, per rollout, what the campaign stores with it (``rollout_details``)."""
        results = [self.rollout(x, int(y), int(s)) for x, y, s in zip(xs, ys, seeds)]
        return np.array([risk_of(r) for r in results]), [rollout_details(r) for r in results]


def rollout_details(result) -> dict:
    """A rollout's outcome as stored with its risk: the final success, failure category and reason, placement
    errors [m], simulated and wall time [s], the instance, and each attempt's outcome."""
    reasons = [o.get("reason", result.reason) for o in result.attempt_outcomes]  # the last attempt's: the episode's
    attempts = [{"success": o["success"], "max_error_m": o["max_error_m"], "failed_checks": o["failed_checks"][:4],
                 "believed": o["believed"], "reason": why[:120]} for o, why in zip(result.attempt_outcomes, reasons)]
    return {"success": result.success, "failure": result.failure, "reason": result.reason[:300],
            "placement_errors_m": {k: round(float(v), 6) for k, v in result.placement_errors.items()},
            "sim_time_s": round(result.sim_time, 3), "wall_time_s": round(result.wall_time, 3),
            "instance_seed": result.instance_seed, "attempts": attempts}


def scenario_name(task: str, lying: bool = False, error_model: str | None = None) -> str:
    return f"pipeline/{task}{'-lying' if lying else ''}{'' if error_model is None else '/' + error_model}"


def pipeline_scenario(task: str, lying: bool = False, error_model: str | None = None) -> Scenario:
    seeds = instance_seeds()
    return Scenario(name=scenario_name(task, lying, error_model), x_prior=pose_prior(TASKS[task], lying), y_set=EmpiricalSet(len(seeds)),
                    y_embedding=shape_embedding(TASKS[task], seeds), threshold=THRESHOLD,
                    make_risk=lambda: PipelineRisk(task, seeds, error_model))


def _factory(task: str, lying: bool, error_model: str | None) -> Callable[[], Scenario]:
    return lambda: pipeline_scenario(task, lying, error_model)


for _task, _category in TASKS.items():
    for _model in (None, PERCEPTION, *(ERROR_MODELS if _category == MODEL_CATEGORY else ())):
        register(scenario_name(_task, False, _model), _factory(_task, False, _model))
for _task in LYING_TASKS:
    register(scenario_name(_task, True), _factory(_task, True, None))
