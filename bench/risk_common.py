"""Shared by the risk benchmarks: run statistics against the exact probability, risk workers on loopback and their
throughput."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from common.bus import free_loopback_endpoint
from common.messages import EvaluateRequest
from services.supervisor import Supervisor


def spawn_risk_workers(n: int) -> Supervisor:
    """A private router and ``n`` `kpam risk worker` processes on loopback (logs in a temporary folder)."""
    sup = Supervisor(free_loopback_endpoint(), Path(tempfile.mkdtemp(prefix="kpam-bench-")))
    sup.start("router", ["router", "--listen", sup.endpoint])
    for i in range(n):
        sup.start(f"worker{i}", ["risk", "worker", "--instance", f"w{i}", "--connect", sup.endpoint])
    return sup


def rate(pool, req: EvaluateRequest) -> float:
    """Evaluations per second for one batch through ``pool``."""
    got = []
    started = time.perf_counter()
    pool.evaluate(req, lambda part, reply: got.append(len(reply.risks)))
    assert sum(got) == len(req.indices)
    return len(req.indices) / (time.perf_counter() - started)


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
