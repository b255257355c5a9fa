"""Failure search over Y (thesis alg. 3), by ask–tell, and its random-y baseline.

Each examined y gets a continuous-space search over X: multi-level splitting on the
single y, towards the search threshold. It yields every failing (x, y) met and a vertex
risk for y: the largest risk met (`VertexRisk.MAX`, as in thesis sec. 7.5) or the mean
risk of its i.i.d. first population, an unbiased estimate of E_x r(x, y)
(`VertexRisk.MEAN`). The next y is then
- `Expansion.GRAPH`: a random unvisited neighbour of the visited vertex of highest
  vertex risk that still has one; with probability `exploration_probability`, or when
  no visited vertex has an unvisited neighbour, a random unvisited y instead (failing
  regions of the graph must first be found before they can be expanded);
- `Expansion.RANDOM`: a random unvisited y (the baseline).
The search stops once `budget` risk evaluations have been told (the batch in flight
finishes, so it may overshoot by one batch) or every y has been visited.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from services.risk.empirical import EmpiricalSet, KnnGraph
from services.risk.evaluation import EvaluationRequest, FailureLog, checked_risks
from services.risk.priors import Prior
from services.risk.results import SearchResult, VisitedVertex
from services.risk.splitting import MultilevelSplitting, SplittingConfig


class VertexRisk(enum.Enum):
    MAX = "max"
    MEAN = "mean"


class Expansion(enum.Enum):
    GRAPH = "graph"
    RANDOM = "random"


@dataclass(frozen=True)
class SearchConfig:
    budget: int  # risk evaluations
    inner: SplittingConfig  # the continuous search on each y; its threshold is the search's
    vertex_risk: VertexRisk = VertexRisk.MAX
    expansion: Expansion = Expansion.GRAPH
    exploration_probability: float = 0.2  # GRAPH only
    initial_y: int | None = None  # None: drawn from the seed

    def __post_init__(self) -> None:
        if self.budget < 1:
            raise ValueError(f"budget must be at least 1, got {self.budget}")
        if not 0.0 <= self.exploration_probability <= 1.0:
            raise ValueError(f"exploration_probability must be in [0, 1], got {self.exploration_probability}")


class FailureSearch:
    def __init__(
        self, config: SearchConfig, x_prior: Prior, y_set: EmpiricalSet, graph: KnnGraph | None, *, seed: int
    ) -> None:
        if config.expansion is Expansion.GRAPH and graph is None:
            raise ValueError("graph is required for Expansion.GRAPH")
        if graph is not None and graph.size != y_set.size:
            raise ValueError(f"graph has {graph.size} vertices but y_set has {y_set.size} items")
        if config.initial_y is not None and not 0 <= config.initial_y < y_set.size:
            raise ValueError(f"initial_y must be in [0, {y_set.size}), got {config.initial_y}")
        self.config = config
        self._x_prior = x_prior
        self._y_set = y_set
        self._graph = graph
        self._rng = np.random.default_rng(seed)
        self._log = FailureLog(config.inner.threshold, x_prior.dim)
        self._visited: list[VisitedVertex] = []
        self._is_visited = np.zeros(y_set.size, dtype=bool)
        self._inner: MultilevelSplitting | None = None
        self._request: EvaluationRequest | None = None

    def ask(self) -> EvaluationRequest | None:
        if self._request is not None:
            raise RuntimeError("ask() called again before tell() answered the previous request")
        while self._log.n_evaluations < self.config.budget:
            if self._inner is None:
                if self._is_visited.all():
                    return None
                self._start_inner(self._next_y())
            request = self._inner.ask()
            if request is not None:
                self._request = request
                return request
            self._finish_inner()
        return None

    def tell(self, risks: np.ndarray) -> None:
        if self._request is None:
            raise RuntimeError("tell() called without an outstanding request from ask()")
        request, self._request = self._request, None
        values, _ = checked_risks(risks, len(request))
        self._log.record(request, risks)
        self._inner.tell(risks)
        if self._inner_mean is None:
            self._inner_mean = float(values.mean())
        self._inner_max = max(self._inner_max, float(values.max()))

    def n_distinct_failing_ys(self) -> int:
        """Distinct y with a failing x found so far."""
        return len(self._log.samples().distinct_ys())

    def result(self) -> SearchResult:
        if self._request is not None or (self._log.n_evaluations < self.config.budget and not self._is_visited.all()):
            raise RuntimeError("result() called before the algorithm finished (ask() has not returned None)")
        visited = list(self._visited)
        if self._inner is not None:  # cut short by the budget
            visited.append(self._vertex(probability=np.nan, n_failures=self._log.n_failures - self._failures_before))
        return SearchResult(self._log.samples(), tuple(visited), self._log.n_evaluations, self._log.n_nan_evaluations)

    def _next_y(self) -> int:
        if not self._visited:
            if self.config.initial_y is not None:
                return self.config.initial_y
            return int(self._rng.integers(self._y_set.size))
        explore = self._rng.random() < self.config.exploration_probability
        if self.config.expansion is Expansion.GRAPH and not explore:
            for vertex in sorted(self._visited, key=lambda v: -v.vertex_risk):
                unvisited = [int(j) for j in self._graph.neighbors(vertex.y) if not self._is_visited[j]]
                if unvisited:
                    return unvisited[int(self._rng.integers(len(unvisited)))]
        candidates = np.flatnonzero(~self._is_visited)
        return int(candidates[self._rng.integers(len(candidates))])

    def _start_inner(self, y: int) -> None:
        self._is_visited[y] = True
        self._inner_y = y
        self._inner_mean: float | None = None
        self._inner_max = -np.inf
        self._inner_start = self._log.n_evaluations
        self._failures_before = self._log.n_failures
        inner_seed = int(self._rng.integers(2**63))
        self._inner = MultilevelSplitting(self.config.inner, self._x_prior, None, seed=inner_seed, fixed_y=y)

    def _vertex(self, probability: float, n_failures: int) -> VisitedVertex:
        risk = self._inner_max if self.config.vertex_risk is VertexRisk.MAX else self._inner_mean
        return VisitedVertex(
            self._inner_y, float(risk), n_failures, float(probability), self._log.n_evaluations - self._inner_start
        )

    def _finish_inner(self) -> None:
        result = self._inner.result()
        self._visited.append(self._vertex(result.probability, len(result.failures)))
        self._inner = None
