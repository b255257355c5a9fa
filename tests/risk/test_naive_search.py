"""Naive Monte Carlo and the failure search (thesis alg. 3) against its random-y baseline."""

import numpy as np
import pytest

from services.risk.empirical import EmpiricalSet, KnnGraph
from services.risk.evaluation import run
from services.risk.naive import BinomialInterval, NaiveConfig, NaiveMonteCarlo
from services.risk.priors import BoxUniform
from services.risk.problems import linear
from services.risk.search import Expansion, FailureSearch, SearchConfig, VertexRisk
from services.risk.splitting import SplittingConfig


@pytest.mark.statistical
@pytest.mark.parametrize("interval", list(BinomialInterval))
def test_naive_ci_contains_exact_probability(interval):
    problem = linear(2, 2.0)
    config = NaiveConfig(threshold=problem.threshold, n_samples=20000, interval=interval)
    result = run(NaiveMonteCarlo(config, problem.x_prior, seed=3), problem.risk)
    assert result.ci_low <= problem.exact_probability <= result.ci_high
    assert result.n_evaluations == 20000 and result.n_failures == len(result.failures)


def test_naive_clopper_pearson_is_wider_than_wilson_and_nan_is_counted():
    problem = linear(2, 2.0)
    risk = lambda xs, ys: np.where(xs[:, 1] > 3.0, np.nan, problem.risk(xs, ys))
    results = {
        interval: run(
            NaiveMonteCarlo(NaiveConfig(problem.threshold, 5000, interval=interval), problem.x_prior, seed=1), risk
        )
        for interval in BinomialInterval
    }
    wilson, exact = results[BinomialInterval.WILSON], results[BinomialInterval.CLOPPER_PEARSON]
    assert exact.ci_high - exact.ci_low > wilson.ci_high - wilson.ci_low
    assert wilson.n_nan_evaluations > 0 and np.isinf(wilson.failures.risks).sum() == wilson.n_nan_evaluations


# Y: 300 points in the unit square; the shift falls with distance from (0.8, 0.8). The risk is
# bounded: y fails for some x only if its shift exceeds 0.8 (x in [-1, 1]^2 adds at most 0.5),
# i.e. within 1/6 of that corner (about 9% of Y).
EMBEDDING = np.random.default_rng(0).uniform(0.0, 1.0, (300, 2))
SHIFTS = 1.3 - 3.0 * np.linalg.norm(EMBEDDING - 0.8, axis=1)
THRESHOLD = 1.3


def _bounded_risk(xs, ys):
    return SHIFTS[ys] + 0.25 * xs.sum(axis=1)


def _search(expansion, seed, vertex_risk=VertexRisk.MAX):
    config = SearchConfig(
        budget=6000,
        inner=SplittingConfig(threshold=THRESHOLD, samples_per_level=50, max_levels=4),
        vertex_risk=vertex_risk,
        expansion=expansion,
    )
    graph = KnnGraph.from_embedding(EMBEDDING, k=6)
    return FailureSearch(config, BoxUniform([-1.0, -1.0], [1.0, 1.0]), EmpiricalSet(len(SHIFTS)), graph, seed=seed)


@pytest.mark.statistical
@pytest.mark.parametrize("vertex_risk", list(VertexRisk))
def test_graph_search_finds_more_failing_ys_than_random_at_equal_budget(vertex_risk):
    graph_result = run(_search(Expansion.GRAPH, 1, vertex_risk), _bounded_risk)  # seed 1: 19 (max), 15 (mean)
    random_result = run(_search(Expansion.RANDOM, 1, vertex_risk), _bounded_risk)  # seed 1: 3
    for result in (graph_result, random_result):
        assert 6000 <= result.n_evaluations < 6000 + 50
        assert np.all(SHIFTS[result.failures.distinct_ys()] > 0.8)
        assert sum(v.n_failures for v in result.visited) == len(result.failures)
    assert graph_result.n_distinct_failing_ys() >= 3 * random_result.n_distinct_failing_ys()


def test_search_is_deterministic_given_its_seed():
    a = run(_search(Expansion.GRAPH, 7), _bounded_risk)
    b = run(_search(Expansion.GRAPH, 7), _bounded_risk)
    assert [v.y for v in a.visited] == [v.y for v in b.visited]
    np.testing.assert_array_equal(a.failures.xs, b.failures.xs)


@pytest.mark.parametrize("rule", [{"stop_failures": 50}, {"stop_relative_half_width": 0.3}])
def test_naive_stops_at_its_rule_on_a_batch_boundary_and_reports_what_it_ran(rule):
    problem = linear(2, 2.0)  # p ~ 0.023
    config = NaiveConfig(problem.threshold, 100_000, batch_size=100, **rule)
    result = run(NaiveMonteCarlo(config, problem.x_prior, seed=2), problem.risk)
    assert result.n_evaluations < 100_000 and result.n_evaluations % 100 == 0
    if "stop_failures" in rule:
        assert 50 <= result.n_failures < 50 + 100
    else:
        assert (result.ci_high - result.ci_low) / 2 <= 0.3 * result.probability
    assert result.ci_low <= problem.exact_probability <= result.ci_high
    shorter = NaiveMonteCarlo(config, problem.x_prior, seed=2)
    assert run(shorter, problem.risk).n_evaluations == result.n_evaluations  # the rule is deterministic
