"""Peer subset-simulation estimators on the same analytic problems at the same budget, with
evaluations counted in our own wrappers:
- OpenTURNS SubsetSampling: 1,000 samples per level as 10 blocks of 100, p0 = 0.1;
- UQpy SubsetSimulation with ModifiedMetropolisHastings (standard normal marginals and
  component-wise standard normal proposals, UQpy's defaults), 1,000 per level, p0 = 0.1,
  i.i.d. first level passed as samples_init, at most 10 levels (UQpy's default).
Bench-only dependencies: `pip install openturns==1.27.post1`; UQpy 4.2.1 installed with
`--no-deps` plus `beartype==0.23.1 fire==0.7.1 torchinfo==1.8.0 "setuptools<81"` (UQpy imports
pkg_resources).

    python -m bench.risk_peers --runs 30
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.report import RESULTS, header, write
from bench.risk_common import run_statistics
from services.risk.problems import PROBLEMS, AnalyticProblem, make_problem

DEFAULT_PROBLEMS = ["linear-d10-b5", "linear-d100-p1e-6", "four-branch"]

Outcome = tuple[float, float, float, int]  # (estimate, ci_low, ci_high, evaluations)


def openturns_run(problem: AnalyticProblem, seed: int) -> Outcome:
    """One OpenTURNS SubsetSampling run; CI from its own 95% confidence length (normal)."""
    import openturns as ot

    evaluations = 0

    def counted(sample) -> list[list[float]]:
        nonlocal evaluations
        xs = np.asarray(sample, dtype=float)
        evaluations += len(xs)
        return problem.risk(xs, np.zeros(len(xs), dtype=int))[:, None].tolist()

    ot.RandomGenerator.SetSeed(seed)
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
    return estimate, estimate - half, estimate + half, evaluations


def uqpy_run(problem: AnalyticProblem, seed: int) -> Outcome:
    """One UQpy SubsetSimulation run; CI normal from its dependent-chains c.o.v."""
    from UQpy.distributions import Normal
    from UQpy.reliability import SubsetSimulation
    from UQpy.run_model import RunModel
    from UQpy.sampling import ModifiedMetropolisHastings

    class CountedModel(RunModel):
        """RunModel's interface (run, qoi_list) over our vectorised risk, counting evaluations.
        UQpy fails where the performance function is <= 0: g = threshold - r."""

        def __init__(self) -> None:  # RunModel's own __init__ wants a model script
            self.qoi_list: list[float] = []
            self.n_evaluations = 0

        def run(self, samples=None, append_samples=True) -> None:
            xs = np.atleast_2d(samples)
            self.n_evaluations += len(xs)
            self.qoi_list.extend((problem.threshold - problem.risk(xs, np.zeros(len(xs), dtype=int))).tolist())

    dim = problem.x_prior.dim
    model = CountedModel()
    sampler = ModifiedMetropolisHastings(
        log_pdf_target=[Normal().log_pdf] * dim, dimension=dim, n_chains=100, random_state=seed
    )
    samples_init = problem.x_prior.sample(np.random.default_rng(seed), 1000)
    result = SubsetSimulation(model, sampler, samples_init, conditional_probability=0.1, nsamples_per_subset=1000,
                              max_level=10)
    estimate = float(result.failure_probability)
    half = 1.96 * estimate * float(result.dependent_chains_CoV)
    return estimate, estimate - half, estimate + half, model.n_evaluations


def _version(module: str) -> str:
    from importlib.metadata import version

    return version(module)


ESTIMATORS: dict[str, tuple[str, Callable[[AnalyticProblem, int], Outcome]]] = {
    "openturns": ("OpenTURNS {} SubsetSampling", openturns_run),
    "uqpy": ("UQpy {} SubsetSimulation (MMH)", uqpy_run),
}
DISTRIBUTIONS = {"openturns": "openturns", "uqpy": "UQpy"}


def append_rows(rows: list[str], note: str) -> Path:
    """Add rows after the last table row of the existing results file, with a note on how they were made."""
    path = RESULTS / "risk_peers.md"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; run without --append first")
    lines = path.read_text().rstrip("\n").split("\n")
    last_row = max(i for i, line in enumerate(lines) if line.startswith("|"))
    lines[last_row + 1 : last_row + 1] = rows
    path.write_text("\n".join(lines) + f"\n\n{note}\n")
    print(path.read_text())
    return path


def main(estimators: list[str], problems: list[str], runs: int, append: bool) -> None:
    rows = []
    for key in estimators:
        label, estimate = ESTIMATORS[key]
        label = label.format(_version(DISTRIBUTIONS[key]))
        for name in tqdm(problems, desc=key):
            problem = make_problem(name)
            outcomes = np.array([estimate(problem, seed) for seed in tqdm(range(runs), leave=False)])
            covered = (outcomes[:, 1] <= problem.exact_probability) & (problem.exact_probability <= outcomes[:, 2])
            stats = run_statistics(outcomes[:, 0], problem.exact_probability, covered)
            rows.append(
                f"| {label} | {problem.name} | {problem.exact_probability:.4e} | {stats['mean']:.4e} | "
                f"{stats['rel_bias']:+.3f} ({stats['bias_in_se']:+.1f} SE) | {stats['rel_rmse']:.3f} | "
                f"{stats['coverage']:.2f} | {outcomes[:, 3].mean():,.0f} |"
            )
    if append:
        command = header("").split("Command: ", 1)[1].split("\n", 1)[0]
        stamp = header("").split("Date: ", 1)[1].split("\n", 1)[0]
        append_rows(rows, f"Rows for {', '.join(estimators)} ({runs} runs) appended by {command} on {stamp}.")
        return
    body = (
        f"{runs} runs per problem (seeds 0..{runs - 1}); 1,000 samples per level, p0 = 0.1. OpenTURNS: 10 blocks "
        "of 100, CI from its own 95% confidence length (normal). UQpy: 100 chains of 10, CI normal with its "
        "dependent-chains c.o.v.\n\n"
        "| estimator | problem | exact P | mean | rel. bias | rel. RMSE | 95% CI coverage | evaluations |\n"
        "|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )
    write("risk_peers", "Risk: peer subset-simulation estimators", body)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--estimators", nargs="+", default=list(ESTIMATORS), choices=list(ESTIMATORS))
    parser.add_argument("--problems", nargs="+", default=DEFAULT_PROBLEMS, choices=list(PROBLEMS))
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--append", action="store_true", help="add the rows to the existing results file's table")
    args = parser.parse_args()
    main(args.estimators, args.problems, args.runs, args.append)
