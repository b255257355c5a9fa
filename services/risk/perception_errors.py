"""Scenario `perception/<task>`: the keypoint-error data of the factorised pipeline (thesis 8.2.1–8.2.2).

X and Y are those of `pipeline/<task>` (the object's pose on the table, the held-out instances). One
evaluation runs an episode's first look only, with the deployed perception (rendering, segmentation,
keypoint network, the fused look-around: ``services.episodes.pick_place.perceive_scene``), and its risk
is the largest keypoint error [m]; a look that fails gets RISK_NO_LOOK. Failure: r >= PERCEPTION_TOL,
the thesis's 4 cm of a perception failure, so a naive campaign on it also estimates P[perception fails].
Each evaluation's details keep its keypoint errors (detected minus true, [m] in W): the (x, y, error)
tuples that ``services.risk.error_models`` fits, read back from the campaign's ``evaluations.jsonl``.

    kpam risk run services/risk/campaigns/keypoint-errors-shelf.toml --spawn
    kpam risk report CAMPAIGN --out bench/results/risk/keypoint-errors-shelf-CAMPAIGN
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.objects.registry import get_category
from services.episodes.scoring import PLACEMENT_TOL
from services.risk.pipeline import TASKS, instance_seeds, pipeline_scenario, scene_of
from services.risk.scenarios import Scenario, register

PERCEPTION_TOL = PLACEMENT_TOL  # [m] a keypoint this far off is a perception failure (thesis eq. 8.3)
RISK_NO_LOOK = 1.0  # [m] the risk of a look that found no object or reached no view
WORLD_ID = "look"


class LookRisk:
    """r(x, y; seed): the largest keypoint error [m] of an episode's first look, on this process's own service cores."""

    def __init__(self, task: str, seeds: np.ndarray):
        from services.risk.rollout_stack import rollout_stack

        self.task, self.category, self.seeds = task, TASKS[task], seeds
        self.names = get_category(self.category).keypoint_names
        self.stack = rollout_stack()

    def look(self, x: np.ndarray, y: int, seed: int) -> dict:
        from services.episodes.pick_place import perceive_scene
        from services.episodes.toolkit import EpisodeFailed

        try:
            look = perceive_scene(self.stack, self.task, scene_of(self.category, x, self.seeds[y], seed), seed, WORLD_ID)
        except EpisodeFailed as exc:
            return {"looked": False, "reason": f"{exc.category}: {exc.reason}"[:300]}
        return {"looked": True, "offsets_m": {k: [round(float(v), 6) for v in look.offsets_W[k]] for k in self.names},
                "latency_s": round(look.latency_s, 4)}

    def __call__(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        return self.with_details(xs, ys, seeds)[0]

    def with_details(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> tuple[np.ndarray, list[dict]]:
        details = [self.look(x, int(y), int(s)) for x, y, s in zip(xs, ys, seeds)]
        return np.array([look_risk(d) for d in details]), details


def look_risk(detail: dict) -> float:
    """The largest keypoint error [m] of a look, RISK_NO_LOOK for a failed one."""
    if not detail["looked"]:
        return RISK_NO_LOOK
    return float(max(np.linalg.norm(v) for v in detail["offsets_m"].values()))


@dataclass(frozen=True)
class ErrorData:
    """The (x, y, keypoint-error) tuples of a look campaign: every evaluation, failures included."""

    names: tuple[str, ...]  # keypoint order of ``offsets``
    indices: np.ndarray  # (n,) the campaign's evaluation index
    seeds: np.ndarray  # (n,) its rollout seed
    xs: np.ndarray  # (n, d) pose on the table
    ys: np.ndarray  # (n,) index into Y
    offsets: np.ndarray  # (n, K, 3) [m] detected minus true in W; NaN where the look failed
    risks: np.ndarray  # (n,) [m]

    @property
    def works(self) -> np.ndarray:
        """The perception successes: a look whose keypoints are all within PERCEPTION_TOL."""
        return self.risks < PERCEPTION_TOL

    def subset(self, mask: np.ndarray) -> ErrorData:
        return ErrorData(self.names, *(a[mask] for a in (self.indices, self.seeds, self.xs, self.ys, self.offsets, self.risks)))


def load_error_data(evaluations: Path) -> ErrorData:
    """An ``evaluations.jsonl`` of a `perception/...` campaign (``kpam risk report``), in index order."""
    rows = sorted((json.loads(line) for line in evaluations.read_text().splitlines() if line), key=lambda r: r["index"])
    looked = [r for r in rows if r["detail"] and r["detail"].get("looked")]
    if not looked:
        raise ValueError(f"{evaluations}: no evaluation of a look with keypoint errors")
    names = tuple(looked[0]["detail"]["offsets_m"])
    nan = np.full((len(names), 3), np.nan)
    offsets = np.array([[r["detail"]["offsets_m"][k] for k in names] if r["detail"] and r["detail"].get("looked") else nan
                        for r in rows], float)
    return ErrorData(names, np.array([r["index"] for r in rows]), np.array([r["seed"] for r in rows], np.uint64),
                     np.array([r["x"] for r in rows], float), np.array([r["y"] for r in rows], int), offsets,
                     np.array([np.inf if r["risk"] is None else r["risk"] for r in rows], float))


def look_scenario(task: str) -> Scenario:
    seeds = instance_seeds()
    pipeline = pipeline_scenario(task)
    return Scenario(name=f"perception/{task}", x_prior=pipeline.x_prior, y_set=pipeline.y_set,
                    y_embedding=pipeline.y_embedding, threshold=PERCEPTION_TOL, make_risk=lambda: LookRisk(task, seeds))


for _task in TASKS:
    register(f"perception/{_task}", lambda task=_task: look_scenario(task))
