"""Naive Monte Carlo estimate of P[r(X, Y) >= threshold], by ask–tell, with a binomial CI."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest

from services.risk.empirical import EmpiricalSet
from services.risk.evaluation import EvaluationRequest, FailureLog, PendingRequest
from services.risk.priors import Prior
from services.risk.results import NaiveResult


class BinomialInterval(enum.Enum):
    WILSON = "wilson"
    CLOPPER_PEARSON = "exact"  # scipy's name for Clopper–Pearson


@dataclass(frozen=True)
class NaiveConfig:
    threshold: float
    n_samples: int
    batch_size: int = 1000
    interval: BinomialInterval = BinomialInterval.WILSON
    confidence: float = 0.95
    stop_failures: int = 0  # stop at a batch's end once this many failures are found (0: run n_samples)
    stop_relative_half_width: float = 0.0  # ... or once the interval's half-width is at most this fraction of the
    # estimate (0: never); the thesis's rule for table 8.2 is 100 failures

    def __post_init__(self) -> None:
        if not np.isfinite(self.threshold):
            raise ValueError(f"threshold must be finite, got {self.threshold}")
        if self.n_samples < 1:
            raise ValueError(f"n_samples must be at least 1, got {self.n_samples}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {self.batch_size}")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {self.confidence}")
        if self.stop_failures < 0 or not 0.0 <= self.stop_relative_half_width < 1.0:
            raise ValueError(f"stop_failures must be >= 0 and stop_relative_half_width in [0, 1), got "
                             f"{self.stop_failures} and {self.stop_relative_half_width}")


class NaiveMonteCarlo:
    """i.i.d. samples from p_x(x) p_y(y); the estimate is the failing fraction.

    x_prior None means no continuous input; y_set None means the single y `fixed_y`.
    """

    def __init__(
        self,
        config: NaiveConfig,
        x_prior: Prior | None,
        y_set: EmpiricalSet | None = None,
        *,
        seed: int,
        fixed_y: int = 0,
    ) -> None:
        self.config = config
        self._x_prior = x_prior
        self._y_set = y_set
        self._fixed_y = fixed_y
        self._rng = np.random.default_rng(seed)
        self._pending = PendingRequest()
        self._log = FailureLog(config.threshold, 0 if x_prior is None else x_prior.dim)

    def ask(self) -> EvaluationRequest | None:
        n = min(self.config.batch_size, self.config.n_samples - self._log.n_evaluations)
        if n <= 0 or self.stopped():
            return None
        xs = np.empty((n, 0)) if self._x_prior is None else self._x_prior.sample(self._rng, n)
        ys = np.full(n, self._fixed_y) if self._y_set is None else self._y_set.sample(self._rng, n)
        return self._pending.issue(EvaluationRequest(xs, ys))

    def tell(self, risks: np.ndarray) -> None:
        self._log.record(self._pending.take(), risks)

    def counts(self) -> tuple[int, int]:
        """(evaluations, failures) so far."""
        return self._log.n_evaluations, self._log.n_failures

    def stopped(self) -> bool:
        """Whether a stopping rule of the config holds on the batches told so far."""
        n, k = self.counts()
        if self.config.stop_failures and k >= self.config.stop_failures:
            return True
        if self.config.stop_relative_half_width and k:
            low, high = self._interval(k, n)
            return (high - low) / 2 <= self.config.stop_relative_half_width * k / n
        return False

    def _interval(self, k: int, n: int) -> tuple[float, float]:
        ci = binomtest(k, n).proportion_ci(confidence_level=self.config.confidence, method=self.config.interval.value)
        return float(ci.low), float(ci.high)

    def result(self) -> NaiveResult:
        n = self._log.n_evaluations
        if (n < self.config.n_samples and not self.stopped()) or self._pending.outstanding() is not None:
            raise RuntimeError("result() called before the algorithm finished (ask() has not returned None)")
        failures = self._log.samples()
        k = len(failures)
        p = k / n
        ci_low, ci_high = self._interval(k, n)
        return NaiveResult(
            probability=p,
            n_failures=k,
            standard_error=float(np.sqrt(p * (1.0 - p) / n)),
            ci_low=ci_low,
            ci_high=ci_high,
            confidence=self.config.confidence,
            ci_method=f"binomial, {self.config.interval.name.lower().replace('_', '-')}",
            n_evaluations=n,
            n_nan_evaluations=self._log.n_nan_evaluations,
            failures=failures,
        )
