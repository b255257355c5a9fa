"""`kpam reproduce table-4.2` and `table-4.3`: kPAM-SC's comparisons (thesis 4.4.3) from fresh test episodes.

Both targets run the same trials and write both tables (table 4.3 compares three pipelines on table 4.2's
trials): per task of TASKS (the thesis's mug2rack, mug2container and shoe2shelf), one `kpam eval --split test
--start START --pipelines ...` run of ``--trials`` trials (a mug's upright and lying starts alternating, a shoe's
upright: a shoe never lies; a fresh test seed claimed in the ledger, the trial-level JSON kept in
bench/results/eval/; ``--jobs`` tasks side by side), each trial run by the PIPELINES:

- ``pose/template``: the 6-DoF pose baseline, planning around its template mesh at the fitted pose (the thesis's
  "6-DoF Pose");
- ``kpam/none``: kPAM of ch. 3, hand-set carry heights and straight lines, nothing collision-checked (the thesis's
  "kPAM");
- ``kpam/keypoints``: kPAM with keypoints only, planning around the fixtures, the object's geometry unknown (between
  the two: not in the thesis);
- ``kpam/completed``: kPAM-SC, planning around the completed mesh (OURS).

With ``--regrasp`` every pipeline first stands a mug it sees lying up on the table (``kpam eval --regrasp``).
Table 4.2: OURS's trials, failures, failures by category, the lying starts stood up, and the collision-aware plans' wall time (p50 and
p95 of the pre-grasp and the transfer). Table 4.3: per pipeline, the trials whose moves the pipeline claims
collision-free (pre-grasp to release) and the share of them that collided when executed (the simulator's contact log: ground
truth, read by the scorer only). Markdown and a PNG under runs/, both tables into docs/results.md
(not with ``--quick``: two val trials of one task, nothing claimed or written to docs).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from common.bus import free_loopback_endpoint  # noqa: E402
from common.provenance import code_commit, machine, run_commit  # noqa: E402
from services.episodes.toolkit import FAILURES  # noqa: E402
from services.eval_ledger import REPORTS  # noqa: E402
from services.results_doc import RESULTS, write_results  # noqa: E402

TARGETS = ("table-4.2", "table-4.3")
TASKS = ("mug_on_rack", "mug_in_container", "shoe_on_rack")
STARTS = {"shoe_on_rack": "upright"}  # task -> its trials' start (kpam eval --start), else "mixed"
PIPELINES = ("pose/template", "kpam/none", "kpam/keypoints", "kpam/completed")
OURS = "kpam/completed"
TRIALS = 50
KEPT = REPORTS / "sc-tables-test"  # the last report's plot and tables, beside the ledger's trials
THESIS_FALSE_NEGATIVES = {"pose/template": 0.38, "kpam/none": 0.18, "kpam/completed": 0.02}  # thesis table 4.3 (mug2container)


def run_tasks(tasks: list[str], trials: int, quick: bool, out: Path, jobs: int, regrasp: bool = False) -> dict[str, dict]:
    """One `kpam eval` process per task (``jobs`` at a time, each on its own loopback router) running every
    pipeline (``regrasp``: with `--regrasp`); their summary.json by task."""
    pending, running = list(tasks), {}
    while pending or running:
        while pending and len(running) < jobs:
            task = pending.pop(0)
            argv = [task, "--split", "val" if quick else "test", "--trials", str(trials), "--start", STARTS.get(task, "mixed"),
                    "--pipelines", ",".join(PIPELINES), "--videos", "1", "--out", str(out / task),
                    "--endpoint", free_loopback_endpoint().replace("tcp/", "tls/"), *(["--seed", "0"] if quick else []),
                    *(["--regrasp"] if regrasp else [])]
            running[task] = subprocess.Popen([sys.executable, "-m", "services.cli", "eval", *argv])
        time.sleep(1.0)
        for task in [t for t, proc in running.items() if proc.poll() is not None]:
            if running.pop(task).returncode != 0:
                for other in running.values():
                    other.terminate()
                raise RuntimeError(f"kpam eval {task} failed")
    return {task: json.loads((out / task / "summary.json").read_text()) for task in tasks}


def _p(values: dict, what: str) -> str:
    t = values.get(what)
    return f"{t['p50']:.2f} / {t['p95']:.2f}" if t else "–"


def failures_by_start(trials_jsonl: Path, pipeline: str) -> dict[str, str]:
    """"failed/trials" of ``pipeline``'s trials in a `kpam eval` trials.jsonl, by start (upright, lying), and
    "stood up": the lying starts that a regrasp stood up, "turned": of them, those it turned first."""
    rows = [json.loads(line) for line in trials_jsonl.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if r["pipeline"] == pipeline]
    counts = {start: f"{sum(not r['success'] for r in rows if r['lying'] == lying)}/{sum(r['lying'] == lying for r in rows)}"
              for start, lying in (("upright", False), ("lying", True))}
    stood = [r for r in rows if r["lying"] and r.get("regrasped", 0) > 0]
    return {**counts, "stood up": str(len(stood)), "turned": str(sum(r.get("turned", 0) > 0 for r in stood))}


def table_4_2(summaries: dict[str, dict], out: Path) -> list[str]:
    lines = ["| task | trials | failures | upright / lying starts failed | lying starts stood up (regrasp; of them turned first) | " + " | ".join(FAILURES)
             + " | pre-grasp plan p50 / p95 [s] | transfer plan p50 / p95 [s] |",
             "|---|---|---|---|---|" + "---|" * len(FAILURES) + "---|---|"]
    for task, s in summaries.items():
        o = s["methods"][OURS]
        fails = o["trials"] - o["successes"]
        by_start = failures_by_start(out / task / "trials.jsonl", OURS)
        stood = f"{by_start['stood up']} ({by_start['turned']})" if "--regrasp" in s["command"] else "–"
        lines.append(f"| {task} | {o['trials']} | {fails} ({fails / o['trials']:.0%}) | {by_start['upright']} / {by_start['lying']} | {stood} | "
                     + " | ".join(str(o["failures"][c]) for c in FAILURES)
                     + f" | {_p(o['planning_s'], 'pre-grasp')} | {_p(o['planning_s'], 'transfer')} |")
    return lines


def table_4_3(summaries: dict[str, dict]) -> list[str]:
    lines = ["| task | pipeline | success | trials with a move claimed collision-free | collided (false negatives) | 95% CI | "
             "thesis | pairs |", "|---|---|---|---|---|---|---|---|"]
    for task, s in summaries.items():
        for label in PIPELINES:
            o = s["methods"][label]
            n, k, ci = o["claimed_trials"], o["false_negatives"], o["false_negative_ci95"]
            rate = f"{k} ({k / n:.0%})" if n else "–"
            thesis = f"{THESIS_FALSE_NEGATIVES[label]:.0%}" if label in THESIS_FALSE_NEGATIVES else "–"
            pairs = "; ".join(o["collided_pairs"][:4]) + (" …" if len(o["collided_pairs"]) > 4 else "")
            lines.append(f"| {task} | `{label}` | {o['successes']}/{o['trials']} | {n} | {rate} | "
                         f"{f'{ci[0]:.0%}–{ci[1]:.0%}' if ci else '–'} | {thesis} | {pairs or '–'} |")
    return lines


def plot(summaries: dict[str, dict], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 3.8))
    width = 0.8 / len(summaries)
    x = np.arange(len(PIPELINES))
    for i, (task, s) in enumerate(summaries.items()):
        rows = [s["methods"][p] for p in PIPELINES]
        rates = np.array([o["false_negatives"] / o["claimed_trials"] if o["claimed_trials"] else 0.0 for o in rows])
        cis = np.array([o["false_negative_ci95"] or [0.0, 0.0] for o in rows])
        ax.bar(x + i * width, rates, width, label=task, yerr=np.abs(cis.T - rates), capsize=3)
    ax.scatter(x + 0.4 - width / 2, [THESIS_FALSE_NEGATIVES.get(p, np.nan) for p in PIPELINES], marker="_", s=400, c="k",
               label="thesis (mug2container)")
    ax.set_xticks(x + 0.4 - width / 2, PIPELINES)
    ax.set_ylabel("false-negative rate")
    ax.set_title("claimed collision-free, collided when executed (thesis table 4.3)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="kpam reproduce", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("target", choices=TARGETS)
    p.add_argument("--trials", type=int, default=TRIALS, help=f"test trials per task (default {TRIALS})")
    p.add_argument("--tasks", nargs="+", choices=TASKS, default=list(TASKS), help="tasks (default all)")
    p.add_argument("--quick", action="store_true", help="a smoke test: 2 val trials of the first task, nothing claimed or "
                                                        "written to docs/results.md")
    p.add_argument("--jobs", type=int, default=1, help="tasks run side by side, each its own stack (default 1)")
    p.add_argument("--out", type=Path, help="output folder (default runs/reproduce-table-4-<time>/)")
    p.add_argument("--regrasp", action="store_true", help="every pipeline stands a mug it sees lying up on the table first "
                   "(kpam eval --regrasp)")
    args = p.parse_args(argv)
    tasks, trials = (args.tasks[:1], 2) if args.quick else (args.tasks, args.trials)
    out = args.out or Path("runs") / f"reproduce-table-4-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    commit = code_commit()
    t0 = time.perf_counter()
    summaries = run_tasks(tasks, trials, args.quick, out, args.jobs, args.regrasp)
    png = out / "table-4.3.png" if args.quick else KEPT / "table-4.3.png"  # beside the trials kept for a report
    png.parent.mkdir(parents=True, exist_ok=True)
    plot(summaries, png)
    command = "kpam reproduce " + " ".join(argv)
    runs = "; ".join(f"`{s['command']}`" for s in summaries.values())
    footer = (f"\n`{command}` ({(time.perf_counter() - t0) / 60:.0f} min; commit {run_commit(commit)}; {machine()}): {runs}. "
              f"A mug's starts alternate upright and lying; a shoe's are upright.")
    texts = {"table-4.2": "\n".join(table_4_2(summaries, out)) + "\n" + footer,
             "table-4.3": "\n".join(table_4_3(summaries)) + "\n\n![table 4.3](" + (str(png) if args.quick else os.path.relpath(png, RESULTS.parent)) + ")\n" + footer}
    for target, text in texts.items():
        (out / f"{target}.md").write_text(text + "\n")
        if not args.quick:
            (KEPT / f"{target}.md").write_text(text + "\n")
        print(text + "\n")
        if not args.quick:
            write_results(target, text)
    print(f"kpam reproduce: {out}")
    return 0
