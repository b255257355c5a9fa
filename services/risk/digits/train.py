"""Train the digits classifier (with L-infinity noise augmentation) and the VAE, seeded and
single-threaded, and write their state dicts, metrics.json and README.md to the weights folder.

    python -m services.risk.digits.train            # ~1 minute on 2 cores
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch.nn import functional as F
from tqdm import tqdm

from services.risk.digits.data import Digits, load
from services.risk.digits.models import CLASSIFIER_FILE, METRICS_FILE, VAE_FILE, WEIGHTS, Classifier, Vae


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    rho_train: float = 0.3  # augmentation: uniform noise in [-rho_train, rho_train] per pixel, then clipped
    classifier_epochs: int = 150
    vae_epochs: int = 300
    batch_size: int = 64
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    noise_draws: int = 20  # noisy copies of each image when scoring accuracy under noise


def perturb(images: torch.Tensor, rho: float, generator: torch.Generator) -> torch.Tensor:
    """clip(y + x, 0, 1) with x uniform in [-rho, rho] per pixel."""
    noise = (2.0 * torch.rand(images.shape, generator=generator) - 1.0) * rho
    return (images + noise).clamp(0.0, 1.0)


def _batches(n: int, batch_size: int, generator: torch.Generator):
    order = torch.randperm(n, generator=generator)
    return order.split(batch_size)


def _fit(model: torch.nn.Module, optimiser: torch.optim.Optimizer, n: int, batch_loss, epochs: int, batch_size: int,
         generator: torch.Generator, desc: str, progress: bool) -> list[float]:
    """Minibatch descent of ``batch_loss(indices)`` over ``n`` items; returns each epoch's mean loss."""
    losses = []
    model.train()
    for _ in tqdm(range(epochs), desc=desc, disable=not progress):
        total = 0.0
        for batch in _batches(n, batch_size, generator):
            loss = batch_loss(batch)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += loss.item() * len(batch)
        losses.append(total / n)
    return losses


def fit_classifier(
    model: Classifier, images: torch.Tensor, labels: torch.Tensor, config: TrainConfig, epochs: int,
    generator: torch.Generator, progress: bool = False,
) -> list[float]:
    """Adam on cross-entropy of noise-augmented images; returns the mean loss of each epoch."""
    optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    return _fit(model, optimiser, len(labels),
                lambda batch: F.cross_entropy(model(perturb(images[batch], config.rho_train, generator)), labels[batch]),
                epochs, config.batch_size, generator, "classifier", progress)


def vae_loss(model: Vae, images: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """(negative ELBO, reconstruction BCE), each summed over pixels and averaged over images."""
    logits, mu, log_var = model(images, generator)
    reconstruction = F.binary_cross_entropy_with_logits(logits, images, reduction="sum") / len(images)
    kl = -0.5 * torch.sum(1.0 + log_var - mu**2 - log_var.exp()) / len(images)
    return reconstruction + kl, reconstruction


def fit_vae(
    model: Vae, images: torch.Tensor, config: TrainConfig, epochs: int, generator: torch.Generator,
    progress: bool = False,
) -> list[float]:
    """Adam on the negative ELBO; returns the mean loss of each epoch."""
    optimiser = torch.optim.Adam(model.parameters(), lr=config.learning_rate)
    return _fit(model, optimiser, len(images), lambda batch: vae_loss(model, images[batch], generator)[0],
                epochs, config.batch_size, generator, "vae", progress)


@torch.inference_mode()
def accuracy(model: Classifier, images: torch.Tensor, labels: torch.Tensor, rho: float = 0.0,
             draws: int = 1, generator: torch.Generator | None = None) -> float:
    """Fraction classified right, clean (rho 0) or averaged over `draws` noisy copies."""
    model.eval()
    if rho == 0.0:
        return float((model(images).argmax(1) == labels).float().mean())
    hits = [(model(perturb(images, rho, generator)).argmax(1) == labels).float().mean() for _ in range(draws)]
    return float(torch.stack(hits).mean())


@torch.inference_mode()
def reconstruction_loss(model: Vae, images: torch.Tensor) -> float:
    """BCE of decoding the latent means, summed over pixels, averaged over images."""
    model.eval()
    mu, _ = model.encode(images)
    return float(F.binary_cross_entropy_with_logits(model.decode_logits(mu), images, reduction="sum") / len(images))


def train(config: TrainConfig, out: Path, progress: bool = True) -> dict:
    """Train both models on the training split, score them, write weights + metrics; returns the metrics."""
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    digits: Digits = load()
    images, labels = torch.from_numpy(digits.images), torch.from_numpy(digits.labels)
    train_idx, held_idx = torch.from_numpy(digits.train_index), torch.from_numpy(digits.held_out_index)
    start = time.perf_counter()

    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    classifier = Classifier()
    fit_classifier(classifier, images[train_idx], labels[train_idx], config, config.classifier_epochs, generator, progress)
    vae = Vae()
    vae_losses = fit_vae(vae, images[train_idx], config, config.vae_epochs, generator, progress)

    score = torch.Generator().manual_seed(config.seed + 1)
    metrics = {"config": asdict(config), "accuracy": {}}
    for split, idx in (("train", train_idx), ("held_out", held_idx)):
        metrics["accuracy"][split] = {
            "clean": accuracy(classifier, images[idx], labels[idx]),
            **{f"noise_rho_{rho:g}": accuracy(classifier, images[idx], labels[idx], rho, config.noise_draws, score)
               for rho in (0.1, 0.2, 0.3, 0.4)},
        }
    metrics["correct_clean_all"] = int((classifier(images).argmax(1) == labels).sum())
    metrics["vae"] = {
        "final_train_negative_elbo": vae_losses[-1],
        "reconstruction_bce_train": reconstruction_loss(vae, images[train_idx]),
        "reconstruction_bce_held_out": reconstruction_loss(vae, images[held_idx]),
    }
    metrics["n_train"], metrics["n_held_out"] = len(train_idx), len(held_idx)
    metrics["train_seconds"] = time.perf_counter() - start

    out.mkdir(parents=True, exist_ok=True)
    torch.save(classifier.state_dict(), out / CLASSIFIER_FILE)
    torch.save(vae.state_dict(), out / VAE_FILE)
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n")
    _write_readme(out, metrics)
    return metrics


def _write_readme(out: Path, metrics: dict) -> None:
    command = " ".join(["python -m services.risk.digits.train", *(shlex.quote(a) for a in sys.argv[1:])])
    acc = metrics["accuracy"]
    rows = "\n".join(
        f"| {split} | " + " | ".join(f"{value:.4f}" for value in scores.values()) + " |" for split, scores in acc.items()
    )
    columns = " | ".join(acc["train"])
    vae = metrics["vae"]
    (out / "README.md").write_text(
        "# Digits classifier and VAE weights\n\n"
        f"Made by `{command}` in {metrics['train_seconds']:.0f} s (seeded, single-threaded, deterministic).\n"
        f"Config: `{json.dumps(metrics['config'])}`.\n\n"
        "- `classifier.pt`: state dict of `models.Classifier` (64-128-128-10 MLP, ReLU, logits), trained on the "
        f"stratified train split ({metrics['n_train']} images) with uniform L-infinity noise augmentation.\n"
        "- `vae.pt`: state dict of `models.Vae` (64-128-(2x8) encoder, 8-128-64 Bernoulli decoder), same split.\n"
        "- `metrics.json`: everything below.\n\n"
        f"Accuracy (noise columns: mean over {metrics['config']['noise_draws']} uniform draws in [-rho, rho], "
        "clipped to [0, 1]):\n\n"
        f"| split | {columns} |\n|---|" + "---|" * len(acc["train"]) + f"\n{rows}\n\n"
        f"Correct on clean data, all 1,797 digits: {metrics['correct_clean_all']} (this is Y).\n\n"
        f"VAE reconstruction BCE (latent means, summed over 64 pixels): train {vae['reconstruction_bce_train']:.2f}, "
        f"held-out {vae['reconstruction_bce_held_out']:.2f}; final train negative ELBO "
        f"{vae['final_train_negative_elbo']:.2f}.\n"
    )


def main() -> None:
    defaults = TrainConfig()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--rho-train", type=float, default=defaults.rho_train)
    parser.add_argument("--classifier-epochs", type=int, default=defaults.classifier_epochs)
    parser.add_argument("--vae-epochs", type=int, default=defaults.vae_epochs)
    parser.add_argument("--out", type=Path, default=WEIGHTS)
    args = parser.parse_args()
    config = TrainConfig(seed=args.seed, rho_train=args.rho_train, classifier_epochs=args.classifier_epochs,
                         vae_epochs=args.vae_epochs)
    metrics = train(config, args.out)
    print(json.dumps(metrics, indent=2))


if __name__ == "__main__":
    main()
