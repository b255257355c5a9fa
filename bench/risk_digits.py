"""Thesis fig. 7-5 on the digits scenarios (`digits/linf-<rho>`): the kNN graph over Y (VAE latent
means) against random search in Y, at equal budgets counted in risk evaluations.

(a) Failure search (alg. 3, inner multi-level splitting per y, vertex risk = max risk met) with
    `Expansion.GRAPH` against `Expansion.RANDOM`: distinct y with at least one x reaching the
    threshold, for several rho and risk thresholds (higher threshold = rarer, "confidently wrong").
(b) Multi-level splitting on X x Y (alg. 4 and 5) with the graph proposal in Y against the
    uniform proposal in Y (the "random search in Y" baseline of sec. 7.5): relative variance
    var / mean^2 of the failure-rate estimate over seeded runs. A stratified Monte Carlo
    reference (draws per y, every y) checks the means.

    python -m bench.risk_digits            # ~12 minutes on 2 cores
    python -m bench.risk_digits --quick    # a smoke run
    python -m bench.risk_digits --search-only 0.1 --runs 30   # (a) alone for one rho, to its own file
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from bench.report import RESULTS, write  # noqa: E402
from services.risk.empirical import GraphProposal, KnnGraph, UniformProposal  # noqa: E402
from services.risk.evaluation import run  # noqa: E402
from services.risk.scenarios import Scenario, SeededRisk, make_scenario  # noqa: E402
from services.risk.search import Expansion, FailureSearch, SearchConfig  # noqa: E402
from services.risk.splitting import MultilevelSplitting, SplittingConfig, YSpace  # noqa: E402

SEARCH_CELLS = {0.1: (0.0, 1.0, 2.0), 0.2: (0.0, 3.0, 6.0, 9.0), 0.3: (0.0, 4.0, 8.0, 12.0)}  # rho: thresholds
ESTIMATE_CELLS = ((0.05, 0.0), (0.1, 0.0), (0.2, 0.0), (0.3, 0.0), (0.3, 4.0), (0.3, 8.0))  # (rho, threshold)


@dataclass(frozen=True)
class Settings:
    runs: int = 10  # per algorithm and cell, seeds 0..runs-1
    knn: int = 10
    search_budget: int = 20_000
    search_samples_per_level: int = 50
    search_max_levels: int = 4
    exploration_probability: float = 0.05
    estimate_runs: int = 20
    samples_per_level: int = 1000
    level_probability: float = 0.1
    graph_uniform_weight: float = 0.05
    reference_draws_per_y: int = 1000


@dataclass(frozen=True, eq=False)
class Loaded:
    scenario: Scenario
    risk: SeededRisk
    graph: KnnGraph

    def evaluate(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        return self.risk(xs, ys, np.zeros(len(ys), dtype=np.uint64))


def load(rho: float, knn: int) -> Loaded:
    scenario = make_scenario(f"digits/linf-{rho:g}")
    return Loaded(scenario, scenario.make_risk(), KnnGraph.from_embedding(scenario.y_embedding, k=knn))


def search_counts(loaded: Loaded, threshold: float, expansion: Expansion, s: Settings) -> np.ndarray:
    """(runs, 2): distinct failing y and evaluations of each seeded run."""
    inner = SplittingConfig(threshold, s.search_samples_per_level, max_levels=s.search_max_levels)
    config = SearchConfig(s.search_budget, inner, expansion=expansion, exploration_probability=s.exploration_probability)
    rows = []
    for seed in range(s.runs):
        search = FailureSearch(config, loaded.scenario.x_prior, loaded.scenario.y_set, loaded.graph, seed=seed)
        result = run(search, loaded.evaluate)
        rows.append((result.n_distinct_failing_ys(), result.n_evaluations))
    return np.array(rows, dtype=float)


def splitting_estimates(loaded: Loaded, threshold: float, graph: bool, s: Settings) -> np.ndarray:
    """(runs, 2): estimate and evaluations of each seeded run on X x Y."""
    size = loaded.scenario.y_set.size
    proposal = GraphProposal(loaded.graph, s.graph_uniform_weight) if graph else UniformProposal(size)
    y_space = YSpace(loaded.scenario.y_set, proposal)
    config = SplittingConfig(threshold, s.samples_per_level, s.level_probability)
    rows = []
    for seed in range(s.estimate_runs):
        result = run(MultilevelSplitting(config, loaded.scenario.x_prior, y_space, seed=seed), loaded.evaluate)
        rows.append((result.probability, result.n_evaluations))
    return np.array(rows, dtype=float)


def stratified_reference(loaded: Loaded, thresholds: list[float], draws: int, seed: int = 12345) -> dict:
    """P[r >= t] for each t from `draws` prior draws of x on every y (mean over y), with its std error."""
    rng = np.random.default_rng(seed)
    size = loaded.scenario.y_set.size
    hits = np.zeros((len(thresholds), size))
    chunk = max(1, 200_000 // size)
    for start in range(0, draws, chunk):
        n = min(chunk, draws - start)
        ys = np.repeat(np.arange(size), n)
        risks = loaded.evaluate(loaded.scenario.x_prior.sample(rng, len(ys)), ys).reshape(size, n)
        hits += np.stack([(risks >= t).sum(axis=1) for t in thresholds])
    p_y = hits / draws
    return {t: (p.mean(), np.sqrt((p * (1 - p)).sum() / draws) / size) for t, p in zip(thresholds, p_y)}


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.2f}" if b > 0 else "n/a"


def part_a(s: Settings, rhos: tuple[float, ...] = tuple(SEARCH_CELLS)) -> tuple[str, dict]:
    rows, curves = [], {}
    cells = [(rho, t) for rho, ts in SEARCH_CELLS.items() if rho in rhos for t in ts]
    loaded = {}
    for rho, t in tqdm(cells, desc="(a) failure search"):
        loaded.setdefault(rho, load(rho, s.knn))
        graph = search_counts(loaded[rho], t, Expansion.GRAPH, s)
        random = search_counts(loaded[rho], t, Expansion.RANDOM, s)
        curves.setdefault(rho, []).append((t, graph[:, 0], random[:, 0]))
        rows.append(
            f"| {rho:g} | {t:g} | {graph[:, 0].mean():.1f} ± {graph[:, 0].std(ddof=1):.1f} | "
            f"{random[:, 0].mean():.1f} ± {random[:, 0].std(ddof=1):.1f} | "
            f"{_ratio(graph[:, 0].mean(), random[:, 0].mean())} | {graph[:, 1].mean():,.0f} | {random[:, 1].mean():,.0f} |"
        )
    table = (
        "| rho | threshold | graph: distinct failing y | random: distinct failing y | ratio | graph evals | "
        "random evals |\n|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )
    return table, curves


def part_b(s: Settings) -> tuple[str, list]:
    rows, points, loaded, references = [], [], {}, {}
    for rho, t in tqdm(ESTIMATE_CELLS, desc="(b) failure-rate estimation"):
        if rho not in loaded:
            loaded[rho] = load(rho, s.knn)
            thresholds = sorted({th for r, th in ESTIMATE_CELLS if r == rho})
            references[rho] = stratified_reference(loaded[rho], thresholds, s.reference_draws_per_y)
        graph = splitting_estimates(loaded[rho], t, True, s)
        uniform = splitting_estimates(loaded[rho], t, False, s)
        relvar = [e[:, 0].var(ddof=1) / e[:, 0].mean() ** 2 for e in (graph, uniform)]
        ref, ref_se = references[rho][t]
        points.append((rho, t, ref, *relvar))
        rows.append(
            f"| {rho:g} | {t:g} | {ref:.3e} ± {ref_se:.1e} | {graph[:, 0].mean():.3e} | {uniform[:, 0].mean():.3e} | "
            f"{relvar[0]:.3f} | {relvar[1]:.3f} | {_ratio(relvar[1], relvar[0])} | {graph[:, 1].mean():,.0f} | "
            f"{uniform[:, 1].mean():,.0f} |"
        )
    table = (
        "| rho | threshold | stratified MC reference | graph: mean | uniform: mean | graph: rel. var | "
        "uniform: rel. var | variance ratio (uniform / graph) | graph evals | uniform evals |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n" + "\n".join(rows) + "\n"
    )
    return table, points


def plot_a(curves: dict, path) -> None:
    fig, axes = plt.subplots(1, len(curves), figsize=(4.2 * len(curves), 3.6), squeeze=False)
    for ax, (rho, cells) in zip(axes[0], curves.items()):
        ts = [c[0] for c in cells]
        for index, (label, style) in enumerate((("graph (alg. 3)", "o-"), ("random y", "s--")), start=1):
            values = [c[index] for c in cells]
            ax.errorbar(ts, [v.mean() for v in values], yerr=[v.std(ddof=1) for v in values], fmt=style,
                        capsize=3, label=label)
        ax.set(title=f"rho = {rho:g}", xlabel="risk threshold", ylabel="distinct failing y")
        ax.legend()
    fig.suptitle("(a) failure search at equal budget")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_b(points: list, path) -> None:
    fig, ax = plt.subplots(figsize=(5.5, 4))
    labels = [f"rho={p[0]:g}\nt={p[1]:g}" for p in points]
    x = np.arange(len(points))
    ax.semilogy(x, [p[3] for p in points], "o-", label="graph proposal in Y")
    ax.semilogy(x, [p[4] for p in points], "s--", label="uniform proposal in Y")
    ax.set_xticks(x, labels, fontsize=8)
    ax.set(ylabel="relative variance of the estimate", title="(b) failure-rate estimation at equal N")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(s: Settings) -> None:
    table_a, curves = part_a(s)
    table_b, points = part_b(s)
    RESULTS.mkdir(exist_ok=True)
    plot_a(curves, RESULTS / "risk_digits_a.png")
    plot_b(points, RESULTS / "risk_digits_b.png")
    body = (
        "Scenarios `digits/linf-<rho>`: noise-trained 64-128-128-10 MLP on scikit-learn digits in [0, 1]; "
        "Y = the 1,792 digits it gets right undisturbed; X = uniform disturbance in [-rho, rho]^64, image "
        "clip(y + x, 0, 1); risk = max wrong-class logit - correct-class logit (r >= 0: misclassified; higher "
        f"thresholds: confidently wrong). Graph: undirected {s.knn}-NN over the VAE latent means (8-d). "
        "Budgets are counted in classifier evaluations.\n\n"
        f"## (a) Failure search (fig. 7-5a)\n\n{s.runs} runs per cell (seeds 0..{s.runs - 1}), budget "
        f"{s.search_budget:,} evaluations each; inner splitting per y: N = {s.search_samples_per_level}, p0 = 0.1, "
        f"at most {s.search_max_levels} levels; vertex risk = max risk met; graph expansion explores a random "
        f"unvisited y with probability {s.exploration_probability}. Mean ± std over runs.\n\n"
        f"{table_a}\n![(a)](risk_digits_a.png)\n\n"
        f"## (b) Failure-rate estimation (fig. 7-5b)\n\n{s.estimate_runs} runs per cell and proposal "
        f"(seeds 0..{s.estimate_runs - 1}); multi-level splitting on X x Y with N = {s.samples_per_level}, "
        f"p0 = {s.level_probability}, one MCMC step per sample, X and Y moves chosen with probability 1/2 each; "
        f"graph proposal blended with uniform weight {s.graph_uniform_weight}. Relative variance = sample "
        "variance / mean^2 over runs. Reference: stratified Monte Carlo, "
        f"{s.reference_draws_per_y} prior draws of x on every y (± its standard error).\n\n"
        f"{table_b}\n![(b)](risk_digits_b.png)\n"
    )
    write("risk_digits", "Risk: empirical-Y proof of concept on digits (thesis fig. 7-5)", body)


if __name__ == "__main__":
    defaults = Settings()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=defaults.runs, help="failure-search runs per cell and algorithm")
    parser.add_argument("--estimate-runs", type=int, default=defaults.estimate_runs,
                        help="splitting runs per cell and proposal")
    parser.add_argument("--search-budget", type=int, default=defaults.search_budget)
    parser.add_argument("--quick", action="store_true", help="3 runs, small budgets: checks the pipeline only")
    parser.add_argument("--search-only", type=float, choices=list(SEARCH_CELLS), metavar="RHO",
                        help="only part (a), for this rho, written to risk_digits_a_rho<RHO>.md")
    args = parser.parse_args()
    if args.quick:
        settings = Settings(runs=3, estimate_runs=3, search_budget=3000, reference_draws_per_y=20)
    else:
        settings = Settings(runs=args.runs, estimate_runs=args.estimate_runs, search_budget=args.search_budget)
    torch.set_num_threads(1)
    if args.search_only is not None:
        table, _ = part_a(settings, (args.search_only,))
        write(f"risk_digits_a_rho{args.search_only:g}", f"Risk: digits failure search (fig. 7-5a), rho = {args.search_only:g}",
              f"{settings.runs} runs per cell (seeds 0..{settings.runs - 1}), budget {settings.search_budget:,} "
              f"evaluations each, otherwise as `python -m bench.risk_digits` part (a).\n\n{table}")
    else:
        main(settings)
