"""Multi-level splitting (thesis alg. 2 and 4) as an ask–tell object.

Levels are chosen online as the (1 - p0) quantile of the current population's risks,
and the last one is the threshold. The seeds (risk > level) start Markov chains on
p(x, y) 1(r > level) (`mcmc.LevelSetSampler`); every chain state, seed included, joins the next population
(Au & Beck 2001), so each level costs about N (1 - p0) evaluations per MCMC step kept.
Alg. 2's per-particle MCMC run of `iteration_limit` steps is `mcmc_steps_per_sample`.

X moves (`Prior.propose_move`: conditional sampling for a Gaussian, a folded random walk for
a box) are adapted as in aCS (Papaioannou et al. 2015): step sigma_j = min(lambda *
std_j(seeds in the prior's standardized unit), 1). After each
lockstep step with X moves, lambda <- lambda * exp((a - target_acceptance) / sqrt(i)), a
that step's X-move acceptance over the chains and i the step's number within the level,
capped where every sigma_j reaches 1; lambda carries over to the next level. Each step's kernel is reversible for the level's
target; like the level and the seeds' spread, lambda depends on the chains' past through
statistics pooled over all chains (an O(1 / chains) effect).

Estimator: each intermediate level Z_t is the k-th largest risk (k = round(N p0)); the k-1
particles strictly above it seed the chains, and the factor is (k-1)/N. Under exact
conditional sampling S(Z_t)/S(Z_{t-1}) ~ Beta(k, N-k+1), whose inverse has mean N/(k-1),
so this factor makes the product unbiased (with k/N it is biased by about (k/(k-1))^levels,
+6% at 7 levels). This is adaptive multilevel splitting with N-k+1 particles killed per
level (Cerou & Guyader). The last factor is #(r >= threshold)/N.

Error estimate (`CI_METHOD`): the larger of two estimates of the squared c.o.v.
- Au & Beck (2001): sum over levels of (1 - p_t) / (N p_t) * (1 + gamma_t), gamma_t from
  the lag autocorrelations of the level indicator along the chains (chains of unequal
  length allowed; gamma floored at 0). It ignores correlation between levels.
- Genealogy: every particle descends from one root in the i.i.d. first population; the
  relative error is approximately sum_t sum_j (1_j^t - p_t) / (N p_t), and grouping those
  terms by root gives independent summands whose squares add up (as in Chan & Lai's
  estimator for particle systems). It captures the correlation between levels.
The interval treats P_hat as log-normal with mean P and that c.o.v.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

from services.risk.empirical import EmpiricalSet, YProposal
from services.risk.evaluation import EvaluationRequest, FailureLog, PendingRequest
from services.risk.mcmc import Candidates, LevelSetSampler
from services.risk.priors import Prior
from services.risk.results import LevelStats, SplittingResult, TailPopulation

CI_METHOD = "max(Au-Beck correlation-corrected c.o.v., genealogy c.o.v.), log-normal interval"


@dataclass(frozen=True)
class SplittingConfig:
    threshold: float
    samples_per_level: int = 1000  # N
    level_probability: float = 0.1  # p0: the fraction of each population kept as seeds
    max_levels: int = 30  # intermediate levels before giving up on reaching the threshold
    mcmc_steps_per_sample: int = 1
    y_move_probability: float = 0.5
    target_acceptance: float = 0.44
    initial_scaling: float = 0.6  # lambda at the first level (Papaioannou et al. 2015)
    confidence: float = 0.95

    def __post_init__(self) -> None:
        if not np.isfinite(self.threshold):
            raise ValueError(f"threshold must be finite, got {self.threshold}")
        if self.samples_per_level < 2:
            raise ValueError(f"samples_per_level must be at least 2, got {self.samples_per_level}")
        n_seeds = round(self.samples_per_level * self.level_probability)
        if not 1 <= n_seeds < self.samples_per_level:
            raise ValueError(
                f"level_probability * samples_per_level must round to 1..N-1, got {self.level_probability} * "
                f"{self.samples_per_level}"
            )
        if self.max_levels < 1:
            raise ValueError(f"max_levels must be at least 1, got {self.max_levels}")
        if self.mcmc_steps_per_sample < 1:
            raise ValueError(f"mcmc_steps_per_sample must be at least 1, got {self.mcmc_steps_per_sample}")
        if not 0.0 < self.target_acceptance < 1.0:
            raise ValueError(f"target_acceptance must be in (0, 1), got {self.target_acceptance}")
        if self.initial_scaling <= 0:
            raise ValueError(f"initial_scaling must be positive, got {self.initial_scaling}")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must be in (0, 1), got {self.confidence}")


@dataclass(frozen=True, eq=False)
class YSpace:
    """The empirical part of the input: Y with its uniform prior and the proposal used in Y."""

    empirical: EmpiricalSet
    proposal: YProposal


def correlation_factor(indicators: np.ndarray, valid: np.ndarray) -> float:
    """Au & Beck gamma for indicators laid out as (chain, position), valid marking real states.

    gamma = 2 sum_k (n_pairs(k) / N) rho(k), rho the lag-k autocorrelation pooled over chains;
    floored at 0.
    """
    n = valid.sum()
    p = indicators[valid].mean()
    variance = p * (1.0 - p)
    if variance == 0.0:
        return 0.0
    gamma = 0.0
    for lag in range(1, indicators.shape[1]):
        pairs = valid[:, :-lag] & valid[:, lag:]
        n_pairs = pairs.sum()
        if n_pairs == 0:
            break
        covariance = (indicators[:, :-lag] * indicators[:, lag:])[pairs].mean() - p * p
        gamma += 2.0 * (n_pairs / n) * covariance / variance
    return max(gamma, 0.0)


@dataclass(frozen=True, eq=False)
class _Population:
    """The N particles of one level, each with the chain it came from, its position along
    that chain, and its root: the index of its ancestor in the initial i.i.d. population."""

    xs: np.ndarray
    ys: np.ndarray
    risks: np.ndarray
    chain: np.ndarray
    position: np.ndarray
    root: np.ndarray

    def hits(self, level: float, final: bool) -> np.ndarray:
        return self.risks >= level if final else self.risks > level


class _Phase(enum.Enum):
    INITIAL = "initial"
    CHAINS = "chains"
    DONE = "done"


class MultilevelSplitting:
    """Estimate P[r(X, Y) >= threshold] under p_x(x) p_y(y), by ask–tell.

    x_prior None means no continuous input (xs have 0 columns); y_space None means a
    single fixed y (`fixed_y`), as for the continuous search inside the failure search.
    """

    def __init__(
        self,
        config: SplittingConfig,
        x_prior: Prior | None,
        y_space: YSpace | None = None,
        *,
        seed: int,
        fixed_y: int = 0,
    ) -> None:
        self.config = config
        self._x_prior = x_prior
        self._y_space = y_space
        self._fixed_y = fixed_y
        self._dim = 0 if x_prior is None else x_prior.dim
        self._sampler = LevelSetSampler(x_prior, None if y_space is None else y_space.proposal, config.y_move_probability)
        self._rng = np.random.default_rng(seed)
        self._pending = PendingRequest()
        self._log = FailureLog(config.threshold, self._dim)
        self._phase = _Phase.INITIAL
        self._levels: list[LevelStats] = []
        self._root_contributions = np.zeros(config.samples_per_level)
        self._scaling = config.initial_scaling
        self._reached_threshold = True
        self._population: _Population | None = None
        self._population_moves = (np.nan, np.nan)  # (acceptance rate, lambda) that produced it
        self._tail: list[TailPopulation] = []

    # --- ask–tell -----------------------------------------------------------------
    def ask(self) -> EvaluationRequest | None:
        if self._pending.outstanding() is not None:
            raise RuntimeError("ask() called again before tell() answered the previous request")
        n = self.config.samples_per_level
        while self._phase is _Phase.CHAINS:
            if not np.any(self._samples_left > 0):
                self._close_population()
                continue
            active = self._samples_left > 0
            self._candidates = self._sampler.propose(
                self._rng, self._chain_x[active], self._chain_y[active], self._x_step_std()
            )
            if self._candidates.needs_evaluation.any():
                mask = self._candidates.needs_evaluation
                return self._pending.issue(EvaluationRequest(self._candidates.xs[mask], self._candidates.ys[mask]))
            self._step_chains(np.empty(0))
        if self._phase is _Phase.INITIAL:
            xs = np.empty((n, 0)) if self._x_prior is None else self._x_prior.sample(self._rng, n)
            ys = np.full(n, self._fixed_y) if self._y_space is None else self._y_space.empirical.sample(self._rng, n)
            return self._pending.issue(EvaluationRequest(xs, ys))
        return None

    def levels_so_far(self) -> tuple[LevelStats, ...]:
        """The levels closed so far (for progress reports while running)."""
        return tuple(self._levels)

    def tell(self, risks: np.ndarray) -> None:
        request = self._pending.take()
        values = self._log.record(request, risks)
        if self._phase is _Phase.INITIAL:
            n = len(values)
            first = np.arange(n)
            self._population = _Population(request.xs, request.ys, values, first, np.zeros(n, int), first)
            self._next_level()
        else:
            self._step_chains(values)

    def result(self) -> SplittingResult:
        if self._phase is not _Phase.DONE:
            raise RuntimeError("result() called before the algorithm finished (ask() has not returned None)")
        probability = float(np.prod([level.conditional_probability for level in self._levels]))
        cov2 = self._squared_cov()
        if probability > 0.0:
            z = norm.ppf(0.5 + self.config.confidence / 2.0)
            log_std = np.sqrt(np.log1p(cov2))
            centre = probability * np.exp(0.5 * log_std**2)
            ci = (centre * np.exp(-z * log_std), centre * np.exp(z * log_std))
        else:
            above = float(np.prod([level.conditional_probability for level in self._levels[:-1]]))
            alpha = 1.0 - self.config.confidence
            ci = (0.0, above * (1.0 - (alpha / 2.0) ** (1.0 / self.config.samples_per_level)))
        cov = float(np.sqrt(cov2))
        return SplittingResult(
            probability=probability,
            coefficient_of_variation=cov,
            standard_error=probability * cov,
            ci_low=float(ci[0]),
            ci_high=float(ci[1]),
            confidence=self.config.confidence,
            ci_method=CI_METHOD,
            n_evaluations=self._log.n_evaluations,
            n_nan_evaluations=self._log.n_nan_evaluations,
            reached_threshold=self._reached_threshold,
            levels=tuple(self._levels),
            failures=self._log.samples(),
            tail=tuple(self._tail),
        )

    def _squared_cov(self) -> float:
        au_beck = sum(level.coefficient_of_variation**2 for level in self._levels)
        genealogy = float(np.sum(self._root_contributions**2))
        return max(au_beck, genealogy)

    # --- levels ---------------------------------------------------------------------
    def _choose_level(self, risks: np.ndarray) -> float | None:
        """The next level: the k-th largest risk, k = round(N p0). None when no particle lies
        strictly above it while it is below the threshold (risks tied at their maximum)."""
        n_seeds = round(len(risks) * self.config.level_probability)
        level = float(np.sort(risks)[::-1][n_seeds - 1])
        if level < self.config.threshold and not np.any(risks > level):
            return None
        return level

    def _add_level(self, level: float, final: bool) -> None:
        population = self._population
        hits = population.hits(level, final)
        n = len(hits)
        p = hits.mean()
        indicators = np.zeros((population.chain.max() + 1, population.position.max() + 1))
        valid = np.zeros(indicators.shape, dtype=bool)
        indicators[population.chain, population.position] = hits
        valid[population.chain, population.position] = True
        gamma = correlation_factor(indicators, valid)
        cov = np.sqrt((1.0 - p) / (n * p) * (1.0 + gamma)) if p > 0 else np.inf
        if p > 0:
            np.add.at(self._root_contributions, population.root, (hits - p) / (n * p))
        acceptance, scaling = self._population_moves
        self._levels.append(LevelStats(float(level), float(p), n, float(gamma), float(cov), acceptance, scaling))

    def _next_level(self) -> None:
        conditioned_on = self._level if self._levels else -np.inf
        factor = float(np.prod([lv.conditional_probability for lv in self._levels]))
        self._tail.append(TailPopulation(conditioned_on, factor, self._population.risks.copy()))
        level = self._choose_level(self._population.risks)
        if level is None or level >= self.config.threshold or len(self._levels) >= self.config.max_levels:
            self._reached_threshold = level is not None and level >= self.config.threshold
            self._add_level(self.config.threshold, final=True)
            self._phase = _Phase.DONE
            return
        self._add_level(level, final=False)
        self._start_chains(level)

    def _start_chains(self, level: float) -> None:
        population = self._population
        seeds = np.flatnonzero(population.hits(level, final=False))
        n_chains = len(seeds)
        lengths = np.full(n_chains, self.config.samples_per_level // n_chains)
        extra = self.config.samples_per_level - lengths.sum()
        lengths[self._rng.choice(n_chains, size=extra, replace=False)] += 1
        self._phase = _Phase.CHAINS
        self._level = level
        self._chain_x, self._chain_y = population.xs[seeds], population.ys[seeds]
        self._chain_r, self._chain_root = population.risks[seeds], population.root[seeds]
        self._samples_left = lengths - 1  # the seed is each chain's first state
        self._substep = 0
        self._x_moves = 0
        self._x_accepted = 0
        self._level_scaling = self._scaling
        self._adaptations = 0
        spread = np.zeros(self._dim)
        if self._x_prior is not None and n_chains > 1:
            spread = self._x_prior.standardize(self._chain_x).std(axis=0, ddof=1)
        self._seed_spread = np.where(spread > 0, spread, 1.0)
        chains = np.arange(n_chains)
        self._record = [(self._chain_x, self._chain_y, self._chain_r, chains, np.zeros(n_chains, int), self._chain_root)]

    def _x_step_std(self) -> np.ndarray:
        """sigma_j = min(lambda * std_j(standardized seeds), 1)."""
        return np.minimum(self._scaling * self._seed_spread, 1.0)

    def _step_chains(self, candidate_risks: np.ndarray) -> None:
        active = self._samples_left > 0
        candidates: Candidates = self._candidates
        xs, ys, risks, moved = self._sampler.accept(
            self._chain_x[active], self._chain_y[active], self._chain_r[active], candidates, candidate_risks, self._level
        )
        x_moves, x_accepted = int(candidates.is_x_move.sum()), int((moved & candidates.is_x_move).sum())
        self._x_moves += x_moves
        self._x_accepted += x_accepted
        if x_moves:
            self._adaptations += 1
            step = np.exp((x_accepted / x_moves - self.config.target_acceptance) / np.sqrt(self._adaptations))
            self._scaling = min(self._scaling * step, 1.0 / self._seed_spread.min())  # beyond it, every sigma_j is 1
        self._chain_x[active], self._chain_y[active], self._chain_r[active] = xs, ys, risks
        self._substep += 1
        if self._substep % self.config.mcmc_steps_per_sample:
            return
        chains = np.flatnonzero(active)
        position = np.full(len(chains), self._substep // self.config.mcmc_steps_per_sample)
        self._record.append((xs, ys, risks, chains, position, self._chain_root[active]))
        self._samples_left[active] -= 1

    def _close_population(self) -> None:
        self._population = _Population(*(np.concatenate(parts) for parts in zip(*self._record)))
        acceptance = self._x_accepted / self._x_moves if self._x_moves else np.nan
        self._population_moves = (acceptance, self._level_scaling)
        self._next_level()
