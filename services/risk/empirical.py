"""The empirical space Y: M samples under a uniform prior, a kNN graph over an embedding
of them, and the proposals in Y that the samplers use.

Samples are referred to by index 0..M-1; the risk function maps an index to its item.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from sklearn.neighbors import kneighbors_graph


@dataclass(frozen=True)
class EmpiricalSet:
    """Y = {y_0, ..., y_{size-1}} with the uniform prior p_y(y_i) = 1/size (thesis eq. 7.4)."""

    size: int

    def __post_init__(self) -> None:
        if self.size < 1:
            raise ValueError(f"size must be at least 1, got {self.size}")

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """n indices drawn uniformly, shape (n,)."""
        return rng.integers(0, self.size, size=n)


@dataclass(frozen=True, eq=False)
class KnnGraph:
    """Undirected k-nearest-neighbour graph over Y, without self-loops.

    i and j are adjacent when either is among the other's k nearest neighbours, so
    degrees differ between vertices (at least k each).
    """

    adjacency: scipy.sparse.csr_array

    @classmethod
    def from_embedding(cls, embedding: np.ndarray, k: int) -> KnnGraph:
        """Build the graph from an (M, n_z) embedding with Euclidean distance (scikit-learn)."""
        points = np.asarray(embedding, dtype=float)
        if points.ndim != 2 or points.shape[0] < 2:
            raise ValueError(f"embedding must have shape (M, n_z) with M >= 2, got {points.shape}")
        if not 1 <= k < points.shape[0]:
            raise ValueError(f"k must be in [1, M-1] = [1, {points.shape[0] - 1}], got {k}")
        directed = kneighbors_graph(points, n_neighbors=k, mode="connectivity", include_self=False)
        directed = scipy.sparse.csr_array(directed)
        directed.setdiag(0)
        undirected = (directed + directed.T) > 0
        return cls(scipy.sparse.csr_array(undirected, dtype=np.int8))

    @property
    def size(self) -> int:
        return self.adjacency.shape[0]

    @property
    def degrees(self) -> np.ndarray:
        return np.diff(self.adjacency.indptr)

    def neighbors(self, i: int) -> np.ndarray:
        """Indices adjacent to vertex i, sorted."""
        return self.adjacency.indices[self.adjacency.indptr[i] : self.adjacency.indptr[i + 1]]

    def n_components(self) -> int:
        return scipy.sparse.csgraph.connected_components(self.adjacency, directed=False)[0]


class YProposal(Protocol):
    """A proposal q(y' | y) over the indices of Y."""

    def propose(self, rng: np.random.Generator, ys: np.ndarray) -> np.ndarray:
        """One candidate per current index, shape (n,)."""
        ...

    def log_ratio(self, ys_new: np.ndarray, ys_old: np.ndarray) -> np.ndarray:
        """log q(y_old | y_new) - log q(y_new | y_old), the Hastings correction, shape (n,)."""
        ...


@dataclass(frozen=True)
class UniformProposal:
    """Independent uniform proposal over Y: the random-y baseline. Symmetric."""

    size: int

    def propose(self, rng: np.random.Generator, ys: np.ndarray) -> np.ndarray:
        return rng.integers(0, self.size, size=len(ys))

    def log_ratio(self, ys_new: np.ndarray, ys_old: np.ndarray) -> np.ndarray:
        return np.zeros(len(ys_new))


@dataclass(frozen=True, eq=False)
class GraphProposal:
    """Graph proposal of thesis eq. 7.7, optionally blended with the uniform proposal.

    q(j | i) = (1 - uniform_weight) * 1(j in N(i)) / |N(i)| + uniform_weight / M.
    Degrees differ in a kNN graph, so q is not symmetric: `log_ratio` gives the exact
    Hastings correction. A positive uniform_weight keeps the chain irreducible when
    the graph has several connected components.
    """

    graph: KnnGraph
    uniform_weight: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.uniform_weight <= 1.0:
            raise ValueError(f"uniform_weight must be in [0, 1], got {self.uniform_weight}")

    def propose(self, rng: np.random.Generator, ys: np.ndarray) -> np.ndarray:
        ys = np.asarray(ys, dtype=int)
        degrees = self.graph.degrees[ys]
        offsets = np.floor(rng.random(len(ys)) * degrees).astype(int)
        along_edge = self.graph.adjacency.indices[self.graph.adjacency.indptr[ys] + offsets]
        uniform = rng.integers(0, self.graph.size, size=len(ys))
        use_uniform = rng.random(len(ys)) < self.uniform_weight
        return np.where(use_uniform, uniform, along_edge)

    def log_prob(self, ys_to: np.ndarray, ys_from: np.ndarray) -> np.ndarray:
        """log q(ys_to | ys_from), shape (n,)."""
        ys_to, ys_from = np.asarray(ys_to, dtype=int), np.asarray(ys_from, dtype=int)
        adjacent = np.asarray(self.graph.adjacency[ys_from, ys_to]).ravel() > 0
        with np.errstate(divide="ignore"):
            return np.log(
                (1.0 - self.uniform_weight) * adjacent / self.graph.degrees[ys_from]
                + self.uniform_weight / self.graph.size
            )

    def log_ratio(self, ys_new: np.ndarray, ys_old: np.ndarray) -> np.ndarray:
        return self.log_prob(ys_old, ys_new) - self.log_prob(ys_new, ys_old)
