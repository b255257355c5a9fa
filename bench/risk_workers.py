"""Risk workers over the bus: per-worker throughput against the same risk in-process, and two
workers against one, for a risk costing ~10 ms of CPU (scenario bench/linear-d10-b5-10ms).
Targets: bus / in-process >= 0.8 per worker; 2 workers / 1 worker >= 1.7."""

from __future__ import annotations

import argparse

import numpy as np

from bench.report import write
from bench.risk_common import rate, spawn_risk_workers
from common.bus import Bus, BusConfig
from common.messages import EvaluateRequest
from services.risk.pool import BusPool, LocalPool
from services.risk.scenarios import make_scenario

SCENARIO = "bench/linear-d10-b5-10ms"


def batch(n: int, seed: int) -> EvaluateRequest:
    rng = np.random.default_rng(seed)
    xs = make_scenario(SCENARIO).x_prior.sample(rng, n)
    return EvaluateRequest("bench", SCENARIO, np.arange(n), np.arange(n), xs, np.zeros(n, dtype=int))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--evaluations", type=int, default=400, help="evaluations per measurement")
    parser.add_argument("--batch-size", type=int, default=20, help="evaluations per request to a worker")
    parser.add_argument("--repeats", type=int, default=3, help="measurements per case (alternated)")
    args = parser.parse_args()
    sup = spawn_risk_workers(2)
    rates = {"in-process": [], "1 worker": [], "2 workers": []}
    try:
        with Bus(BusConfig(connect=(sup.endpoint,))) as bus:
            pool = BusPool(bus, args.batch_size)
            pool.wait_for(2, timeout=60)
            local = LocalPool(args.batch_size)
            one = BusPool(bus, args.batch_size, only=frozenset({"w0"}))
            rate(local, batch(20, 0)), rate(one, batch(20, 0)), rate(pool, batch(40, 0))  # warm up: scenarios load
            for r in range(args.repeats):
                req = batch(args.evaluations, r)
                rates["in-process"].append(rate(local, req))
                rates["1 worker"].append(rate(one, req))
                rates["2 workers"].append(rate(pool, req))
            pool.close()
            one.close()
    finally:
        sup.stop()
    med = {k: float(np.median(v)) for k, v in rates.items()}
    body = ("| case | evaluations/s (median of %d) |\n|---|---|\n" % args.repeats
            + "".join(f"| {k} | {v:.1f} |\n" for k, v in med.items())
            + f"\n- **one worker over the bus / in-process: {med['1 worker'] / med['in-process']:.3f}** (target ≥ 0.8)\n"
            f"- **two workers / one worker: {med['2 workers'] / med['1 worker']:.3f}** (target ≥ 1.7)\n\n"
            f"{args.evaluations} evaluations per measurement of `{SCENARIO}` (10 ms of CPU each), {args.batch_size} per request; "
            "workers are separate processes on loopback through a router; the in-process case runs the same worker core "
            "in the benchmark's process. The machine has 2 cores, shared with the dispatching process.\n")
    write("risk_workers", "Risk workers: throughput over the bus", body)


if __name__ == "__main__":
    main()
