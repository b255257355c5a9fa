"""`kpam reproduce TARGET`: the thesis's results of sec. 8.2 from risk campaigns of the pipeline.

- ``table-8.2``: the failure rate of planning and execution with keypoints from the conditional error
  model ("generative") and with the true keypoints ("baseline"), beside P[perception fails] at 4 cm
  (naive Monte Carlo over the keypoint-error data the model was fitted on);
- ``table-8.3``: the three error models side by side;
- ``fig-8-4``: the failure rate against 0–3 retries. The episode's own failure detection decides a
  retry (each attempt draws fresh keypoint errors); every rollout of the conditional row ran its
  retries, so the rate after r retries is read from its stored attempts: P(first fails) ×
  P(r retries fail | first failed), plus the rollouts whose first attempt succeeded but was believed
  failed and then failed on a retry. The ground-truth oracle (retry_on="truth") retries exactly the
  first attempt's failures: those are rerun in process (the first attempt is the same rollout), so
  its rate is P(first fails) × P(r oracle retries fail | first failed).

Every row is a naive campaign on `pipeline/mug_on_shelf[/<model>]` with the same seed, so row i of
each campaign has the same pose, instance and rollout seed (common random numbers), run until
STOP_FAILURES first-attempt failures or a 95 % interval within STOP_HALF_WIDTH of the estimate,
at most ``--budget`` rollouts, the rule checked every 1,000. A campaign of the same configuration in the
store is reused (resumed where it was interrupted). ``--reuse ID`` reads a row from a stored campaign of
another configuration that drew the same samples (the seed is the 10,000-rollout campaign's, and checking
every 1,000 keeps its sampling batch), up to where the row's stopping rule stops, once REPLAY_CHECKS of
its rollouts replay the same. Each target writes Markdown, a PNG and provenance.json under runs/, and,
unless ``--quick``, its table into docs/results.md between ``<!-- reproduce:TARGET -->`` markers.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy.stats import binomtest  # noqa: E402
from tqdm import tqdm  # noqa: E402

from common.provenance import code_commit, machine, run_commit  # noqa: E402
from services.risk.campaign import build_algorithm, rollout_seeds  # noqa: E402
from services.risk.campaign_config import ConfigError, parse_config  # noqa: E402
from services.risk.perception_errors import PERCEPTION_TOL  # noqa: E402
from services.risk.pipeline import (ERROR_MODELS, RETRIES, ROLLOUT_VERSION, THRESHOLD, failed_after, instance_seeds,  # noqa: E402
                                    scenario_name, target_floors_m)
from services.risk.scenarios import Scenario, make_scenario  # noqa: E402
from services.risk.service import DEFAULT_STORE, run_campaign  # noqa: E402
from services.risk.store import Store, replay_differences  # noqa: E402
from services.results_doc import publish  # noqa: E402

TARGETS = ("table-8.2", "table-8.3", "fig-8-4")
TASK = "mug_on_shelf"
CONDITIONAL, BASELINE = scenario_name(TASK, error_model="conditional"), scenario_name(TASK)
MODEL_ROWS = tuple(scenario_name(TASK, error_model=model) for model in reversed(ERROR_MODELS))  # conditional first
ROWS = {"table-8.2": (CONDITIONAL, BASELINE), "table-8.3": MODEL_ROWS, "fig-8-4": (CONDITIONAL,)}  # each target's scenarios
SEED = 10  # the 10,000-rollout campaign's (services/risk/campaigns/pipeline-shelf-conditional-10k.toml)
STOP_FAILURES = 100  # the thesis's rule
STOP_HALF_WIDTH = 0.2  # relative to the estimate
REPLAY_CHECKS = 2  # rollouts of a reused campaign rerun before it is read as a row


@dataclass(frozen=True)
class Budget:
    cap: int  # rollouts at most per row
    workers: int
    batch_size: int
    check_every: int
    services: str = "local"  # where spawned workers run the rollouts (services/risk/rollout_stack.py)


FULL = Budget(cap=20_000, workers=2, batch_size=5, check_every=1000)  # 1000: a rule-less campaign's sampling batch
QUICK = Budget(cap=4, workers=1, batch_size=2, check_every=4)


def campaign_text(scenario: str, budget: Budget, stop: bool) -> str:
    """The campaign config of one row; its first line names the rollout version and the error model's weights (a
    change of either is a new campaign)."""
    rules = f"stop_failures = {STOP_FAILURES}\nstop_half_width = {STOP_HALF_WIDTH}\ncheck_every = {budget.check_every}\n" if stop else ""
    return (f'# kpam reproduce: one row; rollout version {ROLLOUT_VERSION}; {weights_digest(scenario)}\n'
            f'scenario = "{scenario}"\nalgorithm = "naive"\nseed = {SEED}\n'
            f'budget = {budget.cap}\n'
            f'workers = {budget.workers}\nbatch_size = {budget.batch_size}\nservices = "{budget.services}"\n\n'
            f'[naive]\ninterval = "wilson"\n{rules}')


def weights_digest(scenario: str) -> str:
    """"error model <sha256 prefix>" of the scenario's error-model weights, or "no error model"."""
    from services.risk.error_models import WEIGHTS_DIR

    model = scenario.split("/")[2] if scenario.count("/") == 2 else ""
    path = WEIGHTS_DIR / f"{model}.pt"
    if not model or not path.exists():
        return "no error model"
    return f"error model {model} {hashlib.sha256(path.read_bytes()).hexdigest()[:16]}"


@dataclass
class Row:
    name: str
    scenario: str
    campaign: str
    failed: np.ndarray  # (n,) bool: the first attempt failed (a NaN risk fails)
    rollout_s: float  # the rollouts' own wall time, summed
    evaluations: dict  # the store's

    @property
    def n(self) -> int:
        return len(self.failed)

    @property
    def failures(self) -> int:
        return int(self.failed.sum())


def wilson(k: int, n: int) -> tuple[float, float]:
    """The 95 % Wilson interval of k failures in n."""
    ci = binomtest(k, n).proportion_ci(method="wilson")
    return float(ci.low), float(ci.high)


def stored_or_run(store: Store, name: str, text: str, mode: str) -> str:
    """The id of a done campaign of config ``text``: a stored one (resumed where unfinished), or a new one run now."""
    same = [row for row in store.campaigns() if row.config == text]
    done = [row for row in same if row.state == "done"]
    if done:
        return done[-1].id
    campaign_id = same[-1].id if same else store.create_campaign(text)
    print(f"kpam reproduce: {name}: campaign {campaign_id}{' resumed' if same else ''}", flush=True)
    result = run_campaign(store, campaign_id, parse_config(text, name), mode)
    if result["status"] != "done":
        raise RuntimeError(f"{name}: campaign {campaign_id} ended {result['status']}")
    return campaign_id


def run_row(store: Store, name: str, scenario: str, budget: Budget, stop: bool, mode: str, reuse: dict[str, str]) -> Row:
    """The row's campaign: one named in ``reuse`` for its scenario (``reused_row``), else a stored one of the same
    config (resumed where unfinished), else a new one."""
    if scenario in reuse:
        return reused_row(store, name, scenario, reuse[scenario], budget, stop)
    campaign_id = stored_or_run(store, f"{name} ({scenario})", campaign_text(scenario, budget, stop), mode)
    return _row(name, scenario, campaign_id, store.evaluations(campaign_id))


def _row(name: str, scenario: str, campaign: str, ev: dict) -> Row:
    risks = np.where(np.isnan(ev["risk"]), np.inf, ev["risk"])
    rollout_s = sum(d.get("wall_time_s", 0.0) for d in ev["detail"] if d)
    return Row(name, scenario, campaign, risks >= make_scenario(scenario).threshold, rollout_s, ev)


def reused_row(store: Store, name: str, scenario: str, campaign_id: str, budget: Budget, stop: bool) -> Row:
    """The row read from a stored campaign of another config: the row's own naive algorithm is replayed against it
    batch by batch, each batch's samples, indices and rollout seeds checked to be the stored ones, and the stored risks
    told, until the row's stopping rule (or cap) ends it. The first REPLAY_CHECKS rollouts are rerun in this process
    and must give their stored risk and simulated time (the rollout code is the row's). RuntimeError otherwise."""
    config = parse_config(campaign_text(scenario, budget, stop), name)
    scenario_ = make_scenario(scenario)
    algorithm = build_algorithm(config, scenario_)
    ev = store.evaluations(campaign_id)
    n = 0
    while (request := algorithm.ask()) is not None:
        at = np.arange(n, n + len(request.ys))
        if at[-1] >= len(ev["idx"]):
            raise RuntimeError(f"{name}: campaign {campaign_id} holds {len(ev['idx'])} evaluations; the row needs more than {n}")
        if not (np.array_equal(ev["idx"][at], at) and np.array_equal(ev["x"][at], request.xs) and np.array_equal(ev["y"][at], request.ys)
                and np.array_equal(ev["seed"][at], rollout_seeds(config.seed, at))):
            raise RuntimeError(f"{name}: campaign {campaign_id} does not hold this row's samples at evaluations {at[0]}-{at[-1]}")
        algorithm.tell(ev["risk"][at])
        n += len(at)
    prefix = {key: value[:n] for key, value in ev.items()}
    _check_replays(name, campaign_id, scenario_, prefix)
    return _row(name, scenario, f"{campaign_id} (its first {n:,})", prefix)


def _check_replays(name: str, campaign_id: str, scenario: Scenario, ev: dict) -> None:
    """Reruns the first REPLAY_CHECKS evaluations of ``ev``: RuntimeError unless each repeats its stored risk and
    details (``replay_differences``)."""
    risk = scenario.make_risk()
    at = slice(0, REPLAY_CHECKS)
    xs, ys, seeds = ev["x"][at], ev["y"][at], ev["seed"][at]
    values, details = risk.with_details(xs, ys, seeds) if hasattr(risk, "with_details") else (risk(xs, ys, seeds), [{}] * len(ys))
    for i, (value, detail) in enumerate(zip(values, details)):
        if differs := replay_differences(value, detail, ev["risk"][i], ev["detail"][i]):
            raise RuntimeError(f"{name}: evaluation {i} of campaign {campaign_id} replays with another {', '.join(differs)}: "
                               f"risk {value:.6g} (stored {ev['risk'][i]:.6g}), simulated time {detail.get('sim_time_s')} "
                               f"(stored {(ev['detail'][i] or {}).get('sim_time_s')})")


def perception_row() -> tuple[int, int, str]:
    """(looks, perception failures at 4 cm, the data file) of the keypoint-error data the conditional model was fitted on."""
    from services.risk.error_models import WEIGHTS_DIR

    data = Path(json.loads((WEIGHTS_DIR / "conditional.json").read_text())["data"])
    risks = np.array([np.inf if r["risk"] is None else r["risk"] for r in map(json.loads, data.read_text().splitlines()) if r])
    return len(risks), int((risks >= PERCEPTION_TOL).sum()), str(data)


def _rate_cell(k: int, n: int) -> str:
    low, high = wilson(k, n)
    return f"{k}/{n} = **{k / n:.3g}** [{low:.2g}, {high:.2g}]"


def _rows_table(rows: list[Row], extra: Sequence[str] = ()) -> list[str]:
    """The rows' rates, the failures on instances out of reach, each row's paired comparison with the first (the same
    samples: common random numbers), then the table lines ``extra``, and below, the instances out of reach."""
    floors_m = target_floors_m(TASK, instance_seeds())
    far = floors_m >= THRESHOLD
    lines = ["| row | scenario | first-attempt failures / rollouts = rate [95 % Wilson] | of them on instances out of reach | "
             "with the first row: both fail / this row only / the first only (McNemar p) | campaign | rollouts' wall |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        on_far = int((r.failed & far[r.evaluations["y"].astype(int)]).sum())
        lines.append(f"| {r.name} | `{r.scenario}` | {_rate_cell(r.failures, r.n)} | {on_far} | {_paired_cell(r, rows[0])} | "
                     f"{r.campaign} | {r.rollout_s / 60:.0f} min |")
    lines += extra
    listed = ", ".join(f"{y} ({100 * floors_m[y]:.2f} cm)" for y in np.flatnonzero(far))
    return lines + ["", f"Out of reach: {far.sum()} of the {len(far)} instances ({listed or 'none'}) miss a target by "
                    f"{100 * THRESHOLD:g} cm or more when set down exactly at kPAM's optimum on their true keypoints "
                    "(`pipeline.target_floors_m`): they fail by the failure's definition, whatever the pipeline does."]


def _paired_cell(row: Row, first: Row) -> str:
    """Over the rollouts both rows ran: how many fail in both, in ``row`` only and in ``first`` only, and the exact
    McNemar test's p-value of the two rates being equal; "–" for the first row itself."""
    if row is first:
        return "–"
    n = min(row.n, first.n)
    a, b = row.failed[:n], first.failed[:n]
    only_a, only_b = int((a & ~b).sum()), int((~a & b).sum())
    p = binomtest(min(only_a, only_b), only_a + only_b).pvalue if only_a + only_b else 1.0
    return f"{int((a & b).sum())} / {only_a} / {only_b} of {n:,} (p = {p:.2g})"


def _error_bars(rates: np.ndarray, ks: list[int], ns: list[int]) -> np.ndarray:
    """(2, n): the distances from each plotted rate down and up to its Wilson interval's ends."""
    intervals = np.array([wilson(k, n) for k, n in zip(ks, ns)])
    return np.array([rates - intervals[:, 0], intervals[:, 1] - rates])


def _bar_plot(labels: list[str], ks: list[int], ns: list[int], title: str, path: Path) -> None:
    rates = np.array(ks) / np.array(ns)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar(labels, rates, yerr=_error_bars(rates, ks, ns), capsize=4, color="tab:blue")
    ax.set_yscale("log")
    ax.set_ylabel("failure rate (95 % Wilson)")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def table_8_2(store: Store, budget: Budget, stop: bool, mode: str, reuse: dict[str, str], out: Path) -> list[str]:
    rows = [run_row(store, "generative (conditional model)", CONDITIONAL, budget, stop, mode, reuse),
            run_row(store, "baseline (true keypoints)", BASELINE, budget, stop, mode, reuse)]
    n_look, k_look, data = perception_row()
    lines = _rows_table(rows, [f"| perception, a keypoint 4 cm or more off | `perception/{TASK}` | {_rate_cell(k_look, n_look)} | – | "
                               f"– | `{data}` | |"])
    _bar_plot(["generative", "baseline", "perception"], [r.failures for r in rows] + [k_look], [r.n for r in rows] + [n_look],
              "table 8.2: planning & execution vs perception", out / "table-8.2.png")
    return lines


def table_8_3(store: Store, budget: Budget, stop: bool, mode: str, reuse: dict[str, str], out: Path) -> list[str]:
    rows = [run_row(store, f"{scenario.rsplit('/', 1)[1]} error model", scenario, budget, stop, mode, reuse) for scenario in MODEL_ROWS]
    _bar_plot([r.name.split()[0] for r in rows], [r.failures for r in rows], [r.n for r in rows],
              "table 8.3: planning & execution by keypoint-error model", out / "table-8.3.png")
    return _rows_table(rows)


def fig_8_4(store: Store, budget: Budget, stop: bool, mode: str, reuse: dict[str, str], out: Path) -> list[str]:
    from services.risk.pipeline import PipelineRisk, rollout_details

    row = run_row(store, "conditional", CONDITIONAL, budget, stop, mode, reuse)
    ev = row.evaluations
    own = [sum(failed_after(d, r) for d in ev["detail"]) for r in range(RETRIES + 1)]
    first_failed = np.flatnonzero([failed_after(d, 0) for d in ev["detail"]])
    own_given_first = [sum(failed_after(ev["detail"][i], r) for i in first_failed) for r in range(RETRIES + 1)]
    oracle_risk = PipelineRisk(TASK, instance_seeds(), "conditional", retry_on="truth")
    oracle_details = []
    for i in tqdm(first_failed, desc="oracle retries of the first failures"):
        result = oracle_risk.rollout(ev["x"][i], int(ev["y"][i]), int(ev["seed"][i]))
        oracle_details.append(rollout_details(result))
    oracle = [sum(failed_after(d, r) for d in oracle_details) for r in range(RETRIES + 1)]
    lines = ["| retries | own failure detection: failures / rollouts = rate [95 % Wilson] | P(retries fail \\| first failed) | "
             "ground-truth oracle | P(retries fail \\| first failed) |", "|---|---|---|---|---|"]
    for r in range(RETRIES + 1):
        cond_own = f"{own_given_first[r]}/{len(first_failed)}" if len(first_failed) else "–"
        cond_oracle = f"{oracle[r]}/{len(first_failed)}" if len(first_failed) else "–"
        lines.append(f"| {r} | {_rate_cell(own[r], row.n)} | {cond_own} | {_rate_cell(oracle[r], row.n)} | {cond_oracle} |")
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for counts, label in ((own, "own failure detection"), (oracle, "ground-truth oracle")):
        rates = np.maximum(np.array(counts) / row.n, 1e-6)
        ax.errorbar(range(RETRIES + 1), rates, yerr=_error_bars(rates, counts, [row.n] * len(counts)), marker="o", capsize=3,
                    label=label)
    ax.set_yscale("log")
    ax.set_xticks(range(RETRIES + 1))
    ax.set_xlabel("retries")
    ax.set_ylabel("failure rate (95 % Wilson; 0 drawn at 1e-6)")
    ax.set_title(f"fig. 8-4: {row.n} rollouts of {row.scenario}", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fig-8-4.png", dpi=110)
    plt.close(fig)
    (out / "oracle.jsonl").write_text("".join(json.dumps({"index": int(ev["idx"][i]), **d}) + "\n"
                                              for i, d in zip(first_failed, oracle_details)))
    return lines


BUILDERS = {"table-8.2": table_8_2, "table-8.3": table_8_3, "fig-8-4": fig_8_4}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="kpam reproduce", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("target", choices=TARGETS)
    p.add_argument("--quick", action="store_true", help=f"a smoke test: {QUICK.cap} rollouts per row, one worker, "
                   "no stopping rule, nothing written to docs/results.md")
    p.add_argument("--budget", type=int, help=f"rollouts at most per row (default {FULL.cap}; the stopping rule usually ends sooner)")
    p.add_argument("--in-process", action="store_true", help="evaluate in this process instead of spawned workers")
    p.add_argument("--services", default="local", choices=("local", "own"), help="where spawned workers run rollouts: in "
                   "their own process (default) or on their own service processes over the bus (the same rollouts)")
    p.add_argument("--store", type=Path, default=DEFAULT_STORE, help=f"the risk store (default {DEFAULT_STORE})")
    p.add_argument("--out", type=Path, help="output folder (default runs/reproduce-TARGET-<time>/)")
    p.add_argument("--reuse", nargs="+", default=[], metavar="ID", help="stored campaigns to read rows from, one per scenario "
                   "(e.g. the 10,000-rollout campaign as the conditional row): each must hold the row's own samples and "
                   f"rollout seeds, and {REPLAY_CHECKS} of its rollouts must replay the same here")
    args = p.parse_args(argv)
    store = Store(args.store)
    try:
        reuse = {parse_config(store.campaign(cid).config, f"campaign {cid}").scenario: cid for cid in args.reuse}
    except (KeyError, ConfigError) as exc:
        p.error(f"--reuse: {exc.args[0]}")
    if len(reuse) < len(args.reuse):
        p.error("--reuse: at most one campaign per scenario")
    if unused := sorted(set(reuse) - set(ROWS[args.target])):
        p.error(f"--reuse: {args.target} has no row of {', '.join(unused)}")
    budget = QUICK if args.quick else FULL
    budget = dataclasses.replace(budget, services=args.services)
    if args.budget:
        budget = dataclasses.replace(budget, cap=args.budget, check_every=min(budget.check_every, args.budget))
    out = args.out or Path("runs") / f"reproduce-{args.target}-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    commit = code_commit()
    t0 = time.perf_counter()
    lines = BUILDERS[args.target](store, budget, not args.quick, "in-process" if args.in_process else "spawn", reuse, out)
    prov = {"commit": run_commit(commit), "machine": machine()}
    command = "kpam reproduce " + " ".join(sys.argv[2:] if argv is None else argv)
    footer = (f"\n`{command}`: at most {budget.cap} rollouts per row, stopping at {STOP_FAILURES} failures or a relative "
              f"half-width of {STOP_HALF_WIDTH}, checked every {budget.check_every}{' (not applied: --quick)' if args.quick else ''}; {budget.workers} workers; "
              f"{(time.perf_counter() - t0) / 60:.1f} min; commit {prov['commit']}; {prov['machine']}.")
    publish(args.target, "\n".join(lines) + "\n" + footer, out, {**prov, "command": command, "budget": dataclasses.asdict(budget)},
            args.quick)
    return 0


if __name__ == "__main__":
    sys.exit(main())
