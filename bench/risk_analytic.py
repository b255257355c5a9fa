"""Multi-level splitting against exact failure probabilities, over independent runs.

    python bench/risk_analytic.py --runs 30
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.report import header
from bench.risk_common import run_statistics
from services.risk.empirical import EmpiricalSet, GraphProposal, KnnGraph
from services.risk.evaluation import run
from services.risk.problems import PROBLEMS, AnalyticProblem, make_problem
from services.risk.splitting import MultilevelSplitting, SplittingConfig, YSpace

DEFAULT_PROBLEMS = ["linear-d2-b3", "linear-d2-b5", "linear-d10-b5", "linear-d100-p1e-6", "linear-d100-b5",
                    "four-branch", "box-gaussian-b3", "shifted-linear-d2-b4", "shifted-linear-d10-b5"]


def splitting_for(problem: AnalyticProblem, config: SplittingConfig, seed: int) -> MultilevelSplitting:
    y_space = None
    if problem.y_embedding is not None:
        graph = KnnGraph.from_embedding(problem.y_embedding, k=5)
        y_space = YSpace(EmpiricalSet(graph.size), GraphProposal(graph, uniform_weight=0.05))
    return MultilevelSplitting(config, problem.x_prior, y_space, seed=seed)


def main(problems: list[str], runs: int, samples_per_level: int, level_probability: float, out: Path) -> None:
    rows = []
    for name in tqdm(problems, desc="problems"):
        problem = make_problem(name)
        config = SplittingConfig(problem.threshold, samples_per_level, level_probability)
        results = [run(splitting_for(problem, config, seed), problem.risk) for seed in tqdm(range(runs), leave=False)]
        estimates = np.array([r.probability for r in results])
        covered = np.array([r.ci_low <= problem.exact_probability <= r.ci_high for r in results])
        stats = run_statistics(estimates, problem.exact_probability, covered)
        evaluations = np.mean([r.n_evaluations for r in results])
        reported = np.mean([r.coefficient_of_variation for r in results])
        rows.append(
            f"| {problem.name} | {problem.exact_probability:.4e} | {stats['mean']:.4e} | {stats['rel_bias']:+.3f} "
            f"({stats['bias_in_se']:+.1f} SE) | {stats['rel_rmse']:.3f} | {reported:.3f} | {stats['coverage']:.2f} | "
            f"{evaluations:,.0f} | {stats['naive_n']:,.0f} |"
        )
    text = header("Risk: multi-level splitting on analytic problems") + (
        f"{runs} independent runs per problem (seeds 0..{runs - 1}), N = {samples_per_level} per level, "
        f"p0 = {level_probability}, one MCMC step per sample, X moves adapted as in aCS (conditional sampling "
        "for Gaussian coordinates, a folded random walk for box ones). CI method: "
        f"{results[0].ci_method}, 95%.\n\n"
        "| problem | exact P | mean | rel. bias | rel. RMSE | mean reported c.o.v. | 95% CI coverage | "
        "evaluations | naive-MC n for same rel. std |\n|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(text)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--problems", nargs="+", default=DEFAULT_PROBLEMS, choices=list(PROBLEMS))
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--samples-per-level", type=int, default=1000)
    parser.add_argument("--level-probability", type=float, default=0.1)
    parser.add_argument("--out", type=Path, default=Path("bench/results/risk_analytic.md"))
    args = parser.parse_args()
    main(args.problems, args.runs, args.samples_per_level, args.level_probability, args.out)
