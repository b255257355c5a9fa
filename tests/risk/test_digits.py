"""The digits proof of concept (thesis sec. 7.5): shipped weights, the margin risk, the
scenario's shapes, and the training path."""

import json

import numpy as np
import pytest
import torch

from services.risk.digits.data import N_PIXELS, load
from services.risk.digits.models import METRICS_FILE, WEIGHTS, Classifier, Vae, load_classifier
from services.risk.digits.risk import DigitsRisk
from services.risk.digits.train import TrainConfig, accuracy, fit_classifier, fit_vae, vae_loss
from services.risk.scenarios import make_scenario

METRICS = json.loads((WEIGHTS / METRICS_FILE).read_text())


@pytest.fixture(scope="module")
def risk() -> DigitsRisk:
    return DigitsRisk.load()


def test_shipped_classifier_reaches_its_recorded_held_out_accuracy():
    digits = load()
    held = digits.held_out_index
    measured = accuracy(load_classifier(), torch.from_numpy(digits.images[held]), torch.from_numpy(digits.labels[held]))
    assert measured == pytest.approx(METRICS["accuracy"]["held_out"]["clean"], abs=0.01)
    assert measured > 0.95


def test_risk_is_nonnegative_exactly_when_the_disturbed_image_is_misclassified(risk):
    rng = np.random.default_rng(0)
    ys = rng.integers(0, risk.y.size, 4000)
    xs = rng.uniform(-0.4, 0.4, (len(ys), N_PIXELS))
    risks = risk(xs, ys, np.zeros(len(ys), dtype=np.uint64))
    with torch.inference_mode():
        predicted = risk.classifier(risk.disturbed(xs, ys)).argmax(1).numpy()
    misclassified = predicted != risk.y.labels.numpy()[ys]
    assert 0 < misclassified.sum() < len(ys)  # both outcomes are exercised
    np.testing.assert_array_equal(risks >= 0, misclassified)


def test_every_y_is_right_undisturbed_and_the_risk_is_deterministic(risk):
    ys = np.arange(risk.y.size)
    clean = risk(np.zeros((len(ys), N_PIXELS)), ys)
    assert risk.y.size == METRICS["correct_clean_all"] and np.all(clean < 0)
    xs = np.random.default_rng(1).uniform(-0.2, 0.2, (50, N_PIXELS))
    np.testing.assert_array_equal(risk(xs, ys[:50], np.arange(50)), risk(xs, ys[:50], np.arange(50, 100)))


def test_risk_rejects_a_disturbance_of_the_wrong_width(risk):
    with pytest.raises(ValueError, match="xs must have shape"):
        risk(np.zeros((3, 10)), np.zeros(3, dtype=int))


@pytest.mark.parametrize("name", ["digits/linf-0.05", "digits/linf-0.3"])
def test_scenario_prior_y_and_embedding_are_consistent(name):
    scenario = make_scenario(name)
    rho = float(name.rsplit("-", 1)[1])
    risk = scenario.make_risk()
    assert scenario.name == name and scenario.threshold == 0.0
    assert scenario.x_prior.dim == N_PIXELS
    np.testing.assert_array_equal(scenario.x_prior.high, np.full(N_PIXELS, rho))
    assert scenario.y_embedding.shape == (scenario.y_set.size, Vae().latent) == (risk.y.size, Vae().latent)
    rng = np.random.default_rng(2)
    xs, ys = scenario.x_prior.sample(rng, 7), scenario.y_set.sample(rng, 7)
    assert risk(xs, ys, np.zeros(7, dtype=np.uint64)).shape == (7,)


def test_training_path_overfits_a_tiny_subset():
    digits = load()
    images, labels = torch.from_numpy(digits.images[:20]), torch.from_numpy(digits.labels[:20])
    config = TrainConfig(rho_train=0.05, learning_rate=1e-2)
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    model = Classifier()
    losses = fit_classifier(model, images, labels, config, epochs=60, generator=generator)
    assert losses[-1] < 0.1 * losses[0]
    assert accuracy(model, images, labels) == 1.0
    vae = Vae()
    vae_losses = fit_vae(vae, images, config, epochs=60, generator=generator)
    assert vae_losses[-1] < 0.7 * vae_losses[0]
    assert torch.isfinite(vae_loss(vae, images, generator)[0])
