"""scikit-learn's digits (1,797 8x8 images, shipped with scikit-learn) in [0, 1], and the
seeded, stratified train / held-out split the classifier is trained and scored on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.datasets import load_digits
from sklearn.model_selection import train_test_split

N_PIXELS = 64
N_CLASSES = 10
PIXEL_MAX = 16.0  # digits pixels are integers 0..16


@dataclass(frozen=True, eq=False)
class Digits:
    images: np.ndarray  # (n, 64) float32 in [0, 1]
    labels: np.ndarray  # (n,) int64
    train_index: np.ndarray  # indices into images
    held_out_index: np.ndarray


def load(held_out_fraction: float = 0.2, split_seed: int = 0) -> Digits:
    """All digits scaled to [0, 1], with a stratified split drawn from split_seed."""
    if not 0.0 < held_out_fraction < 1.0:
        raise ValueError(f"held_out_fraction must be in (0, 1), got {held_out_fraction}")
    bunch = load_digits()
    images = (bunch.data / PIXEL_MAX).astype(np.float32)
    labels = bunch.target.astype(np.int64)
    train, held_out = train_test_split(
        np.arange(len(labels)), test_size=held_out_fraction, random_state=split_seed, stratify=labels
    )
    return Digits(images, labels, np.sort(train), np.sort(held_out))
