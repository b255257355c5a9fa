"""Bias check of multi-level splitting on X x Y (digits): many seeded runs of one cell of
`bench.risk_digits` part (b), graph proposal against uniform proposal in Y, each mean against the
stratified Monte Carlo reference (its standard error included in the z-score).

    python -m bench.risk_digits_bias --rho 0.2 --threshold 0 --runs 400   # ~2 minutes on 2 cores
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from bench.report import write
from bench.risk_digits import Settings, load, splitting_estimates, stratified_reference


def main(rho: float, threshold: float, runs: int, draws_per_y: int) -> None:
    torch.set_num_threads(1)  # as bench.risk_digits
    settings = Settings(estimate_runs=runs)
    loaded = load(rho, settings.knn)
    reference, reference_se = stratified_reference(loaded, [threshold], draws_per_y)[threshold]
    rows = []
    for name, graph in (("graph", True), ("uniform", False)):
        estimates = splitting_estimates(loaded, threshold, graph, settings)[:, 0]
        se = np.hypot(estimates.std(ddof=1) / np.sqrt(runs), reference_se)
        rows.append(
            f"| {name} | {estimates.mean():.4e} | {estimates.mean() / reference - 1.0:+.3f} | "
            f"{(estimates.mean() - reference) / se:+.1f} | {np.mean(estimates < reference):.2f} |"
        )
    body = (
        f"{runs} runs per proposal (seeds 0..{runs - 1}), settings of `bench.risk_digits` part (b) (graph "
        f"uniform weight {settings.graph_uniform_weight}). Stratified reference: {draws_per_y} prior draws of x "
        f"on every y: {reference:.4e} ± {reference_se:.1e}.\n\n"
        "| proposal in Y | mean | rel. bias | z (run SE and reference SE) | share of runs below the reference |\n"
        "|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )
    write(f"risk_digits_bias_rho{rho:g}_t{threshold:g}", f"Risk: bias of splitting on digits, rho = {rho:g}, threshold {threshold:g}", body)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rho", type=float, default=0.2, help="L-infinity disturbance radius (a digits scenario)")
    parser.add_argument("--threshold", type=float, default=0.0, help="risk threshold")
    parser.add_argument("--runs", type=int, default=400, help="seeded runs per proposal")
    parser.add_argument("--draws-per-y", type=int, default=1000, help="reference draws of x on every y")
    args = parser.parse_args()
    main(args.rho, args.threshold, args.runs, args.draws_per_y)
