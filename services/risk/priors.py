"""Priors over the continuous input space X.

Every prior here has independent coordinates, so it factors into one marginal per
coordinate, and its isoprobabilistic transform u_j = Phi^-1(F_j(x_j)) maps it onto the
standard normal N(0, I): the space where `mcmc.py` moves X. A correlated Gaussian belongs
in the risk function, as a linear map applied to standard normal coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np
from scipy.special import ndtr, ndtri

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)
_TINY = np.finfo(float).tiny  # keeps Phi^-1 finite (|u| <= 37.5) on a box's faces


class Prior(Protocol):
    """A density over R^dim with independent coordinates that can be sampled."""

    @property
    def dim(self) -> int: ...

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Draw n points, shape (n, dim)."""
        ...

    def coordinate_log_density(self, xs: np.ndarray) -> np.ndarray:
        """Log density of each coordinate's marginal, shape (n, dim); -inf outside the support."""
        ...

    def to_standard_normal(self, xs: np.ndarray) -> np.ndarray:
        """u = Phi^-1(F(x)) per coordinate, shape (n, dim): N(0, I) when x is drawn from the prior."""
        ...

    def from_standard_normal(self, us: np.ndarray) -> np.ndarray:
        """The inverse map x = F^-1(Phi(u)), shape (n, dim)."""
        ...


def log_density(prior: Prior, xs: np.ndarray) -> np.ndarray:
    """Joint log density of each row of xs, shape (n,); -inf outside the support."""
    return prior.coordinate_log_density(xs).sum(axis=1)


def _as_vector(name: str, value: Sequence[float] | np.ndarray) -> np.ndarray:
    vector = np.atleast_1d(np.asarray(value, dtype=float))
    if vector.ndim != 1 or vector.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-d array, got shape {vector.shape}")
    if not np.all(np.isfinite(vector)):
        raise ValueError(f"{name} must be finite, got {vector}")
    return vector


def _check_points(xs: np.ndarray, dim: int) -> np.ndarray:
    points = np.asarray(xs, dtype=float)
    if points.ndim != 2 or points.shape[1] != dim:
        raise ValueError(f"xs must have shape (n, {dim}), got {points.shape}")
    return points


@dataclass(frozen=True, eq=False)
class BoxUniform:
    """Uniform on the box [low, high] (per coordinate)."""

    low: np.ndarray
    high: np.ndarray

    def __post_init__(self) -> None:
        low, high = _as_vector("low", self.low), _as_vector("high", self.high)
        if low.shape != high.shape:
            raise ValueError(f"low and high must have the same shape, got {low.shape} and {high.shape}")
        if np.any(high <= low):
            raise ValueError(f"high must exceed low in every coordinate, got low={low}, high={high}")
        object.__setattr__(self, "low", low)
        object.__setattr__(self, "high", high)

    @property
    def dim(self) -> int:
        return self.low.size

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.uniform(self.low, self.high, size=(n, self.dim))

    def coordinate_log_density(self, xs: np.ndarray) -> np.ndarray:
        points = _check_points(xs, self.dim)
        inside = (points >= self.low) & (points <= self.high)
        return np.where(inside, -np.log(self.high - self.low), -np.inf)

    def to_standard_normal(self, xs: np.ndarray) -> np.ndarray:
        points = _check_points(xs, self.dim)
        width = self.high - self.low
        # each half from its own end, so that neither tail loses precision
        below = np.maximum((points - self.low) / width, _TINY)
        above = np.maximum((self.high - points) / width, _TINY)
        return np.where(below < 0.5, ndtri(below), -ndtri(above))

    def from_standard_normal(self, us: np.ndarray) -> np.ndarray:
        u = _check_points(us, self.dim)
        width = self.high - self.low
        return np.clip(np.where(u < 0, self.low + width * ndtr(u), self.high - width * ndtr(-u)), self.low, self.high)


@dataclass(frozen=True, eq=False)
class Gaussian:
    """Gaussian with independent coordinates: N(mean, diag(std**2))."""

    mean: np.ndarray
    std: np.ndarray

    def __post_init__(self) -> None:
        mean, std = _as_vector("mean", self.mean), _as_vector("std", self.std)
        if mean.shape != std.shape:
            raise ValueError(f"mean and std must have the same shape, got {mean.shape} and {std.shape}")
        if np.any(std <= 0):
            raise ValueError(f"std must be positive in every coordinate, got {std}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @classmethod
    def standard(cls, dim: int) -> Gaussian:
        """Standard normal N(0, I) in dim dimensions."""
        if dim < 1:
            raise ValueError(f"dim must be at least 1, got {dim}")
        return cls(np.zeros(dim), np.ones(dim))

    @property
    def dim(self) -> int:
        return self.mean.size

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return self.mean + self.std * rng.standard_normal((n, self.dim))

    def coordinate_log_density(self, xs: np.ndarray) -> np.ndarray:
        z = (_check_points(xs, self.dim) - self.mean) / self.std
        return -0.5 * z**2 - np.log(self.std) - _LOG_SQRT_2PI

    def to_standard_normal(self, xs: np.ndarray) -> np.ndarray:
        return (_check_points(xs, self.dim) - self.mean) / self.std

    def from_standard_normal(self, us: np.ndarray) -> np.ndarray:
        return self.mean + self.std * _check_points(us, self.dim)


@dataclass(frozen=True, eq=False)
class ProductPrior:
    """Independent priors stacked along the coordinates, in the order given."""

    parts: tuple[Prior, ...]

    def __post_init__(self) -> None:
        parts = tuple(self.parts)
        if not parts:
            raise ValueError("parts must hold at least one prior")
        object.__setattr__(self, "parts", parts)

    @property
    def dim(self) -> int:
        return sum(part.dim for part in self.parts)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return np.concatenate([part.sample(rng, n) for part in self.parts], axis=1)

    def coordinate_log_density(self, xs: np.ndarray) -> np.ndarray:
        return self._per_part("coordinate_log_density", xs)

    def to_standard_normal(self, xs: np.ndarray) -> np.ndarray:
        return self._per_part("to_standard_normal", xs)

    def from_standard_normal(self, us: np.ndarray) -> np.ndarray:
        return self._per_part("from_standard_normal", us)

    def _per_part(self, method: str, points: np.ndarray) -> np.ndarray:
        """Each part's `method` on its own columns, stacked back along the coordinates."""
        points = _check_points(points, self.dim)
        bounds = np.cumsum([0] + [part.dim for part in self.parts])
        return np.concatenate(
            [getattr(part, method)(points[:, a:b]) for part, a, b in zip(self.parts, bounds[:-1], bounds[1:])], axis=1
        )
