"""Train, val and test splits of procedural instances, by instance seed.

An instance of any category is its ``instance_seed`` (``ObjectSpec.instance_seed``), so a split is a
range of seeds, and the three ranges are disjoint:
- ``train``: the instances training data is rendered from;
- ``val``: development. Every choice (a constant, a search width, an ablation, a network, its epochs)
  is made on val trials and val views;
- ``test``: reporting only, on seeds run for the first time after the choices (docs/results.md,
  "Evaluation protocol").
No val or test instance is ever seen in training. (``common.scenes.single_object_scene`` draws from
[0, 2**62), outside every split but by chance: use these ranges wherever held-out instances matter.)
"""

from __future__ import annotations

import numpy as np

from common.errors import ErrorCode, KpamError

SPLITS: dict[str, range] = {"train": range(0, 10**6), "test": range(10**6, 2 * 10**6), "val": range(2 * 10**6, 3 * 10**6)}


def split_range(split: str) -> range:
    """The instance seeds of ``split``; an unknown name is INVALID_FIELD listing the known ones."""
    try:
        return SPLITS[split]
    except KeyError:
        raise KpamError(ErrorCode.INVALID_FIELD, f"unknown split {split!r}; known: {sorted(SPLITS)}") from None


def draw_instance_seed(split: str, rng: np.random.Generator) -> int:
    """A uniformly random instance seed of ``split``."""
    seeds = split_range(split)
    return int(rng.integers(seeds.start, seeds.stop))


def split_of(instance_seed: int) -> str | None:
    """The split an instance seed belongs to, or None when it is in none."""
    return next((name for name, seeds in SPLITS.items() if instance_seed in seeds), None)
