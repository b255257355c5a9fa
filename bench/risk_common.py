"""Shared by the risk benchmarks: run statistics against the exact probability."""

from __future__ import annotations

import numpy as np


def run_statistics(estimates: np.ndarray, exact: float, covered: np.ndarray) -> dict[str, float]:
    """Mean, relative bias (and in standard errors), relative RMSE, coverage, naive-MC equivalent n."""
    runs = len(estimates)
    relative_std = estimates.std(ddof=1) / exact
    return {
        "mean": estimates.mean(),
        "rel_bias": estimates.mean() / exact - 1.0,
        "bias_in_se": (estimates.mean() - exact) / (estimates.std(ddof=1) / np.sqrt(runs)),
        "rel_rmse": float(np.sqrt(np.mean((estimates / exact - 1.0) ** 2))),
        "coverage": covered.mean(),
        "naive_n": (1.0 - exact) / (exact * relative_std**2) if relative_std > 0 else np.inf,
    }
