"""Shared helpers for the risk benchmarks: the machine description and results-file header."""

from __future__ import annotations

import platform
import shlex
import sys
from datetime import datetime, timezone

import numpy as np


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as info:
            cpu = next(line.split(":", 1)[1].strip() for line in info if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    import os

    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def header(title: str) -> str:
    command = " ".join(shlex.quote(arg) for arg in [sys.executable.split("/")[-1], *sys.argv])
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return f"# {title}\n\n- Machine: {machine()}\n- Command: `{command}`\n- Date: {stamp}\n\n"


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
