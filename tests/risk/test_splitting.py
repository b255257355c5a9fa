"""Multi-level splitting: estimates against exact probabilities, determinism, replay, NaN policy."""

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from services.risk.empirical import EmpiricalSet, GraphProposal, KnnGraph
from services.risk.evaluation import run
from services.risk.priors import Gaussian
from services.risk.problems import make_problem
from services.risk.splitting import MultilevelSplitting, SplittingConfig, YSpace


def _splitting(problem, seed, n=500, **kwargs):
    y_space = None
    if problem.y_embedding is not None:
        graph = KnnGraph.from_embedding(problem.y_embedding, k=5)
        y_space = YSpace(EmpiricalSet(graph.size), GraphProposal(graph, uniform_weight=0.05))
    config = SplittingConfig(threshold=problem.threshold, samples_per_level=n, **kwargs)
    return MultilevelSplitting(config, problem.x_prior, y_space, seed=seed)


@pytest.mark.statistical
@pytest.mark.parametrize("name", ["linear-d2-b3", "box-gaussian-b3", "four-branch", "shifted-linear-d2-b4"])
def test_estimate_ci_contains_exact_probability(name):
    """One fixed seed; over seeds 0..199 at this N the CI covers 88-95% of the time."""
    problem = make_problem(name)
    result = run(_splitting(problem, seed=0), problem.risk)
    assert result.reached_threshold
    assert result.ci_low <= problem.exact_probability <= result.ci_high, (result.probability, problem.exact_probability)
    assert result.levels[-1].level == problem.threshold
    assert len(result.failures) > 0 and np.all(result.failures.risks >= problem.threshold)


@pytest.mark.statistical
def test_mean_over_seeds_is_unbiased_within_three_standard_errors():
    problem = make_problem("linear-d2-b5")
    estimates = np.array([run(_splitting(problem, seed, n=300), problem.risk).probability for seed in range(40)])
    standard_error = estimates.std(ddof=1) / np.sqrt(len(estimates))
    assert abs(estimates.mean() - problem.exact_probability) < 3 * standard_error


def test_conditional_sampling_scaling_adapts_towards_the_target_acceptance():
    problem = make_problem("linear-d10-b5")
    result = run(_splitting(problem, seed=3, n=1000), problem.risk)
    chained = result.levels[1:]
    assert len(chained) >= 5
    assert all(0.3 < level.acceptance_rate < 0.6 for level in chained), [level.acceptance_rate for level in chained]
    scalings = [level.proposal_scaling for level in chained]
    assert scalings[0] == 0.6 and scalings[-1] < scalings[1]  # higher levels are thinner: smaller steps


def test_same_seed_same_result_and_replay_reproduces_the_run():
    problem = make_problem("linear-d2-b3")
    first = _splitting(problem, seed=5, n=200)
    told = []
    while (request := first.ask()) is not None:
        told.append(problem.risk(request.xs, request.ys))
        first.tell(told[-1])
    replayed = _splitting(problem, seed=5, n=200)
    for risks in told:
        request = replayed.ask()
        assert request is not None and len(request) == len(risks)
        replayed.tell(risks)
    assert replayed.ask() is None
    a, b = first.result(), replayed.result()
    assert a.probability == b.probability and a.n_evaluations == b.n_evaluations == sum(map(len, told))
    np.testing.assert_array_equal(a.failures.xs, b.failures.xs)
    other = run(_splitting(problem, seed=6, n=200), problem.risk)
    assert other.probability != a.probability


def test_nan_risks_count_as_failures_and_are_never_dropped():
    """r = (x0 + x1)/sqrt 2, NaN when x0 > 2.5: the estimate targets P[r >= 3 or x0 > 2.5]."""
    linear = make_problem("linear-d2-b3")

    def risk(xs, ys):
        values = linear.risk(xs, ys)
        return np.where(xs[:, 0] > 2.5, np.nan, values)

    c = 1 / np.sqrt(2)
    exact = 1.0 - multivariate_normal(mean=[0, 0], cov=[[1, c], [c, 1]]).cdf([3.0, 2.5])
    result = run(_splitting(linear, seed=2, n=1000), risk)
    assert result.n_nan_evaluations > 0
    assert np.isinf(result.failures.risks).sum() == result.n_nan_evaluations
    assert result.ci_low <= exact <= result.ci_high


def test_protocol_misuse_and_bad_input_raise():
    problem = make_problem("linear-d2-b3")
    algorithm = _splitting(problem, seed=0, n=100)
    with pytest.raises(RuntimeError, match="tell"):
        algorithm.tell(np.zeros(100))
    request = algorithm.ask()
    with pytest.raises(RuntimeError, match="ask"):
        algorithm.ask()
    with pytest.raises(ValueError, match="shape"):
        algorithm.tell(np.zeros(len(request) + 1))
    with pytest.raises(RuntimeError, match="finished"):
        algorithm.result()
    with pytest.raises(ValueError, match="level_probability"):
        SplittingConfig(threshold=1.0, samples_per_level=10, level_probability=0.01)
    with pytest.raises(ValueError, match="threshold"):
        SplittingConfig(threshold=np.inf)


def test_unreachable_threshold_is_reported_not_hidden():
    algorithm = MultilevelSplitting(
        SplittingConfig(threshold=2.0, samples_per_level=100, max_levels=3), Gaussian.standard(1), seed=0
    )
    result = run(algorithm, lambda xs, ys: np.tanh(xs[:, 0]))  # r < 1 everywhere
    assert not result.reached_threshold and result.probability == 0.0 and result.ci_low == 0.0


def test_the_tail_of_a_run_gives_what_a_run_to_a_lower_threshold_gives():
    import dataclasses

    high = make_problem("shifted-linear-d2-b4")
    result = run(_splitting(high, seed=6), high.risk)
    assert result.probability_at(high.threshold) == result.probability and len(result.tail) == len(result.levels)
    for t in (2.0, 2.9, 3.5):
        low = dataclasses.replace(high, threshold=t)
        assert result.probability_at(t) == run(_splitting(low, seed=6), low.risk).probability
    assert result.probability_at(-1e9) == 1.0  # the first, i.i.d. population's share


@pytest.mark.statistical
def test_the_graph_proposal_with_uniform_jumps_is_unbiased_on_a_disconnected_graph():
    """bench/risk_disconnected.py makes the 1,000-run check; this is its 200-run smoke at 3 SE."""
    problem = make_problem("clustered-shifted-linear-d2-b4")
    graph = KnnGraph.from_embedding(problem.y_embedding, k=5)
    assert graph.n_components() >= 4  # one or more per cluster: Y moves along edges never leave a cluster
    estimates = np.array([run(_splitting(problem, seed, n=300), problem.risk).probability for seed in range(200)])
    standard_error = estimates.std(ddof=1) / np.sqrt(len(estimates))
    assert abs(estimates.mean() - problem.exact_probability) < 3 * standard_error
