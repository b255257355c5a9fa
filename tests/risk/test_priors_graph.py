"""Priors, the kNN graph and the graph proposal (thesis eq. 7.7) with its Hastings correction."""

import numpy as np
import pytest
from scipy.stats import chisquare, ks_2samp, norm

from services.risk.empirical import EmpiricalSet, GraphProposal, KnnGraph, UniformProposal
from services.risk.priors import BoxUniform, Gaussian, ProductPrior, log_density


def test_product_prior_density_matches_its_parts():
    prior = ProductPrior((BoxUniform([0.0, -1.0], [2.0, 1.0]), Gaussian([1.0], [0.5])))
    xs = prior.sample(np.random.default_rng(0), 5)
    expected = np.log(1 / 2) + np.log(1 / 2) + norm.logpdf(xs[:, 2], 1.0, 0.5)
    np.testing.assert_allclose(log_density(prior, xs), expected)
    outside = xs.copy()
    outside[0, 0] = 2.5
    assert log_density(prior, outside)[0] == -np.inf
    assert prior.dim == 3


@pytest.mark.statistical
def test_each_prior_proposes_moves_that_leave_it_invariant():
    """From exact draws, one candidate step (large and small) is again distributed as the prior."""
    prior = ProductPrior((BoxUniform([0.0, -1.0], [2.0, 1.0]), Gaussian([1.0], [0.5])))
    rng = np.random.default_rng(1)
    xs = prior.sample(rng, 5000)
    moved = prior.propose_move(rng, xs, np.array([0.9, 0.05, 0.5]))
    assert np.all(np.isfinite(log_density(prior, moved)))  # inside the box
    reference = prior.sample(rng, 20000)
    for j in range(prior.dim):
        assert ks_2samp(moved[:, j], reference[:, j]).pvalue > 1e-3
    np.testing.assert_allclose(prior.standardize(np.array([[2.0, -1.0, 2.0]])), [[1.0, 0.0, 2.0]])


def test_prior_validation_names_the_field():
    with pytest.raises(ValueError, match="high"):
        BoxUniform([1.0], [0.0])
    with pytest.raises(ValueError, match="std"):
        Gaussian([0.0], [-1.0])
    with pytest.raises(ValueError, match="xs"):
        Gaussian.standard(2).coordinate_log_density(np.zeros((3, 4)))


def _irregular_graph() -> KnnGraph:
    embedding = np.array([[0.0], [0.1], [0.25], [1.0], [1.05], [3.0], [3.4], [3.5]])
    return KnnGraph.from_embedding(embedding, k=2)


def test_knn_graph_is_undirected_without_self_loops_and_irregular():
    graph = _irregular_graph()
    adjacency = graph.adjacency.toarray()
    np.testing.assert_array_equal(adjacency, adjacency.T)
    assert np.all(np.diag(adjacency) == 0)
    assert len(set(graph.degrees.tolist())) > 1, "the test needs differing degrees"


@pytest.mark.parametrize("uniform_weight", [0.0, 0.2])
def test_graph_proposal_probabilities_are_normalised_and_match_its_sampler(uniform_weight):
    graph = _irregular_graph()
    proposal = GraphProposal(graph, uniform_weight)
    m = graph.size
    for i in range(m):
        probabilities = np.exp(proposal.log_prob(np.arange(m), np.full(m, i)))
        assert probabilities.sum() == pytest.approx(1.0)
    rng = np.random.default_rng(1)
    start = 2
    draws = proposal.propose(rng, np.full(20000, start))
    expected = np.exp(proposal.log_prob(np.arange(m), np.full(m, start))) * len(draws)
    observed = np.bincount(draws, minlength=m)
    support = expected > 0
    assert observed[~support].sum() == 0
    assert chisquare(observed[support], expected[support]).pvalue > 1e-3


def _mh_transition_matrix(proposal, target: np.ndarray, corrected: bool) -> np.ndarray:
    """Transition matrix of MH on Y with the proposal's own log_prob/log_ratio."""
    m = len(target)
    matrix = np.zeros((m, m))
    for i in range(m):
        if target[i] == 0:
            matrix[i, i] = 1.0
            continue
        to = np.flatnonzero(np.exp(proposal.log_prob(np.arange(m), np.full(m, i))) > 0)
        q = np.exp(proposal.log_prob(to, np.full(len(to), i)))
        hastings = np.exp(proposal.log_ratio(to, np.full(len(to), i))) if corrected else np.ones(len(to))
        matrix[i, to] = q * np.minimum(1.0, target[to] / target[i] * hastings)
        matrix[i, i] += 1.0 - matrix[i].sum()
    return matrix


def test_graph_proposal_with_hastings_correction_leaves_level_set_invariant():
    graph = _irregular_graph()
    proposal = GraphProposal(graph)
    target = np.array([1, 1, 1, 1, 1, 0, 1, 1], dtype=float)  # uniform prior on a level set
    target /= target.sum()
    corrected = _mh_transition_matrix(proposal, target, corrected=True)
    np.testing.assert_allclose(target @ corrected, target, atol=1e-12)
    uncorrected = _mh_transition_matrix(proposal, target, corrected=False)
    assert np.abs(target @ uncorrected - target).max() > 1e-3, "without the correction degrees bias the chain"


def test_uniform_proposal_and_empirical_set():
    rng = np.random.default_rng(0)
    assert np.all(UniformProposal(5).log_ratio(np.arange(5), np.zeros(5, int)) == 0)
    draws = EmpiricalSet(4).sample(rng, 4000)
    assert chisquare(np.bincount(draws, minlength=4)).pvalue > 1e-3
    with pytest.raises(ValueError, match="size"):
        EmpiricalSet(0)
    with pytest.raises(ValueError, match="k must"):
        KnnGraph.from_embedding(np.zeros((3, 1)), k=3)
