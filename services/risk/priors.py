"""Priors over the continuous input space X.

Every prior here has independent coordinates, so it factors into one marginal per
coordinate, and it proposes the candidate moves of `mcmc.py` itself: a kernel reversible for
the prior, coordinate by coordinate, with steps in the prior's own unit. A correlated
Gaussian belongs in the risk function, as a linear map applied to standard normal coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, Sequence

import numpy as np

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)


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

    def standardize(self, xs: np.ndarray) -> np.ndarray:
        """Coordinates in the prior's own unit, shape (n, dim): the unit of `propose_move`'s steps."""
        ...

    def propose_move(self, rng: np.random.Generator, xs: np.ndarray, step_std: np.ndarray) -> np.ndarray:
        """One candidate per row, shape (n, dim), from a kernel reversible for the prior; step_std
        (dim,) in (0, 1] is each coordinate's step in the standardized unit."""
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

    def standardize(self, xs: np.ndarray) -> np.ndarray:
        """(x - low) / (high - low): the box as the unit cube."""
        return (_check_points(xs, self.dim) - self.low) / (self.high - self.low)

    def propose_move(self, rng: np.random.Generator, xs: np.ndarray, step_std: np.ndarray) -> np.ndarray:
        """Gaussian random walk on the unit cube, folded back at the faces: the folded step is
        symmetric, so reversible for the uniform, and it never leaves the box."""
        z = np.abs(self.standardize(xs) + step_std * rng.standard_normal(xs.shape)) % 2.0
        return self.low + (self.high - self.low) * np.where(z > 1.0, 2.0 - z, z)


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

    def standardize(self, xs: np.ndarray) -> np.ndarray:
        """(x - mean) / std: standard normal coordinates."""
        return (_check_points(xs, self.dim) - self.mean) / self.std

    def propose_move(self, rng: np.random.Generator, xs: np.ndarray, step_std: np.ndarray) -> np.ndarray:
        """Conditional sampling (Papaioannou et al. 2015; preconditioned Crank–Nicolson): in
        standard coordinates v = sqrt(1 - s^2) u + s N(0, 1), an AR(1) step reversible for N(0, 1)."""
        u = self.standardize(xs)
        return self.mean + self.std * (np.sqrt(1.0 - step_std**2) * u + step_std * rng.standard_normal(u.shape))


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
        return self._per_part(lambda part, columns: part.coordinate_log_density(xs[:, columns]), xs)

    def standardize(self, xs: np.ndarray) -> np.ndarray:
        return self._per_part(lambda part, columns: part.standardize(xs[:, columns]), xs)

    def propose_move(self, rng: np.random.Generator, xs: np.ndarray, step_std: np.ndarray) -> np.ndarray:
        return self._per_part(lambda part, columns: part.propose_move(rng, xs[:, columns], step_std[columns]), xs)

    def _per_part(self, apply, xs: np.ndarray) -> np.ndarray:
        """apply(part, its columns) for each part, stacked back along the coordinates."""
        _check_points(xs, self.dim)
        bounds = np.cumsum([0] + [part.dim for part in self.parts])
        return np.concatenate([apply(part, slice(a, b)) for part, a, b in zip(self.parts, bounds[:-1], bounds[1:])], axis=1)
