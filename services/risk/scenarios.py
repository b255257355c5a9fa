"""Risk scenarios by name: what a campaign config's `risk` names.

A scenario is the input distribution (a continuous prior over X, an empirical set Y with an
embedding for the kNN graph), the failure threshold, and a factory for the risk function.
The factory runs where risks are evaluated (a worker), so it may load weights; the risk it
returns takes a per-evaluation seed for stochastic rollouts (deterministic ones ignore it).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from services.risk.empirical import EmpiricalSet
from services.risk.priors import Prior
from services.risk.problems import PROBLEMS, AnalyticProblem, make_problem


class SeededRisk(Protocol):
    """r(x, y; seed): xs (n, d), ys (n,) int, seeds (n,) uint64 -> risks (n,). Higher is riskier."""

    def __call__(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class Scenario:
    name: str
    x_prior: Prior | None
    y_set: EmpiricalSet | None
    y_embedding: np.ndarray | None  # (M, n_z): the space of the kNN graph over Y
    threshold: float
    make_risk: Callable[[], SeededRisk]
    exact_probability: float | None = None  # when known (analytic problems)


SCENARIOS: dict[str, Callable[[], Scenario]] = {}


def register(name: str, factory: Callable[[], Scenario]) -> None:
    SCENARIOS[name] = factory


def make_scenario(name: str) -> Scenario:
    """The named scenario; ValueError lists the known names otherwise."""
    _load_plugins()
    if name not in SCENARIOS:
        raise ValueError(f"unknown risk scenario {name!r}; known: {', '.join(sorted(SCENARIOS))}")
    return SCENARIOS[name]()


def _load_plugins() -> None:
    """Scenarios with heavy dependencies register themselves when their module is imported."""
    import importlib

    for module in PLUGIN_MODULES:
        importlib.import_module(module)


PLUGIN_MODULES: tuple[str, ...] = ("services.risk.digits.scenario", "services.risk.pipeline", "services.risk.perception_errors",
                                   "services.risk.textures.scenario")


@dataclass(frozen=True, eq=False)
class _Unseeded:
    """An analytic risk, optionally burning ``cost_s`` of CPU per evaluation (benchmarks)."""

    problem: AnalyticProblem
    cost_s: float = 0.0

    def __call__(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        if self.cost_s > 0:
            deadline = time.perf_counter() + self.cost_s * len(ys)
            while time.perf_counter() < deadline:
                pass
        return self.problem.risk(xs, ys)


def _analytic(problem_name: str, cost_s: float = 0.0) -> Callable[[], Scenario]:
    def factory() -> Scenario:
        p = make_problem(problem_name)
        y_set = None if p.y_embedding is None else EmpiricalSet(len(p.y_embedding))
        return Scenario(p.name, p.x_prior, y_set, p.y_embedding, p.threshold,
                        lambda: _Unseeded(make_problem(problem_name), cost_s), p.exact_probability)

    return factory


@dataclass(frozen=True, eq=False)
class _FailsBeyond:
    """The linear d=2 risk, but the evaluation itself fails (NaN) where x0 > ``x0_max``."""

    x0_max: float

    def __call__(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        risks = make_problem("linear-d2-b3").risk(xs, ys)
        return np.where(xs[:, 0] > self.x0_max, np.nan, risks)


def _faulty() -> Scenario:
    p = make_problem("linear-d2-b3")
    return Scenario("linear d=2 beta=3, NaN where x0 > 2", p.x_prior, None, None, p.threshold, lambda: _FailsBeyond(2.0))


for _name in PROBLEMS:
    register(f"analytic/{_name}", _analytic(_name))
register("bench/linear-d10-b5-10ms", _analytic("linear-d10-b5", cost_s=0.010))  # a risk costing ~10 ms of CPU
register("bench/four-branch-2ms", _analytic("four-branch", cost_s=0.002))  # slow enough to kill a worker mid-run
register("faulty/linear-d2-b3-nan", _faulty)  # exercises the NaN policy end to end
