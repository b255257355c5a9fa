"""Peer estimator on the same analytic problems at the same budget: OpenTURNS SubsetSampling
(1,000 samples per level as 10 blocks of 100, p0 = 0.1), evaluations counted in our own wrapper.
Bench-only dependency: `pip install openturns==1.27.post1`.

    python bench/risk_peers.py --runs 30
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import openturns as ot
from tqdm import tqdm

from bench.report import header
from bench.risk_common import run_statistics
from services.risk.problems import PROBLEMS, AnalyticProblem, make_problem

DEFAULT_PROBLEMS = ["linear-d10-b5", "linear-d100-p1e-6", "four-branch"]


class CountedRisk:
    """Our risk as an OpenTURNS sample function, counting every point it evaluates."""

    def __init__(self, problem: AnalyticProblem) -> None:
        self.problem = problem
        self.n_evaluations = 0

    def __call__(self, sample) -> list[list[float]]:
        xs = np.asarray(sample, dtype=float)
        self.n_evaluations += len(xs)
        return self.problem.risk(xs, np.zeros(len(xs), dtype=int))[:, None].tolist()


def openturns_run(problem: AnalyticProblem, seed: int) -> tuple[float, float, float, int]:
    """(estimate, ci_low, ci_high, evaluations) from one SubsetSampling run."""
    ot.RandomGenerator.SetSeed(seed)
    counted = CountedRisk(problem)
    dim = problem.x_prior.dim
    function = ot.PythonFunction(dim, 1, func_sample=counted)
    output = ot.CompositeRandomVector(function, ot.RandomVector(ot.Normal(dim)))
    event = ot.ThresholdEvent(output, ot.GreaterOrEqual(), problem.threshold)
    algorithm = ot.SubsetSampling(event)
    algorithm.setMaximumOuterSampling(10)
    algorithm.setBlockSize(100)
    algorithm.setConditionalProbability(0.1)
    algorithm.run()
    result = algorithm.getResult()
    estimate = result.getProbabilityEstimate()
    half = result.getConfidenceLength(0.95) / 2.0
    return estimate, estimate - half, estimate + half, counted.n_evaluations


def main(problems: list[str], runs: int, out: Path) -> None:
    rows = []
    for name in tqdm(problems, desc="problems"):
        problem = make_problem(name)
        outcomes = np.array([openturns_run(problem, seed) for seed in tqdm(range(runs), leave=False)])
        estimates = outcomes[:, 0]
        covered = (outcomes[:, 1] <= problem.exact_probability) & (problem.exact_probability <= outcomes[:, 2])
        stats = run_statistics(estimates, problem.exact_probability, covered)
        rows.append(
            f"| OpenTURNS {ot.__version__} SubsetSampling | {problem.name} | {problem.exact_probability:.4e} | "
            f"{stats['mean']:.4e} | {stats['rel_bias']:+.3f} ({stats['bias_in_se']:+.1f} SE) | {stats['rel_rmse']:.3f} | "
            f"{stats['coverage']:.2f} | {outcomes[:, 3].mean():,.0f} |"
        )
    text = header("Risk: peer subset-simulation estimators") + (
        f"{runs} runs per problem (seeds 0..{runs - 1}); 1,000 samples per level (10 blocks of 100), p0 = 0.1; "
        "CI: OpenTURNS' own 95% confidence length (normal).\n\n"
        "| estimator | problem | exact P | mean | rel. bias | rel. RMSE | 95% CI coverage | evaluations |\n"
        "|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(text)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--problems", nargs="+", default=DEFAULT_PROBLEMS, choices=list(PROBLEMS))
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--out", type=Path, default=Path("bench/results/risk_peers.md"))
    args = parser.parse_args()
    main(args.problems, args.runs, args.out)
