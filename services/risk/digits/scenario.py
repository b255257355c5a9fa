"""Scenarios `digits/linf-<rho>`: the classifier under a uniform L-infinity pixel disturbance of
radius rho, over Y = the digits it gets right undisturbed, failing when misclassified (r >= 0).

The embedding of Y is the VAE's latent means of its images. Registered when this module is
imported (it is listed in `services.risk.scenarios.PLUGIN_MODULES`).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from services.risk.digits.data import N_PIXELS
from services.risk.digits.models import WEIGHTS, load_classifier, load_vae
from services.risk.digits.risk import DigitsRisk, DigitsY, correctly_classified
from services.risk.empirical import EmpiricalSet
from services.risk.priors import BoxUniform
from services.risk.scenarios import Scenario, register

RHOS = (0.05, 0.1, 0.2, 0.3)
THRESHOLD = 0.0  # misclassified


def linf_prior(rho: float) -> BoxUniform:
    """Uniform on [-rho, rho]^64."""
    if rho <= 0:
        raise ValueError(f"rho must be positive, got {rho}")
    return BoxUniform(np.full(N_PIXELS, -rho), np.full(N_PIXELS, rho))


def latent_means(y: DigitsY, directory: Path = WEIGHTS) -> np.ndarray:
    """(M, n_z) VAE latent means of the images of Y."""
    with torch.inference_mode():
        mu, _ = load_vae(directory).encode(y.images)
    return mu.double().numpy()


def digits_scenario(rho: float, directory: Path = WEIGHTS) -> Scenario:
    y = correctly_classified(load_classifier(directory))
    return Scenario(
        name=f"digits/linf-{rho:g}",
        x_prior=linf_prior(rho),
        y_set=EmpiricalSet(y.size),
        y_embedding=latent_means(y, directory),
        threshold=THRESHOLD,
        make_risk=lambda: DigitsRisk.load(directory),
    )


def _factory(rho: float) -> Callable[[], Scenario]:
    return lambda: digits_scenario(rho)


for _rho in RHOS:
    register(f"digits/linf-{_rho:g}", _factory(_rho))
