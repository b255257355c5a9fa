"""Train/test splits of procedural instances, by instance seed.

An instance of any category is its ``instance_seed`` (``ObjectSpec.instance_seed``), so a split is a
range of seeds: data for training draws instances from ``SPLITS["train"]``, held-out evaluation from
``SPLITS["test"]``, and no test instance is ever seen in training. (``common.scenes`` draws its
instances from [0, 2**62), which overlaps both: use these ranges wherever held-out instances matter.)
"""

from __future__ import annotations

import numpy as np

from common.errors import ErrorCode, KpamError

SPLITS: dict[str, range] = {"train": range(0, 10**6), "test": range(10**6, 2 * 10**6)}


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
