"""The classifier's risk on a disturbed digit: max wrong-class logit minus correct-class logit.

Logits and log-softmax give the same difference (they differ by a per-image constant), so
r(x, y) >= 0 exactly when the disturbed image clip(y + x, 0, 1) is misclassified (ties
count as failures).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from services.risk.digits.data import N_PIXELS, load
from services.risk.digits.models import WEIGHTS, Classifier, load_classifier


@dataclass(frozen=True, eq=False)
class DigitsY:
    """Y: the digits the classifier gets right without disturbance (thesis sec. 7.5)."""

    images: torch.Tensor  # (M, 64) float32 in [0, 1]
    labels: torch.Tensor  # (M,) int64
    dataset_index: np.ndarray  # (M,) index of each item in sklearn's load_digits()

    @property
    def size(self) -> int:
        return len(self.labels)


def correctly_classified(classifier: Classifier) -> DigitsY:
    digits = load()
    images, labels = torch.from_numpy(digits.images), torch.from_numpy(digits.labels)
    with torch.inference_mode():
        right = (classifier(images).argmax(1) == labels).numpy()
    index = np.flatnonzero(right)
    return DigitsY(images[index], labels[index], index)


def margin_risk(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """max_{j != label} logit_j - logit_label, shape (n,)."""
    correct = logits.gather(1, labels[:, None])[:, 0]
    wrong = logits.scatter(1, labels[:, None], float("-inf")).amax(1)
    return wrong - correct


@dataclass(frozen=True, eq=False)
class DigitsRisk:
    """r(x, y) for x an additive pixel disturbance (n, 64) and y indices into Y; deterministic."""

    classifier: Classifier
    y: DigitsY

    @classmethod
    def load(cls, directory: Path = WEIGHTS) -> DigitsRisk:
        classifier = load_classifier(directory)
        return cls(classifier, correctly_classified(classifier))

    def disturbed(self, xs: np.ndarray, ys: np.ndarray) -> torch.Tensor:
        """clip(y + x, 0, 1), shape (n, 64)."""
        xs = np.asarray(xs)
        if xs.ndim != 2 or xs.shape[1] != N_PIXELS or len(xs) != len(ys):
            raise ValueError(f"xs must have shape ({len(ys)}, {N_PIXELS}) to match ys, got {xs.shape}")
        index = torch.from_numpy(np.asarray(ys, dtype=np.int64))
        return (self.y.images[index] + torch.from_numpy(xs).float()).clamp(0.0, 1.0)

    def __call__(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray | None = None) -> np.ndarray:
        """Risks (n,) float64; seeds are accepted for the scenario protocol and unused."""
        index = torch.from_numpy(np.asarray(ys, dtype=np.int64))
        with torch.inference_mode():
            logits = self.classifier(self.disturbed(xs, ys))
            return margin_risk(logits, self.y.labels[index]).double().numpy()
