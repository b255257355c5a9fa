"""`kpam reproduce table-8.1 | fig-8-2`: the deployed keypoint perception under texture switching (thesis 8.1.3), from
risk campaigns of the `textures/mug` scenario (services/risk/textures/scenario.py).

- ``table-8.1``: P[largest keypoint error >= t] at the four THRESHOLDS_CM. Naive Monte Carlo (NAIVE_BUDGET evaluations
  of `textures/mug`) gives the rate of every view, and apart the views where the segmentation found nothing (a
  detected miss, not a silent error: ~6e-5, a plateau above every threshold that splitting's chains rarely reach)
  and the detected views off by >= t ("N.A." where it saw none). The silent errors are estimated by multi-level
  splitting on `textures/mug/detected` (a miss scores 0) with the graph proposal in Y (kNN over the texture VAE's
  latent, GRAPH_UNIFORM_WEIGHT of its moves uniform jumps) and with uniform Y moves (the baseline): RUNS runs each,
  mean ± standard deviation, evaluations per run. One splitting run reaches the highest threshold; the lower ones
  are read from its populations (what a run to that threshold with the same seed gives). P[error >= t or no
  detection] = the misses' naive rate + the splitting estimate.
- ``whole-system``: the bound of eqs. 8.6-8.7, P[pipeline fails] <= P[fails | perception works] + P[perception fails],
  with 0-3 retries: the first term from the conditional model's 10,000-rollout campaign (PIPELINE_ROWS, their stored
  attempts), the second
  from table 8.1's naive campaign at 4 cm (and, beside it, from the pipeline's own fused look, table 8.2's row).
- ``fig-8-2``: (a) distinct failing textures (silent errors, `textures/mug/detected`) found by the failure search
  (thesis alg. 3) against random-y search at equal budgets, per threshold; (b) the relative variance of table 8.1's
  splitting estimates, graph against uniform.

THRESHOLDS_CM were chosen on a development splitting run of `textures/mug/detected` (seed 900101, not reused:
bench/results/risk/texture-tables-dev/) to span about 1e-3 to 1e-6. Each campaign is reused from the store when one of the same configuration exists (resumed where
it was interrupted). Each target writes Markdown, a PNG and provenance.json under runs/, and, unless ``--quick``,
its table into docs/results.md between ``<!-- reproduce:TARGET -->`` markers.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from common.provenance import code_commit, machine, run_commit  # noqa: E402
from services.results_doc import publish  # noqa: E402
from services.risk.perception_errors import PERCEPTION_TOL  # noqa: E402
from services.risk.reproduce import perception_row, stored_or_run, wilson  # noqa: E402
from services.risk.results import tail_probability  # noqa: E402
from services.risk.service import DEFAULT_STORE  # noqa: E402
from services.risk.store import Store  # noqa: E402

TARGETS = ("table-8.1", "fig-8-2", "whole-system")
SCENARIO = "textures/mug"  # naive Monte Carlo: every view, a miss scores RISK_NO_DETECTION
SILENT_SCENARIO = "textures/mug/detected"  # splitting and the failure search: a miss scores 0
THRESHOLDS_CM = (11.75, 14.0, 15.75, 17.0)  # the development run: 9.5e-4, 1.0e-4, 1.1e-5, 1.1e-6
SEED = 82000  # (81000 at the thresholds of 6f9ead6, with misses in the splitting) splitting run i of either proposal has seed SEED + i (common random numbers)
GRAPH_UNIFORM_WEIGHT = 0.05
MAX_LEVELS = 12  # a splitting run stops there (P 1e-12), reached or not: the keypoint error is bounded (a mug read end
# for end is off by about its height), and a run whose chains hold only a mode capped below the top threshold creeps
# up to its cap level after level (estimates of ~1e-11 and falling): the columns it did not reach read 0 either way
RESULTS = Path(__file__).parents[2] / "bench" / "results" / "risk"
PIPELINE_ROWS = RESULTS / "pipeline-10k-20261222-061242-9668df" / "evaluations.jsonl"  # the conditional model at rollout
# version 2: the 10,000-rollout campaign (table 8.2's 500-rollout row of version 1 was pipeline-rows-20261218-155036-ba6b92)


@dataclass(frozen=True)
class Budget:
    runs: int  # splitting runs per proposal
    samples_per_level: int
    naive: int  # naive evaluations
    search_runs: int
    search: int  # evaluations per failure-search run
    search_samples_per_level: int  # of each examined texture's inner splitting
    search_max_levels: int
    workers: int = 2
    batch_size: int = 25


FULL = Budget(runs=10, samples_per_level=1000, naive=50_000, search_runs=3, search=5_000, search_samples_per_level=50,
              search_max_levels=4)
QUICK = Budget(runs=2, samples_per_level=40, naive=200, search_runs=1, search=150, search_samples_per_level=20,
               search_max_levels=2, workers=1, batch_size=20)


def _header(budget: Budget, scenario: str, algorithm: str, seed: int, threshold: float, total: int) -> str:
    return (f'# kpam reproduce table-8.1 / fig-8-2\nscenario = "{scenario}"\nalgorithm = "{algorithm}"\nseed = {seed}\n'
            f'budget = {total}\nworkers = {budget.workers}\nbatch_size = {budget.batch_size}\nthreshold = {threshold}\n')


def splitting_text(budget: Budget, proposal: str, run: int) -> str:
    return (_header(budget, SILENT_SCENARIO, "splitting", SEED + run, max(THRESHOLDS_CM), 10**7)
            + f'\n[splitting]\nsamples_per_level = {budget.samples_per_level}\nmax_levels = {MAX_LEVELS}\ny_proposal = "{proposal}"\n'
            f'graph_uniform_weight = {GRAPH_UNIFORM_WEIGHT}\n')


def naive_text(budget: Budget) -> str:
    return _header(budget, SCENARIO, "naive", SEED, min(THRESHOLDS_CM), budget.naive) + '\n[naive]\ninterval = "wilson"\n'


def search_text(budget: Budget, expansion: str, threshold: float, run: int) -> str:
    return (_header(budget, SILENT_SCENARIO, "search", SEED + run, threshold, budget.search)
            + f'\n[splitting]\nmax_levels = {budget.search_max_levels}\n'
            f'\n[search]\nexpansion = "{expansion}"\nsamples_per_level = {budget.search_samples_per_level}\n')


def splitting_estimates(store: Store, budget: Budget, proposal: str, mode: str) -> tuple[np.ndarray, list[int], list[str]]:
    """(runs, thresholds) estimates, evaluations per run and the campaign ids."""
    estimates, evaluations, ids = [], [], []
    for run in range(budget.runs):
        cid = stored_or_run(store, f"splitting ({proposal} Y moves) run {run}", splitting_text(budget, proposal, run), mode)
        result = store.campaign(cid).result
        estimates.append([tail_probability(result["tail"], t) for t in THRESHOLDS_CM])
        evaluations.append(int(result["n_evaluations"]))
        ids.append(cid)
    return np.array(estimates), evaluations, ids


def _mean_std(values: np.ndarray) -> str:
    return f"{values.mean():.3g} ± {values.std(ddof=1):.2g}" if len(values) > 1 else f"{values.mean():.3g}"


def _naive_cell(k: int, n: int) -> str:
    low, high = wilson(k, n)
    return f"{k / n:.3g} [{low:.2g}, {high:.2g}]" if k else f"N.A. (0 of {n:,}; < {high:.1g})"


def _sem(est: np.ndarray) -> float:
    """The standard error of the mean of runs ``est`` (NaN for one run)."""
    return float(est.std(ddof=1) / np.sqrt(len(est))) if len(est) > 1 else float("nan")


def _in_se(difference: float, *standard_errors: float) -> str:
    """``difference`` in standard errors of the difference of independent estimates; "–" where that is not finite
    and positive."""
    se = float(np.hypot(*standard_errors))
    return f"{difference / se:+.1f} SE" if np.isfinite(se) and se > 0 else "–"


def _agreement(est: np.ndarray, k: int, n: int) -> str:
    """(splitting mean - naive) in standard errors of the difference; "–" where naive saw nothing."""
    p = k / n
    return _in_se(est.mean() - p, _sem(est), np.sqrt(p * (1 - p) / n)) if k else "–"


def table_8_1(store: Store, budget: Budget, mode: str, out: Path) -> tuple[list[str], dict]:
    from services.risk.textures.scenario import RISK_NO_DETECTION

    naive_id = stored_or_run(store, "naive Monte Carlo", naive_text(budget), mode)
    risks = store.evaluations(naive_id)["risk"]
    n, missed = len(risks), risks == RISK_NO_DETECTION
    risks = np.where(np.isnan(risks), np.inf, risks)  # an evaluation that failed counts as a (silent) failure
    silent = np.where(missed, 0.0, risks)
    graph, graph_n, graph_ids = splitting_estimates(store, budget, "graph", mode)
    uniform, uniform_n, uniform_ids = splitting_estimates(store, budget, "uniform", mode)
    k_miss, k_silent = int(missed.sum()), [int((silent >= t).sum()) for t in THRESHOLDS_CM]
    miss = k_miss / n

    def row(name: str, cells: list[str], evaluations: str) -> str:
        return f"| {name} | " + " | ".join(cells) + f" | {evaluations} |"

    lines = ["| threshold [cm] | " + " | ".join(f"{t:g}" for t in THRESHOLDS_CM) + " | evaluations per run |",
             "|---|" + "---|" * (len(THRESHOLDS_CM) + 1),
             row(f"naive, every view ({n:,} evaluations, 95 % Wilson)", [_naive_cell(int((risks >= t).sum()), n) for t in THRESHOLDS_CM], f"{n:,}"),
             row("naive: nothing segmented (a detected miss)", [_naive_cell(k_miss, n)] * len(THRESHOLDS_CM), "(the same)"),
             row("naive: detected, off by ≥ t (silent)", [_naive_cell(k, n) for k in k_silent], "(the same)")]
    for name, est, evals in (("proposed: splitting, graph in Y", graph, graph_n), ("baseline: splitting, uniform Y", uniform, uniform_n)):
        lines.append(row(f"{name} (silent; {len(est)} runs, mean ± std)", [_mean_std(est[:, j]) for j in range(len(THRESHOLDS_CM))],
                         f"{np.mean(evals):,.0f}"))
    lines.append(row("every failure: splitting (graph) + naive misses", [f"{graph[:, j].mean() + miss:.3g}" for j in range(len(THRESHOLDS_CM))], ""))
    relvar = {name: est.var(axis=0, ddof=1) / est.mean(axis=0) ** 2 for name, est in (("graph", graph), ("uniform", uniform))}
    agree = []
    for j, t in enumerate(THRESHOLDS_CM):
        between = _in_se(graph[:, j].mean() - uniform[:, j].mean(), _sem(graph[:, j]), _sem(uniform[:, j]))
        agree.append(f"{t:g} cm: graph − uniform {between}, graph − naive "
                     f"{_agreement(graph[:, j], k_silent[j], n)}, uniform − naive {_agreement(uniform[:, j], k_silent[j], n)}")
    lines += ["", "Agreement on the silent errors (differences of the means in standard errors of the difference): "
              + "; ".join(agree) + "."]
    data = {"naive_campaign": naive_id, "graph_campaigns": graph_ids, "uniform_campaigns": uniform_ids,
            "graph": graph.tolist(), "uniform": uniform.tolist(), "relative_variance": {k: v.tolist() for k, v in relvar.items()},
            "naive_failures": [int((risks >= t).sum()) for t in THRESHOLDS_CM], "naive_silent_failures": k_silent,
            "naive_missed": k_miss, "naive_n": n}
    _plot_estimates(graph, uniform, silent, miss, out / "table-8.1.png")
    return lines, data


def _plot_estimates(graph: np.ndarray, uniform: np.ndarray, naive_silent: np.ndarray, miss: float, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    t = np.array(THRESHOLDS_CM)
    for est, label, offset in ((graph, "splitting, graph in Y", -0.08), (uniform, "splitting, uniform Y", 0.08)):
        ax.errorbar(t + offset, est.mean(axis=0), yerr=est.std(axis=0, ddof=1) if len(est) > 1 else None, marker="o",
                    capsize=3, ls="none", label=f"{label} (mean ± std, {len(est)} runs)")
    k = np.array([(naive_silent >= x).sum() for x in t])
    seen = k > 0
    ax.plot(t[seen], k[seen] / len(naive_silent), "k^", label=f"naive, {len(naive_silent):,} evaluations")
    if miss > 0:
        ax.axhline(miss, color="grey", ls=":", label="naive: nothing segmented (counted apart)")
    ax.set_yscale("log")
    ax.set_xlabel("threshold on the largest keypoint error [cm]")
    ax.set_ylabel("P[detected, error >= threshold]")
    ax.set_title("table 8.1: keypoint perception under texture switching", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_8_2(store: Store, budget: Budget, mode: str, out: Path) -> tuple[list[str], dict]:
    found, worst = {}, []
    for expansion in ("graph", "random"):
        for t in THRESHOLDS_CM:
            counts = []
            for run in range(budget.search_runs):
                cid = stored_or_run(store, f"failure search ({expansion}) at {t:g} cm run {run}", search_text(budget, expansion, t, run), mode)
                counts.append(len(set(store.campaign(cid).result["failures"]["ys"])))
                if expansion == "graph" and t == max(THRESHOLDS_CM):
                    worst.append(store.evaluations(cid))
            found[(expansion, t)] = counts
    _failure_montage(worst, out / "fig-8-2-failures.png")
    _, table_data = table_8_1(store, budget, mode, out)
    relvar = table_data["relative_variance"]
    lines = ["(a) distinct failing textures found by the failure search, "
             f"{budget.search:,} evaluations a run, {budget.search_runs} runs (mean ± std):", "",
             "| threshold [cm] | graph search | random-y search | ratio |", "|---|---|---|---|"]
    for t in THRESHOLDS_CM:
        g, r = np.array(found[("graph", t)], float), np.array(found[("random", t)], float)
        ratio = f"{g.mean() / r.mean():.1f}×" if r.mean() > 0 else ("∞" if g.mean() > 0 else "–")
        lines.append(f"| {t:g} | {_mean_std(g)} | {_mean_std(r)} | {ratio} |")
    lines += ["", f"(b) relative variance (var / mean²) of table 8.1's splitting estimates, {budget.runs} runs each:", "",
              "| threshold [cm] | graph in Y | uniform Y | uniform / graph |", "|---|---|---|---|"]
    for j, t in enumerate(THRESHOLDS_CM):
        lines.append(f"| {t:g} | {relvar['graph'][j]:.3g} | {relvar['uniform'][j]:.3g} | {relvar['uniform'][j] / relvar['graph'][j]:.2f} |")
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    x = np.arange(len(THRESHOLDS_CM))
    for offset, expansion in ((-0.2, "graph"), (0.2, "random")):
        means = [np.mean(found[(expansion, t)]) for t in THRESHOLDS_CM]
        a.bar(x + offset, means, 0.4, label=f"{expansion} search")
    b.bar(x - 0.2, relvar["graph"], 0.4, label="graph in Y")
    b.bar(x + 0.2, relvar["uniform"], 0.4, label="uniform Y")
    for ax, title, ylabel in ((a, "(a) distinct failing textures", "textures"), (b, "(b) relative variance", "var / mean²")):
        ax.set_xticks(x, [f"{t:g}" for t in THRESHOLDS_CM])
        ax.set_xlabel("threshold [cm]")
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=8)
    b.set_yscale("log")
    fig.tight_layout()
    fig.savefig(out / "fig-8-2.png", dpi=110)
    plt.close(fig)
    return lines, {"found": {f"{e} {t:g}": c for (e, t), c in found.items()}, **table_data}


def perception_failures(store: Store, budget: Budget, mode: str, out: Path) -> tuple[int, int]:
    """(failures, evaluations) at PERCEPTION_TOL of table 8.1's naive campaign; its risks and textures are kept in
    ``out``/naive-risks.npz with each evaluation's seed (its input follows from the campaign's seed and index)."""
    naive_id = stored_or_run(store, "naive Monte Carlo", naive_text(budget), mode)
    ev = store.evaluations(naive_id)
    risks = np.where(np.isnan(ev["risk"]), np.inf, ev["risk"])
    np.savez_compressed(out / "naive-risks.npz", index=ev["idx"], seed=ev["seed"].astype(np.uint64),
                        risk_cm=risks.astype(np.float32), texture=ev["y"].astype(np.int16))
    return int((risks >= 100.0 * PERCEPTION_TOL).sum()), len(risks)


def whole_system(store: Store, budget: Budget, mode: str, out: Path, pipeline: Path = PIPELINE_ROWS) -> tuple[list[str], dict]:
    """Eqs. 8.6-8.7: P[pipeline fails] <= P[fails | perception works] + P[perception fails], with 0-RETRIES retries."""
    from services.risk.pipeline import RETRIES, failed_after

    k_look, n_look = perception_failures(store, budget, mode, out)
    rows = [json.loads(line) for line in pipeline.read_text().splitlines() if line]
    n_own, k_own, _ = perception_row()  # table 8.2's: the pipeline's own fused look
    lines = [f"| retries | P[fails \\| perception works] (`{pipeline.parent.name}`, {len(rows)} rollouts) | "
             f"P[perception fails] at {100 * PERCEPTION_TOL:g} cm, `{SCENARIO}` naive | bound (eq. 8.7) | the same with the pipeline's own look "
             f"({k_own}/{n_own:,}) |", "|---|---|---|---|---|"]
    look = k_look / n_look
    look_high = wilson(k_look, n_look)[1]
    own, own_high = k_own / n_own, wilson(k_own, n_own)[1]
    bounds = []
    for r in range(RETRIES + 1):
        k = sum(failed_after(row["detail"], r) for row in rows)
        low, high = wilson(k, len(rows))
        bounds.append(k / len(rows) + look)
        lines.append(f"| {r} | {k}/{len(rows)} = {k / len(rows):.3g} [{low:.2g}, {high:.2g}] | {k_look}/{n_look:,} = {look:.3g} "
                     f"[{wilson(k_look, n_look)[0]:.2g}, {look_high:.2g}] | **{bounds[-1]:.3g}** (≤ {high + look_high:.2g}) | "
                     f"{k / len(rows) + own:.3g} (≤ {high + own_high:.2g}) |")
    lines += ["", "The upper ends add the two 95 % Wilson upper limits (conservative). A retry re-plans and re-executes on the "
              "episode's own failure detection; the perception term is the single-view rate of table 8.1's scenario "
              "(its wider poses, scales, cameras and lights), counted once."]
    return lines, {"bound": bounds, "perception": [k_look, n_look], "pipeline_rows": str(pipeline)}


def _failure_montage(evaluations: list[dict], path: Path, n: int = 8) -> None:
    """The views of the n riskiest evaluations of distinct textures (what perception saw, the truth green, its
    keypoints yellow), re-rendered from their stored inputs and seeds."""
    from PIL import Image

    from services.risk.textures.scenario import TextureRisk

    rows = [(float(ev["risk"][i]), ev["x"][i], int(ev["y"][i]), int(ev["seed"][i])) for ev in evaluations for i in range(len(ev["idx"]))]
    chosen, seen = [], set()
    for row in sorted(rows, key=lambda r: -r[0] if np.isfinite(r[0]) else 0.0):
        if row[2] not in seen:
            chosen.append(row)
            seen.add(row[2])
        if len(chosen) == n:
            break
    if not chosen:
        return
    risk = TextureRisk()
    tiles = [risk.picture(x, y, seed)[1] for _, x, y, seed in chosen]
    risk.renderer.close()
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % 4)
    Image.fromarray(np.concatenate([np.concatenate(tiles[i:i + 4], axis=1) for i in range(0, len(tiles), 4)], axis=0)).save(path)


BUILDERS = {"table-8.1": table_8_1, "fig-8-2": fig_8_2, "whole-system": whole_system}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kpam reproduce", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("target", choices=TARGETS)
    p.add_argument("--quick", action="store_true", help="a smoke test in about a minute: tiny budgets, one worker, "
                   "nothing written to docs/results.md")
    p.add_argument("--runs", type=int, help=f"splitting runs per proposal (default {FULL.runs})")
    p.add_argument("--in-process", action="store_true", help="evaluate in this process instead of spawned workers")
    p.add_argument("--store", type=Path, default=DEFAULT_STORE, help=f"the risk store (default {DEFAULT_STORE})")
    p.add_argument("--out", type=Path, help="output folder (default runs/reproduce-TARGET-<time>/)")
    args = p.parse_args(argv)
    budget = QUICK if args.quick else FULL
    if args.runs:
        budget = replace(budget, runs=args.runs)
    out = args.out or Path("runs") / f"reproduce-{args.target}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    commit = code_commit()
    started = time.perf_counter()
    lines, data = BUILDERS[args.target](Store(args.store), budget, "in-process" if args.in_process else "spawn", out)
    prov = {"commit": run_commit(commit), "machine": machine()}
    command = "kpam reproduce " + " ".join(sys.argv[2:] if argv is None else argv)
    footer = (f"\n`{command}`: naive on `{SCENARIO}`, splitting and search on `{SILENT_SCENARIO}`, splitting N = {budget.samples_per_level} per level, p0 = 0.1, seeds "
              f"{SEED}..{SEED + budget.runs - 1} for both proposals; {budget.workers} workers; "
              f"{(time.perf_counter() - started) / 60:.1f} min (campaigns reused from the store take none); commit "
              f"{prov['commit']}; {prov['machine']}." + (f" Plot: `{plot}`." if (plot := out / f"{args.target}.png").exists() else ""))
    publish(args.target, "\n".join(lines) + "\n" + footer, out, {**prov, "command": command, "budget": asdict(budget)}, args.quick, data)
    return 0


if __name__ == "__main__":
    sys.exit(main())
