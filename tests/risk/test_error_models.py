"""The keypoint-error models of the factorised pipeline (thesis 8.2.2): fitted on (x, y, error) tuples, truncated to
perception successes, seeded, and checked on held-out errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from services.risk import error_models as em
from services.risk.perception_errors import PERCEPTION_TOL, ErrorData, load_error_data, look_risk
from services.risk.pipeline import pipeline_scenario

SCENARIO = "pipeline/mug_on_shelf"


def synthetic(n: int, seed: int = 0, shift: float = 0.0) -> ErrorData:
    """Errors whose spread grows with the pose's x (a condition the Gaussians cannot see), shifted by ``shift`` [m]."""
    sc = pipeline_scenario("mug_on_shelf")
    rng = np.random.default_rng(seed)
    xs, ys = sc.x_prior.sample(rng, n), rng.integers(0, 500, n)
    spread = 0.002 + 0.008 * sc.x_prior.standardize(xs)[:, 0]  # [m]
    offsets = rng.standard_normal((n, 3, 3)) * spread[:, None, None] + shift
    return ErrorData(("a", "b", "c"), np.arange(n), np.arange(n, dtype=np.uint64), xs, ys, offsets,
                     np.linalg.norm(offsets, axis=2).max(1))


@pytest.fixture(scope="module")
def fitted():
    torch.set_num_threads(1)
    data = synthetic(1500)
    return data, {name: em.fit_model(name, data, SCENARIO, seed=0) for name in em.MODELS}


def test_the_conditional_model_learns_what_the_gaussians_cannot_and_all_are_checked_on_held_out_instances(fitted):
    data, models = fitted
    held = {name: m["held_out"] for name, (_, m) in models.items()}
    assert held["conditional"]["nll_nats"] < held["full"]["nll_nats"] - 0.3 < held["isotropic"]["nll_nats"]
    conditional, full = held["conditional"]["coverage"]["0.9"]["worst"], held["full"]["coverage"]["0.9"]["worst"]
    assert abs(conditional - 0.9) < 0.04 < abs(full - 0.9)  # the 90 % quantile at each tuple's own condition
    m = models["conditional"][1]
    assert m["tuples"]["fit"] + m["tuples"]["val"] + m["tuples"]["held_out"] == m["tuples"]["perception_successes"]
    assert m["training"]["mixtures"] in em.MIXTURE_CHOICES and set(m["training"]["val_nll_by_mixtures"]) == set(em.MIXTURE_CHOICES)


def test_draws_are_perception_successes_seeded_and_survive_a_save(fitted, tmp_path):
    data, models = fitted
    model = models["conditional"][0]
    x, y = data.xs[0], int(data.ys[0])
    a, b, other = model.offsets_W(x, y, seed=7), model.offsets_W(x, y, seed=7), model.offsets_W(x, y, seed=8)
    assert all(np.array_equal(a[k], b[k]) for k in "abc")
    assert not np.array_equal(a["a"], other["a"])  # another seed (another attempt's) draws anew
    draws = model.sample(np.repeat(data.xs[:50], 40, axis=0), np.repeat(data.ys[:50], 40), torch.Generator().manual_seed(1))
    assert np.linalg.norm(draws, axis=2).max() < PERCEPTION_TOL
    model.save(tmp_path / "conditional.pt", {"x": 1})
    loaded = em.load_error_model(tmp_path / "conditional.pt")
    assert all(np.array_equal(loaded.offsets_W(x, y, seed=7)[k], a[k]) for k in "abc")


def test_the_energy_test_tells_a_shifted_sample_from_a_fresh_one():
    rng = np.random.default_rng(0)
    a, same, shifted = (synthetic(150, s).offsets.reshape(150, -1) for s in (1, 2, 3))
    shifted = shifted + 0.002
    assert em.energy_test(a, same, rng)[1] > 0.05
    assert em.energy_test(a, shifted, rng)[1] < 0.01


def test_the_error_data_reads_a_look_campaigns_evaluations_failures_included(tmp_path):
    rows = [{"index": 1, "seed": 5, "x": [0.5, 0.0, 1.0], "y": 3, "risk": 0.01, "worker": "w0",
             "detail": {"looked": True, "offsets_m": {"a": [0.01, 0.0, 0.0], "b": [0.0, 0.0, 0.0]}, "latency_s": 0.1}},
            {"index": 0, "seed": 4, "x": [0.4, 0.1, 0.0], "y": 2, "risk": 1.0, "worker": "w1",
             "detail": {"looked": False, "reason": "planning: no view"}}]
    path = tmp_path / "evaluations.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    data = load_error_data(path)
    assert data.names == ("a", "b") and list(data.indices) == [0, 1] and list(data.works) == [False, True]
    assert np.isnan(data.offsets[0]).all() and data.offsets[1, 0, 0] == 0.01
    assert look_risk(rows[0]["detail"]) == pytest.approx(0.01) and look_risk(rows[1]["detail"]) == 1.0
