"""Splitting on a semi-empirical problem whose kNN graph over Y is disconnected (clustered-shifted-linear d=2,
beta=4, M=200 in 4 clusters, k=5), against its exact probability: the graph proposal with and without uniform
jumps over Y (exact Hastings ratio), and uniform Y moves. Targets: bias within 2 standard errors over >= 1,000
runs for the graph proposal with jumps; its relative variance against uniform Y.

    python -m bench.risk_disconnected --runs 1000
"""

from __future__ import annotations

import argparse

import numpy as np
from tqdm import tqdm

from bench.report import write
from bench.risk_common import run_statistics
from services.risk.empirical import EmpiricalSet, GraphProposal, KnnGraph, UniformProposal
from services.risk.evaluation import run
from services.risk.problems import make_problem
from services.risk.splitting import MultilevelSplitting, SplittingConfig, YSpace

PROBLEM = "clustered-shifted-linear-d2-b4"
K = 5
SAMPLES_PER_LEVEL = 500


def proposals(graph: KnnGraph) -> dict:
    return {"graph, 5 % uniform jumps": GraphProposal(graph, 0.05), "graph, no jumps": GraphProposal(graph, 0.0),
            "uniform Y moves": UniformProposal(graph.size)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=1000)
    args = parser.parse_args()
    problem = make_problem(PROBLEM)
    graph = KnnGraph.from_embedding(problem.y_embedding, K)
    rows = []
    for name, proposal in proposals(graph).items():
        estimates, covered, evaluations = [], [], []
        for seed in tqdm(range(args.runs), desc=name):
            splitting = MultilevelSplitting(SplittingConfig(problem.threshold, SAMPLES_PER_LEVEL), problem.x_prior,
                                            YSpace(EmpiricalSet(graph.size), proposal), seed=seed)
            result = run(splitting, problem.risk)
            estimates.append(result.probability)
            covered.append(result.ci_low <= problem.exact_probability <= result.ci_high)
            evaluations.append(result.n_evaluations)
        stats = run_statistics(np.array(estimates), problem.exact_probability, np.array(covered))
        rows.append((name, stats, float(np.mean(evaluations))))
    body = (f"`{problem.name}`: exact P = {problem.exact_probability:.4e}; kNN graph (k = {K}) over the embedding has "
            f"**{graph.n_components()} connected components**. N = {SAMPLES_PER_LEVEL} per level, p0 = 0.1, {args.runs} runs "
            "(seeds 0..) per proposal.\n\n"
            "| Y proposal | mean | rel. bias (in SE) | relative variance | 95 % CI coverage | evaluations |\n|---|---|---|---|---|---|\n"
            + "".join(f"| {name} | {s['mean']:.4e} | {s['rel_bias']:+.3f} ({s['bias_in_se']:+.1f} SE) | {s['rel_rmse']**2:.3f} | "
                      f"{s['coverage']:.3f} | {n:,.0f} |\n" for name, s, n in rows)
            + "\nRelative variance here is the mean squared relative error against the exact P (bias included).\n")
    write("risk_disconnected", "Risk: splitting on a disconnected kNN graph", body)


if __name__ == "__main__":
    main()
