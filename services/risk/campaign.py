"""A campaign: one risk algorithm driven to completion, every evaluation stored before it counts.

The algorithm is an ask–tell object rebuilt from the stored config and seed. Each batch it
asks for gets the next evaluation indices; rollout seeds come from (campaign seed, index).
Risks already in the store are reused, the rest are evaluated (by the pool) and stored, and
then the whole batch is read back from the store and told. So a resumed campaign tells the
algorithm exactly the same risks in the same order, and ends bit-identical to an
uninterrupted run with the same seed.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable

import numpy as np
from tqdm import tqdm

from common.messages import CampaignProgress, EvaluateReply, EvaluateRequest
from services.risk.campaign_config import Algorithm, CampaignConfig, ConfigError, YProposalKind
from services.risk.empirical import GraphProposal, KnnGraph, UniformProposal
from services.risk.naive import NaiveConfig, NaiveMonteCarlo
from services.risk.scenarios import Scenario, make_scenario
from services.risk.search import FailureSearch, SearchConfig
from services.risk.splitting import MultilevelSplitting, SplittingConfig, YSpace
from services.risk.store import Store


def rollout_seeds(campaign_seed: int, indices: np.ndarray) -> np.ndarray:
    """The seed of evaluation ``index`` of a campaign, in [0, 2**63): a function of both only."""
    return np.array([np.random.SeedSequence([campaign_seed, int(i)]).generate_state(1, np.uint64)[0] >> np.uint64(1)
                     for i in indices], dtype=np.int64)


def threshold_of(config: CampaignConfig, scenario: Scenario) -> float:
    """Failure is r >= this: the config's threshold, else the scenario's."""
    return scenario.threshold if np.isnan(config.threshold) else config.threshold


def build_algorithm(config: CampaignConfig, scenario: Scenario):
    """The ask–tell object of a config; a library-level refusal is a ConfigError."""
    sp = config.splitting
    threshold = threshold_of(config, scenario)
    try:
        splitting = SplittingConfig(threshold, sp.samples_per_level, sp.level_probability, sp.max_levels,
                                    sp.mcmc_steps_per_sample, sp.y_move_probability)
        if config.algorithm is Algorithm.NAIVE:
            na = config.naive
            naive = NaiveConfig(threshold, config.budget, na.check_every if na.stops_early else max(config.batch_size, 1000),
                                na.interval, stop_failures=na.stop_failures, stop_relative_half_width=na.stop_half_width)
            return NaiveMonteCarlo(naive, scenario.x_prior, scenario.y_set, seed=config.seed)
        graph = None if scenario.y_embedding is None else KnnGraph.from_embedding(scenario.y_embedding, config.search.k)
        if config.algorithm is Algorithm.SPLITTING:
            y_space = None
            if scenario.y_set is not None:
                y_space = YSpace(scenario.y_set, UniformProposal(scenario.y_set.size) if sp.y_proposal is YProposalKind.UNIFORM
                                 else GraphProposal(graph, sp.graph_uniform_weight))
            return MultilevelSplitting(splitting, scenario.x_prior, y_space, seed=config.seed)
        if scenario.y_set is None:
            raise ConfigError(f"algorithm 'search' needs a scenario with an empirical Y; {config.scenario} has none")
        se = config.search
        inner = dataclasses.replace(splitting, samples_per_level=se.samples_per_level)
        search = SearchConfig(config.budget, inner, se.vertex_risk, se.expansion, se.exploration_probability)
        return FailureSearch(search, scenario.x_prior, scenario.y_set, graph, seed=config.seed)
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(f"{config.algorithm.value}: {exc}") from None


class CampaignStopped(KeyboardInterrupt):
    """A stop asked for (Ctrl-C): raised once what was evaluated so far is stored."""


class Campaign:
    """Runs (or resumes) one stored campaign through a pool; publishes progress after each batch. ``stop``: polled
    after each stored reply and before each batch; once true, the run raises ``CampaignStopped`` (what is stored
    stays: a resume goes on from there)."""

    def __init__(self, store: Store, campaign_id: str, config: CampaignConfig, pool,
                 publish: Callable[[CampaignProgress], None] | None = None, show_progress: bool = True,
                 stop: Callable[[], bool] = lambda: False):
        self.store, self.id, self.config, self.pool, self.stop = store, campaign_id, config, pool, stop
        self.scenario = make_scenario(config.scenario)
        self.algorithm = build_algorithm(config, self.scenario)
        self.publish = publish or (lambda _p: None)
        self.show_progress = show_progress
        self.n_evaluations = 0
        self.n_nan = 0
        self.reused = 0  # evaluations found in the store (a resume)
        self._bar = tqdm(disable=True)  # run() shows its own

    def run(self) -> dict:
        # naive and search keep to the budget themselves; splitting runs until the threshold, capped here
        splitting = self.config.algorithm is Algorithm.SPLITTING
        cap = self.config.budget if splitting else np.inf
        self._bar = bar = tqdm(total=None if splitting else self.config.budget, desc=f"campaign {self.id}", unit="eval",
                               disable=not self.show_progress, initial=0)
        status = "done"
        self.store.claim(self.id)
        try:
            while (request := self.algorithm.ask()) is not None:
                self._stop_if_asked()
                if self.n_evaluations + len(request) > cap:
                    status = "budget exhausted"
                    break
                risks = self._risks(request.xs, request.ys)
                self.algorithm.tell(risks)
                self.n_evaluations += len(risks)
                self.n_nan += int(np.isnan(risks).sum())
                stage, estimate = progress_of(self.algorithm)
                bar.set_postfix_str(f"{stage}, estimate {estimate:.3g}" if estimate is not None else stage)
                self.publish(CampaignProgress(self.id, "running", self.n_evaluations, self.n_nan, stage, estimate))
        except BaseException:  # Ctrl-C, a lost stack: the store says so (a SIGKILL shows as `interrupted` by its owner)
            self.store.set_status(self.id, "interrupted")
            raise
        finally:
            bar.close()
        result = summary(self.algorithm, status, self.n_evaluations)
        self.store.set_status(self.id, status, result)
        self.publish(CampaignProgress(self.id, status, self.n_evaluations, self.n_nan, "", result.get("probability")))
        return result

    def _risks(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        first, n = self.n_evaluations, len(ys)
        _, stored = self.store.risks(self.id, first, n)
        self.reused += int(stored.sum())
        self._bar.update(int(stored.sum()))
        if not stored.all():
            indices = np.arange(first, first + n)[~stored]
            seeds = rollout_seeds(self.config.seed, indices)
            req = EvaluateRequest(self.id, self.config.scenario, indices, seeds, xs[~stored], ys[~stored])
            self.pool.evaluate(req, self._store_reply)
        risks, stored = self.store.risks(self.id, first, n)  # what counts is what was stored
        if not stored.all():
            raise RuntimeError(f"evaluations {np.flatnonzero(~stored) + first} were not stored")
        return risks

    def _store_reply(self, part: EvaluateRequest, reply: EvaluateReply) -> None:
        self.store.insert(self.id, part.indices, part.seeds, part.xs, part.ys, reply.risks, reply.worker, reply.details,
                          code=reply.code)
        self._bar.update(len(part.indices))  # live: a worker's part at a time
        self._stop_if_asked()

    def _stop_if_asked(self) -> None:
        if self.stop():
            raise CampaignStopped(f"campaign {self.id}: stopped")


def progress_of(algorithm) -> tuple[str, float | None]:
    """A short stage description and the running estimate, where the algorithm has one."""
    if isinstance(algorithm, MultilevelSplitting):
        levels = algorithm.levels_so_far()
        if not levels:
            return "initial population", None
        return f"level {len(levels)} (r > {levels[-1].level:.3g})", float(np.prod([lv.conditional_probability for lv in levels]))
    if isinstance(algorithm, NaiveMonteCarlo):
        n, k = algorithm.counts()
        return f"{n} samples", k / n if n else None
    return f"{algorithm.n_distinct_failing_ys()} failing y", None


def summary(algorithm, status: str, n_evaluations: int) -> dict:
    """The algorithm's result as JSON-ready data (arrays as lists), with the campaign status."""
    if status != "done":
        stage, estimate = progress_of(algorithm)
        return {"status": status, "n_evaluations": n_evaluations, "stage": stage, "running_estimate": estimate}
    return {"status": status, **_jsonable(dataclasses.asdict(algorithm.result()))}


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if np.isfinite(v) else str(v)
    if isinstance(value, np.integer):
        return int(value)
    return value
