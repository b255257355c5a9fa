"""Analytic test problems with known failure probability, in a registry of named factories.

Risk convention everywhere: failure is r(x, y) >= threshold.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.integrate import quad
from scipy.stats import norm

from services.risk.evaluation import RiskFunction
from services.risk.priors import BoxUniform, Gaussian, Prior, ProductPrior


@dataclass(frozen=True, eq=False)
class AnalyticProblem:
    name: str
    x_prior: Prior
    risk: RiskFunction
    threshold: float
    exact_probability: float
    y_embedding: np.ndarray | None = None  # (M, n_z) for problems with an empirical Y


@dataclass(frozen=True, eq=False)
class _LinearRisk:
    direction: np.ndarray  # unit vector

    def __call__(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        return xs @ self.direction


def linear(dim: int, beta: float) -> AnalyticProblem:
    """r(x) = sum(x) / sqrt(d) under N(0, I_d), threshold beta: P = Phi(-beta)."""
    if dim < 1:
        raise ValueError(f"dim must be at least 1, got {dim}")
    return AnalyticProblem(
        f"linear d={dim} beta={beta:.4g}",
        Gaussian.standard(dim),
        _LinearRisk(np.full(dim, 1.0 / np.sqrt(dim))),
        beta,
        float(norm.sf(beta)),
    )


def _four_branch_risk(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    x1, x2 = xs[:, 0], xs[:, 1]
    curved = 3.0 + 0.1 * (x1 - x2) ** 2
    along = (x1 + x2) / np.sqrt(2.0)
    k = 7.0 / np.sqrt(2.0)
    g = np.minimum.reduce([curved - along, curved + along, (x1 - x2) + k, (x2 - x1) + k])
    return -g


def four_branch() -> AnalyticProblem:
    """Four-branch series system (Waarts 2000), k = 7, failure g <= 0, in N(0, I_2).

    With u = (x1 + x2)/sqrt 2 and v = (x1 - x2)/sqrt 2 independent standard normal,
    no failure means |u| < 3 + 0.2 v^2 and |v| < 3.5, so
    P = 1 - int_{-3.5}^{3.5} phi(v) (2 Phi(3 + 0.2 v^2) - 1) dv = 2.2228e-3.
    """
    safe, _ = quad(lambda v: norm.pdf(v) * (2.0 * norm.cdf(3.0 + 0.2 * v * v) - 1.0), -3.5, 3.5, epsabs=1e-14)
    return AnalyticProblem("four-branch", Gaussian.standard(2), _four_branch_risk, 0.0, 1.0 - safe)


def _box_gaussian_risk(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    return xs[:, 1] + xs[:, 0]


def box_gaussian(beta: float) -> AnalyticProblem:
    """x0 ~ U[0, 1], x1 ~ N(0, 1), r = x1 + x0, threshold beta:
    P = int_0^1 Phi(u - beta) du."""
    prior = ProductPrior((BoxUniform([0.0], [1.0]), Gaussian([0.0], [1.0])))
    exact, _ = quad(lambda u: norm.sf(beta - u), 0.0, 1.0, epsabs=1e-16)
    return AnalyticProblem(f"box-gaussian beta={beta:.4g}", prior, _box_gaussian_risk, beta, exact)


@dataclass(frozen=True, eq=False)
class _ShiftedLinearRisk:
    direction: np.ndarray
    shifts: np.ndarray  # (M,)

    def __call__(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        return xs @ self.direction + self.shifts[ys]


def shifted_linear(dim: int, beta: float, n_items: int, seed: int) -> AnalyticProblem:
    """X ~ N(0, I_d) and Y of n_items with shifts s_y ~ U[-1, 1] (seeded): r = sum(x)/sqrt(d) + s_y.
    P = mean_y Phi(s_y - beta). The embedding of y is its shift, so the kNN graph joins
    items of similar risk."""
    shifts = np.random.default_rng(seed).uniform(-1.0, 1.0, size=n_items)
    return _shifted(f"shifted-linear d={dim} beta={beta:.4g} M={n_items}", dim, beta, shifts, shifts[:, None])


def _shifted(name: str, dim: int, beta: float, shifts: np.ndarray, embedding: np.ndarray) -> AnalyticProblem:
    """r = sum(x)/sqrt(d) + s_y under N(0, I_d), Y embedded by ``embedding``: P = mean_y Phi(s_y - beta)."""
    return AnalyticProblem(name, Gaussian.standard(dim), _ShiftedLinearRisk(np.full(dim, 1.0 / np.sqrt(dim)), shifts), beta,
                           float(np.mean(norm.sf(beta - shifts))), y_embedding=embedding)


def clustered_shifted_linear(dim: int, beta: float, n_items: int, n_clusters: int, seed: int) -> AnalyticProblem:
    """The shifted-linear problem with Y in ``n_clusters`` far-apart clusters, so that its kNN graph (k < the
    cluster size) has one component per cluster: the shifts of cluster c are uniform within 0.1 of its centre, the
    centres evenly spaced in [-1, 1]; the embedding puts the clusters 100 apart. P = mean_y Phi(s_y - beta)."""
    cluster = np.arange(n_items) % n_clusters
    shifts = np.linspace(-1.0, 1.0, n_clusters)[cluster] + np.random.default_rng(seed).uniform(-0.1, 0.1, size=n_items)
    return _shifted(f"clustered-shifted-linear d={dim} beta={beta:.4g} M={n_items} clusters={n_clusters}", dim, beta, shifts,
                    np.column_stack([100.0 * cluster, shifts]))


PROBLEMS: dict[str, Callable[[], AnalyticProblem]] = {
    "linear-d2-b3": lambda: linear(2, 3.0),
    "linear-d2-b5": lambda: linear(2, 5.0),
    "linear-d10-b5": lambda: linear(10, 5.0),
    "linear-d100-p1e-6": lambda: linear(100, float(norm.isf(1.017e-6))),
    "linear-d100-b5": lambda: linear(100, 5.0),
    "four-branch": four_branch,
    "box-gaussian-b3": lambda: box_gaussian(3.0),
    "shifted-linear-d2-b4": lambda: shifted_linear(2, 4.0, 200, seed=0),
    "shifted-linear-d10-b5": lambda: shifted_linear(10, 5.0, 200, seed=0),
    "clustered-shifted-linear-d2-b4": lambda: clustered_shifted_linear(2, 4.0, 200, 4, seed=0),
}


def make_problem(name: str) -> AnalyticProblem:
    """The registered problem called name; ValueError lists the known names otherwise."""
    if name not in PROBLEMS:
        raise ValueError(f"unknown problem {name!r}; known problems: {', '.join(PROBLEMS)}")
    return PROBLEMS[name]()
