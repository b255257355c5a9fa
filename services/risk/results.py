"""Typed results of the risk algorithms."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class FailureSamples:
    """Every evaluated point with risk >= threshold (NaN risks appear as +inf)."""

    xs: np.ndarray  # (k, d)
    ys: np.ndarray  # (k,) indices into Y
    risks: np.ndarray  # (k,)

    def __len__(self) -> int:
        return len(self.ys)

    def distinct_ys(self) -> np.ndarray:
        """Sorted indices of Y with at least one failing x."""
        return np.unique(self.ys)


@dataclass(frozen=True)
class LevelStats:
    """One level of multi-level splitting.

    `conditional_probability` is P[r >= level | r >= previous level], estimated from the
    population sampled at the previous level; `gamma` is the Au & Beck correlation factor
    of that estimate (0 for the i.i.d. first population).
    """

    level: float
    conditional_probability: float
    n_samples: int
    gamma: float
    coefficient_of_variation: float
    acceptance_rate: float  # of the MCMC moves that produced the population (nan for i.i.d.)
    proposal_scaling: float  # lambda of the X conditional sampling at the start of the level (nan for i.i.d.)


@dataclass(frozen=True, eq=False)
class EstimateResult:
    """A failure-probability estimate with its uncertainty, from a stated method."""

    probability: float
    standard_error: float
    ci_low: float
    ci_high: float
    confidence: float
    ci_method: str
    n_evaluations: int
    n_nan_evaluations: int
    failures: FailureSamples


@dataclass(frozen=True, eq=False)
class SplittingResult(EstimateResult):
    """Failure probability estimate from multi-level splitting."""

    coefficient_of_variation: float
    reached_threshold: bool  # False when max_levels ran out or the risks stopped rising
    levels: tuple[LevelStats, ...]
    tail: tuple[TailPopulation, ...] = ()  # every population, for P[r >= t] at lower thresholds t

    def probability_at(self, threshold: float) -> float:
        """P[r >= threshold] for a threshold at most the run's: what a run to that threshold with the same seed gives."""
        return tail_probability(self.tail, threshold)


@dataclass(frozen=True, eq=False)
class TailPopulation:
    """One population of a splitting run: sampled above ``level`` (-inf for the i.i.d. first), ``factor`` the
    product of the conditional probabilities of the levels below, ``risks`` its N risks."""

    level: float
    factor: float
    risks: np.ndarray


def tail_probability(tail: tuple[TailPopulation, ...] | list, threshold: float) -> float:
    """factor × the fraction of risks >= threshold in the last population sampled strictly below ``threshold``: the
    estimate of a run to ``threshold`` (its levels and populations are the same up to there). Takes TailPopulations
    or their dicts (a stored campaign's result)."""
    populations = [p if isinstance(p, TailPopulation) else TailPopulation(float(p["level"]), float(p["factor"]), np.asarray(p["risks"], float))
                   for p in tail]
    below = [p for p in populations if p.level < threshold]
    if not below:
        raise ValueError(f"threshold {threshold} is at or below every level of the run")
    last = below[-1]
    return float(last.factor * np.mean(last.risks >= threshold))


@dataclass(frozen=True, eq=False)
class NaiveResult(EstimateResult):
    """Failure probability estimate from naive Monte Carlo."""

    n_failures: int


@dataclass(frozen=True)
class VisitedVertex:
    """One y examined by the failure search, with the continuous search's findings on it."""

    y: int
    vertex_risk: float
    n_failures: int
    probability: float  # P[r(X, y) >= threshold] from the inner splitting
    n_evaluations: int


@dataclass(frozen=True, eq=False)
class SearchResult:
    """Failure search over Y (thesis alg. 3) or its random-y baseline."""

    failures: FailureSamples
    visited: tuple[VisitedVertex, ...]
    n_evaluations: int
    n_nan_evaluations: int

    def n_distinct_failing_ys(self) -> int:
        return len(self.failures.distinct_ys())
