"""The level-set sampler leaves p_x(x) p_y(y) 1(r > level) invariant (thesis alg. 1 and 5)."""

import numpy as np
import pytest
from scipy.stats import chisquare, ks_2samp, norm, truncnorm

from services.risk.empirical import GraphProposal, KnnGraph
from services.risk.mcmc import LevelSetSampler
from services.risk.priors import BoxUniform, Gaussian, ProductPrior

SHIFTS = np.array([0.0, 0.1, 0.25, 1.0, 1.05, 3.0, 3.4, 3.5])


def _run_chains(sampler, risk, xs, ys, level, step_std, n_steps, rng):
    risks = risk(xs, ys)
    for _ in range(n_steps):
        candidates = sampler.propose(rng, xs, ys, step_std)
        mask = candidates.needs_evaluation
        xs, ys, risks, _ = sampler.accept(
            xs, ys, risks, candidates, risk(candidates.xs[mask], candidates.ys[mask]), level
        )
    return xs, ys, risks


@pytest.mark.statistical
def test_discrete_y_chain_converges_to_its_exact_stationary_distribution():
    """Y only, irregular graph: from one start, the chains reach uniform on {y: s_y > level}."""
    graph = KnnGraph.from_embedding(SHIFTS[:, None], k=2)
    sampler = LevelSetSampler(None, GraphProposal(graph, uniform_weight=0.1))
    risk = lambda xs, ys: SHIFTS[ys]
    level = 0.05  # excludes y = 0
    n_chains = 4000
    rng = np.random.default_rng(3)
    _, ys, risks = _run_chains(
        sampler, risk, np.empty((n_chains, 0)), np.full(n_chains, 7), level, np.empty(0), 60, rng
    )
    assert np.all(risks > level)
    observed = np.bincount(ys, minlength=len(SHIFTS))
    assert observed[0] == 0
    assert chisquare(observed[1:]).pvalue > 1e-3


@pytest.mark.statistical
def test_mixed_x_y_chain_converges_to_its_exact_stationary_distribution():
    """X = U[0, 1] (box: moves outside are rejected), Y on an irregular graph, r = x + s_y.
    Exact target: p(y) proportional to P[U > level - s_y]; x | y uniform above level - s_y."""
    graph = KnnGraph.from_embedding(SHIFTS[:, None], k=2)
    sampler = LevelSetSampler(BoxUniform([0.0], [1.0]), GraphProposal(graph, 0.1), y_move_probability=0.5)
    risk = lambda xs, ys: xs[:, 0] + SHIFTS[ys]
    level = 1.2
    n_chains = 4000
    rng = np.random.default_rng(4)
    xs, ys, risks = _run_chains(
        sampler, risk, np.full((n_chains, 1), 0.99), np.full(n_chains, 6), level, np.array([0.8]), 200, rng
    )
    assert np.all(risks > level)
    weights = np.clip(1.0 - np.clip(level - SHIFTS, 0.0, None), 0.0, None)
    expected = weights / weights.sum() * n_chains
    observed = np.bincount(ys, minlength=len(SHIFTS))
    support = expected > 0
    assert observed[~support].sum() == 0
    assert chisquare(observed[support], expected[support]).pvalue > 1e-3
    on_y4 = xs[ys == 4, 0]  # x | y=4 ~ U[0.15, 1]
    assert ks_2samp(on_y4, rng.uniform(level - SHIFTS[4], 1.0, 20000)).pvalue > 1e-3


@pytest.mark.statistical
def test_continuous_chain_started_in_stationarity_stays_there():
    """Box x Gaussian prior, level set {x0 + x1 > 1.5}: exact samples stay exact after 20 steps."""
    prior = ProductPrior((BoxUniform([0.0], [1.0]), Gaussian([0.0], [1.0])))
    sampler = LevelSetSampler(prior, None)
    risk = lambda xs, ys: xs.sum(axis=1)
    level = 1.5
    rng = np.random.default_rng(5)

    def exact(n):
        draws = prior.sample(rng, 40 * n)
        return draws[risk(draws, None) > level][:n]

    start = exact(3000)
    xs, _, risks = _run_chains(sampler, risk, start, np.zeros(len(start), int), level, np.array([0.3, 0.5]), 20, rng)
    reference = exact(3000)
    assert np.all(risks > level) and np.all((xs[:, 0] >= 0) & (xs[:, 0] <= 1))
    for j in range(2):
        assert ks_2samp(xs[:, j], reference[:, j]).pvalue > 1e-3
    assert np.mean(np.any(xs != start, axis=1)) > 0.5, "the chains must actually move"


def _half_space_exact(rng, n, direction, level):
    """Exact draws of N(0, I_2) restricted to {direction . x > level}: a truncated normal
    along the unit direction, a standard normal across it."""
    along = truncnorm.rvs(level, np.inf, size=n, random_state=rng)
    across = rng.standard_normal(n)
    normal = np.array([-direction[1], direction[0]])
    return np.outer(along, direction) + np.outer(across, normal)


@pytest.mark.statistical
@pytest.mark.parametrize("start", ["exact", "one point on the boundary"])
def test_conditional_sampling_on_a_gaussian_half_space_matches_the_exact_distribution(start):
    """N(0, I_2) restricted to {a . x > 2}: from exact draws (invariance) or from one point
    (convergence), the chains match fresh exact draws along and across a."""
    direction = np.array([0.6, 0.8])
    level = 2.0
    prior = Gaussian.standard(2)
    sampler = LevelSetSampler(prior, None)
    risk = lambda xs, ys: xs @ direction
    rng = np.random.default_rng(6)
    n = 4000
    xs = _half_space_exact(rng, n, direction, level)
    if start != "exact":
        xs = np.tile((level + 0.01) * direction, (n, 1))
    xs, _, risks = _run_chains(sampler, risk, xs, np.zeros(n, int), level, np.array([0.6, 0.6]), 40, rng)
    reference = _half_space_exact(rng, 20000, direction, level)
    normal = np.array([-direction[1], direction[0]])
    assert np.all(risks > level)
    for axis in (direction, normal):
        assert ks_2samp(xs @ axis, reference @ axis).pvalue > 1e-3
    exact_mean_along = norm.pdf(level) / norm.sf(level)
    assert abs((xs @ direction).mean() - exact_mean_along) < 4 * (xs @ direction).std() / np.sqrt(n)


def test_x_candidates_stay_inside_a_box_and_the_step_is_checked():
    prior = BoxUniform([0.0, -1.0], [1.0, 1.0])
    sampler = LevelSetSampler(prior, None)
    rng = np.random.default_rng(0)
    xs = np.array([[0.999, -0.999]] * 1000)
    candidates = sampler.propose(rng, xs, np.zeros(1000, int), np.array([1.0, 0.3]))
    assert candidates.needs_evaluation.all()
    assert np.all((candidates.xs >= prior.low) & (candidates.xs <= prior.high))
    with pytest.raises(ValueError, match="x_step_std"):
        sampler.propose(rng, xs, np.zeros(1000, int), np.array([1.5, 0.3]))


def test_sampler_needs_something_to_move():
    with pytest.raises(ValueError, match="x_prior and y_proposal"):
        LevelSetSampler(None, None)
    with pytest.raises(ValueError, match="y_move_probability"):
        LevelSetSampler(Gaussian.standard(1), None, y_move_probability=1.5)
