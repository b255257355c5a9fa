"""The classifier under evaluation and the VAE whose latent means embed Y, with their
weight files. Both are small MLPs on the flattened 8x8 image in [0, 1]."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from services.risk.digits.data import N_CLASSES, N_PIXELS

WEIGHTS = Path(__file__).parent / "weights"
CLASSIFIER_FILE = "classifier.pt"
VAE_FILE = "vae.pt"
METRICS_FILE = "metrics.json"


class Classifier(nn.Module):
    """64 -> hidden -> hidden -> 10 logits."""

    def __init__(self, hidden: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(N_PIXELS, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, N_CLASSES)
        )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.net(images)


class Vae(nn.Module):
    """Gaussian encoder q(z | y) = N(mu, diag sigma^2) and a Bernoulli-mean decoder, on ``n_inputs`` values in [0, 1]."""

    def __init__(self, latent: int = 8, hidden: int = 128, n_inputs: int = N_PIXELS) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(n_inputs, hidden), nn.ReLU(), nn.Linear(hidden, 2 * latent))
        self.decoder = nn.Sequential(nn.Linear(latent, hidden), nn.ReLU(), nn.Linear(hidden, n_inputs))
        self.latent = latent

    def encode(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, log_var), each (n, latent)."""
        mu, log_var = self.encoder(images).chunk(2, dim=1)
        return mu, log_var

    def decode_logits(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z)

    def forward(self, images: torch.Tensor, generator: torch.Generator | None = None):
        """(reconstruction logits, mu, log_var) with one reparameterised sample of z."""
        mu, log_var = self.encode(images)
        noise = torch.randn(mu.shape, generator=generator, dtype=mu.dtype)
        return self.decode_logits(mu + torch.exp(0.5 * log_var) * noise), mu, log_var


def load_classifier(directory: Path = WEIGHTS) -> Classifier:
    return _load(Classifier(), directory / CLASSIFIER_FILE)


def load_vae(directory: Path = WEIGHTS) -> Vae:
    return _load(Vae(), directory / VAE_FILE)


def _load(model: nn.Module, path: Path) -> nn.Module:
    if not path.exists():
        raise FileNotFoundError(f"no weights at {path}; train them with `python -m services.risk.digits.train`")
    model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return model.eval()
