"""How the algorithms get risks: batches asked for and told back (ask–tell).

Each algorithm is an object whose `ask()` returns the next batch of (x, y) points to
evaluate, or None when it is done, and whose `tell(risks)` takes their risks. All its
randomness comes from its own seeded generator, so the sequence of batches is a
function of the seed and of the risks told: replaying stored risks into a fresh object
with the same seed reproduces the run exactly. `run` drives one with a risk function
in-process; a campaign service can instead store each batch's risks before telling.

NaN policy: a NaN risk means the evaluation itself failed (e.g. a diverged simulation).
It is counted in `n_nan_evaluations`, treated as +inf (a failure at every level, the
conservative choice), and listed among the failing samples. It is never dropped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np

from services.risk.results import FailureSamples

ResultT = TypeVar("ResultT", covariant=True)


@dataclass(frozen=True, eq=False)
class EvaluationRequest:
    """A batch of points to evaluate: xs (n, d) continuous inputs, ys (n,) indices into Y."""

    xs: np.ndarray
    ys: np.ndarray

    def __len__(self) -> int:
        return len(self.ys)


class RiskFunction(Protocol):
    """Vectorised risk r(x, y): xs (n, d), ys (n,) int -> risks (n,). Higher is riskier."""

    def __call__(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray: ...


class AskTellAlgorithm(Protocol[ResultT]):
    def ask(self) -> EvaluationRequest | None: ...

    def tell(self, risks: np.ndarray) -> None: ...

    def result(self) -> ResultT: ...


def run(algorithm: AskTellAlgorithm[ResultT], risk: RiskFunction) -> ResultT:
    """Drive an ask–tell algorithm to completion with an in-process risk function."""
    while (request := algorithm.ask()) is not None:
        algorithm.tell(risk(request.xs, request.ys))
    return algorithm.result()


def checked_risks(risks: np.ndarray, n_expected: int) -> tuple[np.ndarray, int]:
    """Validate told risks and apply the NaN policy: returns (risks with NaN -> +inf, NaN count)."""
    values = np.asarray(risks, dtype=float)
    if values.shape != (n_expected,):
        raise ValueError(f"risks must have shape ({n_expected},) to match the request, got {values.shape}")
    nan = np.isnan(values)
    return np.where(nan, np.inf, values), int(nan.sum())


class PendingRequest:
    """Guards the ask–tell protocol: one outstanding request at a time."""

    def __init__(self) -> None:
        self._request: EvaluationRequest | None = None

    def issue(self, request: EvaluationRequest) -> EvaluationRequest:
        if self._request is not None:
            raise RuntimeError("ask() called again before tell() answered the previous request")
        self._request = request
        return request

    def outstanding(self) -> EvaluationRequest | None:
        return self._request

    def take(self) -> EvaluationRequest:
        if self._request is None:
            raise RuntimeError("tell() called without an outstanding request from ask()")
        request, self._request = self._request, None
        return request


class FailureLog:
    """Collects every evaluated point whose risk reaches the threshold, and evaluation counts."""

    def __init__(self, threshold: float, dim: int) -> None:
        self.threshold = threshold
        self.n_evaluations = 0
        self.n_nan_evaluations = 0
        self.n_failures = 0
        self._xs: list[np.ndarray] = [np.empty((0, dim))]
        self._ys: list[np.ndarray] = [np.empty(0, dtype=int)]
        self._risks: list[np.ndarray] = [np.empty(0)]

    def record(self, request: EvaluationRequest, risks: np.ndarray) -> np.ndarray:
        """Count and log a told batch; returns the risks after the NaN policy."""
        values, n_nan = checked_risks(risks, len(request))
        self.n_evaluations += len(request)
        self.n_nan_evaluations += n_nan
        failing = values >= self.threshold
        self.n_failures += int(failing.sum())
        self._xs.append(request.xs[failing])
        self._ys.append(request.ys[failing])
        self._risks.append(values[failing])
        return values

    def samples(self) -> FailureSamples:
        return FailureSamples(np.concatenate(self._xs), np.concatenate(self._ys), np.concatenate(self._risks))
