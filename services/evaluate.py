"""`kpam eval TASK`: full pick-and-place episodes over the services on held-out instances (thesis fig. 3-8).

Trial i of a run with seed S uses scene seed ``trial_seed(S, i)`` (stored with its result), so
``--method kpam`` and ``--method pose`` see the same instances, poses and sensor noise. Each trial
is appended to ``trials.jsonl`` as it ends; ``summary.json`` and ``summary.md`` (success rate with a
95% Wilson interval, keypoint detection error, final placement error of the task's keypoints,
failures by category) are written at the end, with videos of the first ``--videos`` trials.

Development runs go on ``--split val`` (the default). A ``--split test`` run is a report: its seed
must be new (``services.eval_ledger``; left out, a fresh one is drawn), it is claimed in the ledger
before the first episode, and its trial-level JSON and summary are kept in ``bench/results/eval/``.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import binomtest
from tqdm import tqdm

from common.errors import INFRASTRUCTURE, KpamError
from common.provenance import code_commit, machine
from common.scenes import draw_scene_sample
from common.tasks import task_names
from common.tasks.episode_spec import GEOMETRIES
from services.episodes.client import Stack
from services.episodes.pick_place import METHODS, EpisodeOptions, PickPlaceResult, run_pick_place
from services.episodes.task import episode_task
from services.episodes.toolkit import FAILURES
from services import eval_ledger
from services.stacks import stack_session

STARTS = ("upright", "lying", "mixed")
MAX_INFRA_RETRIES = 3  # runs of one trial after infrastructure faults
INFRA_WAIT_S = 120.0  # [s] for the stack to answer again after one


def trial_seed(seed: int, index: int) -> int:
    """The scene seed of trial ``index`` of a run with ``seed``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1, np.uint32)[0])


def trial_lying(start: str, index: int) -> bool:
    """Whether trial ``index`` starts lying: always, never, or every other trial for ``mixed``."""
    return start == "lying" or (start == "mixed" and index % 2 == 1)


def summarise(results: list[PickPlaceResult]) -> dict:
    """Success rate with its 95% Wilson interval, mean errors [m] and failure counts of one method's trials."""
    n, k = len(results), sum(r.success for r in results)
    ci = binomtest(k, n).proportion_ci(0.95, method="wilson") if n else None
    keypoints = sorted({name for r in results for name in r.keypoint_errors})
    placed = sorted({name for r in results for name in r.placement_errors})

    def mean(values):
        return float(np.mean(values)) if values else float("nan")

    return {
        "trials": n,
        "successes": k,
        "success_rate": k / n if n else float("nan"),
        "ci95": [float(ci.low), float(ci.high)] if ci else None,
        "keypoint_error_m": {name: mean([r.keypoint_errors[name] for r in results if name in r.keypoint_errors]) for name in keypoints},
        "placement_error_m": {name: mean([r.placement_errors[name] for r in results if r.success and name in r.placement_errors])
                              for name in placed},
        "failures": {c: sum(r.failure == c for r in results) for c in FAILURES},
        "infra_faults": sum(len(r.infra_faults) for r in results),  # retried, never counted as robot failures
        "belief": belief_confusion(results),
        "by_subset": _by_subset(results),
        "perception_latency_p50_s": float(np.median([r.perception_latency_s for r in results if r.perception_latency_s])) if n else None,
        "kpam_solve_p50_s": float(np.median([r.kpam_solve_s for r in results if r.kpam_solve_s])) if n else None,
        **collision_summary(results),
    }


def collision_summary(results: list[PickPlaceResult]) -> dict:
    """Thesis table 4.3: of the trials that executed a move the pipeline claims collision-free (thesis 4.4.5: it
    claims perception and planning succeeded), those in which one collided (the truth's contacts, ``Scorer.collisions``): the false negatives; and the wall time of the
    collision-aware plans, p50 and p95 per move."""
    checked = [r for r in results if r.claimed_moves]
    colliding = [r for r in checked if r.collisions]
    times: dict[str, list[float]] = {}
    for r in results:
        for plan in r.planning_s:
            times.setdefault(plan["what"], []).append(plan["s"])
    return {"claimed_trials": len(checked), "false_negatives": len(colliding),
            "false_negative_ci95": list(binomtest(len(colliding), len(checked)).proportion_ci(0.95, method="wilson")) if checked else None,
            "collided_pairs": sorted({f"{c['what']}: {c['a']}–{c['b']}" for r in colliding for c in r.collisions}),
            "planning_s": {what: {"p50": float(np.percentile(v, 50)), "p95": float(np.percentile(v, 95)), "plans": len(v)}
                           for what, v in times.items()}}


def paired_difference(a: list[PickPlaceResult], b: list[PickPlaceResult], resamples: int = 10_000) -> dict:
    """Success rate of ``a`` minus ``b`` on the same trials, with a 95% paired bootstrap interval (seeded)."""
    if len(a) != len(b) or not a:
        raise ValueError(f"paired trials needed, got {len(a)} and {len(b)}")
    x = np.array([r.success for r in a], float) - np.array([r.success for r in b], float)
    means = x[np.random.default_rng(0).integers(0, len(x), (resamples, len(x)))].mean(axis=1)
    return {"difference": float(x.mean()), "ci95": [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))]}


def belief_confusion(results: list[PickPlaceResult]) -> dict[str, int]:
    """The episode's own success detector (``believed_success``) against the ground-truth check."""
    return {f"believed {'success' if b else 'failure'}, {'succeeded' if t else 'failed'}":
            sum(r.believed_success == b and r.success == t for r in results) for b in (True, False) for t in (True, False)}


def _by_subset(results: list[PickPlaceResult]) -> dict[str, dict[str, int]]:
    """Trials and successes per documented subset (small / regular mugs), in name order."""
    counts: dict[str, dict[str, int]] = {}
    for r in results:
        if r.subset:
            c = counts.setdefault(r.subset, {"trials": 0, "successes": 0})
            c["trials"] += 1
            c["successes"] += int(r.success)
    return dict(sorted(counts.items()))


def markdown(task: str, summaries: dict[str, dict], command: str, split: str, commit: str, difference: dict | None = None) -> str:
    """The fig. 3-8 table: one row per method; ``difference``: kPAM minus the pose baseline (paired_difference)."""
    lines = [f"# `{task}`: {next(iter(summaries.values()))['trials']} `{split}` trials", "", f"`{command}` at commit {commit}", "",
             "| method | success | 95% CI | keypoint error [cm] | placement error of successes [cm] | failures (perception / planning / grasp / execution) |",
             "|---|---|---|---|---|---|"]
    for method, s in summaries.items():
        kp = ", ".join(f"{k} {v * 100:.2f}" for k, v in s["keypoint_error_m"].items())
        pl = ", ".join(f"{k} {v * 100:.2f}" for k, v in s["placement_error_m"].items() if np.isfinite(v)) or "–"
        ci = f"{s['ci95'][0]:.0%}–{s['ci95'][1]:.0%}" if s["ci95"] else "–"
        fails = " / ".join(str(s["failures"][c]) for c in FAILURES)
        lines.append(f"| {method} | {s['successes']}/{s['trials']} ({s['success_rate']:.0%}) | {ci} | {kp} | {pl} | {fails} |")
        for sub, c in s["by_subset"].items():
            lines.append(f"| {method}, {sub} mugs | {c['successes']}/{c['trials']} | | | | |")
    faults = {m: s.get("infra_faults", 0) for m, s in summaries.items() if s.get("infra_faults")}
    if faults:
        lines += ["", "Infrastructure faults (a service down or restarted mid-episode; each such trial was run again from "
                      "its reset, none counted as a robot failure): " + ", ".join(f"{m} {n}" for m, n in faults.items()) + "."]
    if difference:
        lo, hi = difference["ci95"]
        lines += ["", f"kPAM minus the pose baseline on the same trials: {difference['difference']:+.0%} "
                      f"(95% paired bootstrap interval {lo:+.0%} to {hi:+.0%})."]
    aware = {m: s for m, s in summaries.items() if s.get("claimed_trials")}
    if aware:
        lines += ["", "Moves the pipeline claims collision-free (from the pre-grasp to the release: the carry or transfer, "
                      "the approach correction and the place line) that collided when executed (the "
                      "simulator's contact log, ground truth; thesis table 4.3's false negatives), and the collision-aware "
                      "plans' wall time:", "", "| pipeline | trials with such a move | collided | 95% CI | plan p50 / p95 [s] |",
                  "|---|---|---|---|---|"]
        for method, s in aware.items():
            ci = s["false_negative_ci95"]
            times = ", ".join(f"{w} {t['p50']:.2f} / {t['p95']:.2f}" for w, t in s["planning_s"].items())
            lines.append(f"| {method} | {s['claimed_trials']} | {s['false_negatives']} ({s['false_negatives'] / s['claimed_trials']:.0%}) "
                         f"| {ci[0]:.0%}–{ci[1]:.0%} | {times} |")
    lines += ["", "The episode's own success detector (a wrist-camera look at the place, no ground truth) against the "
              "ground-truth check:", "", "| method | believed success, succeeded | believed success, failed | "
              "believed failure, succeeded | believed failure, failed |", "|---|---|---|---|---|"]
    for method, s in summaries.items():
        lines.append(f"| {method} | " + " | ".join(str(n) for n in s["belief"].values()) + " |")
    return "\n".join(lines) + "\n"


def pipelines_of(args: argparse.Namespace) -> dict[str, tuple[str, str]]:
    """Label -> (method, geometry) of each pipeline run on every trial: ``--pipelines``, else the ``--method``s
    with ``--geometry`` (labelled by method)."""
    if args.pipelines:
        return {p: tuple(p.split("/")) for p in args.pipelines}
    return {m: (m, args.geometry) for m in (METHODS if args.method == "both" else (args.method,))}


def _pipeline_list(text: str) -> list[str]:
    names = [p.strip() for p in text.split(",") if p.strip()]
    for name in names:
        method, _, geometry = name.partition("/")
        try:
            EpisodeOptions(method=method, geometry=geometry)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{name!r}: METHOD/GEOMETRY: {exc}") from None
    if not names or len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"{text!r}: distinct METHOD/GEOMETRY pairs, comma-separated")
    return names


def run_eval(stack: Stack, args: argparse.Namespace, out: Path) -> dict[str, list[PickPlaceResult]]:
    pipelines = pipelines_of(args)
    results: dict[str, list[PickPlaceResult]] = {label: [] for label in pipelines}
    out.mkdir(parents=True, exist_ok=True)
    category = episode_task(args.task).episode.category
    with open(out / "trials.jsonl", "w") as log, tqdm(total=args.trials * len(pipelines), desc=f"eval {args.task}", unit="episode") as bar:
        for i in range(args.trials):
            seed = trial_seed(args.seed, i)
            scene = draw_scene_sample(category, args.split, seed, trial_lying(args.start, i))
            for label, (method, geometry) in pipelines.items():
                video = out / f"trial{i:03d}-{label.replace('/', '-')}.mp4" if i < args.videos else None
                options = EpisodeOptions(method=method, geometry=geometry, video=video, retries=args.retries, regrasp=args.regrasp)
                r = run_trial(stack, args.task, scene, seed, options)
                results[label].append(r)
                log.write(json.dumps({"index": i, "pipeline": label, **r.to_dict()}) + "\n")
                log.flush()
                bar.set_postfix({m: f"{sum(x.success for x in rs)}/{len(rs)}" for m, rs in results.items()})
                bar.update()
    return results


def run_trial(stack: Stack, task: str, scene, seed: int, options: EpisodeOptions) -> PickPlaceResult:
    """One trial; an infrastructure fault (a service down or restarted mid-episode) is no robot failure:
    wait for the stack and run the trial again from its reset (at most MAX_INFRA_RETRIES times), the
    faults kept in ``infra_faults``."""
    faults = []
    while True:
        try:
            result = run_pick_place(stack, task, scene, seed, options)
            result.infra_faults = faults
            return result
        except KpamError as exc:
            if exc.code not in INFRASTRUCTURE or len(faults) == MAX_INFRA_RETRIES:
                raise
            faults.append(f"{exc.code.value}: {exc.message}")
            tqdm.write(f"kpam eval: infrastructure fault ({faults[-1][:120]}); waiting for the stack, then the trial again")
            stack.wait_healthy(INFRA_WAIT_S)


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} < 0")
    return value


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} < 1")
    return value


def build_parser() -> argparse.ArgumentParser:
    tasks = task_names()
    p = argparse.ArgumentParser(prog="kpam eval", description="Full pick-and-place episodes over the services on held-out instances: "
                                "success rate, keypoint and placement errors, failure categories (thesis fig. 3-8).")
    p.add_argument("task", choices=tasks, help="a task file in common/tasks")
    p.add_argument("--split", choices=("val", "test"), default="val",
                   help="instance split, neither seen in training: val for development (default), test for a report: "
                        "a new seed, claimed in bench/results/eval/test_seeds.jsonl, the trials kept there")
    p.add_argument("--trials", type=_positive, default=20, help="episodes per method (default 20)")
    p.add_argument("--seed", type=int, help="run seed: trial i uses scene seed trial_seed(seed, i) (default: 0 on val; "
                   "on test a fresh random seed, as a test seed may be run only once)")
    p.add_argument("--method", choices=(*METHODS, "both"), default="kpam", help="kpam, the pose baseline, or both on the same trials")
    p.add_argument("--geometry", choices=GEOMETRIES,
                   help="what the planner knows of the object: none (hand-set carry heights and straight lines), "
                        "keypoints (collision-aware paths around the fixtures, the object unknown), completed "
                        "(kPAM-SC: perception's completed mesh, thesis ch. 4) or template (the pose baseline's fitted "
                        "template mesh: --method pose); default: the task's ([episode] geometry: completed for "
                        "every task)")
    p.add_argument("--pipelines", type=_pipeline_list, help="instead of --method and --geometry: comma-separated METHOD/GEOMETRY "
                   "pairs run on the same trials, e.g. pose/template,kpam/keypoints,kpam/completed (thesis table 4.3)")
    p.add_argument("--start", choices=STARTS, default="upright", help="object start pose: upright, lying on its side, or alternating")
    p.add_argument("--retries", type=_non_negative, default=0, help="attempts after one the episode itself believes failed, "
                   "or whose grasp did not hold (default 0)")
    p.add_argument("--regrasp", action="store_true", help="a mug the episode sees lying is first stood up on the table "
                   "(task mug_upright_on_table), then looked at and picked again")
    p.add_argument("--videos", type=int, default=2, help="record the first N trials per method (default 2)")
    p.add_argument("--out", type=Path, help="output folder (default runs/eval-<task>-<time>)")
    p.add_argument("--in-process", action="store_true", help="run the service cores in this process (same cores, no bus): for debugging")
    p.add_argument("--endpoint", default="tls/127.0.0.1:7449",
                   help="router endpoint of the evaluation's own stack (tls/: mutual TLS and the ACL, as kpam up; tcp/: neither)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for method, geometry in pipelines_of(args).values():
        try:
            EpisodeOptions(method=method, geometry=geometry)
        except ValueError as exc:
            parser.error(str(exc))
    out = args.out or Path("runs") / f"eval-{args.task}-{time.strftime('%Y%m%d-%H%M%S')}"
    command = "kpam eval " + shlex.join(sys.argv[1:] if argv is None else argv)
    report, commit = None, code_commit()
    if args.split == "test":
        if args.seed is None:
            args.seed = eval_ledger.fresh_seed(args.task)
            command += f" --seed {args.seed}"  # drawn: the command that replays it
        try:
            report = eval_ledger.claim(args.task, args.start, args.seed, command, commit)
        except eval_ledger.SeedUsed as exc:
            print(f"kpam eval: {exc}", file=sys.stderr)
            return 2
        print(f"kpam eval: test seed {args.seed}, claimed in {eval_ledger.ledger_path()}", flush=True)
    args.seed = 0 if args.seed is None else args.seed
    try:
        with stack_session(None if args.in_process else args.endpoint, out / "logs") as stack:
            results = run_eval(stack, args, out)
        summaries = {m: summarise(rs) for m, rs in results.items()}
        difference = paired_difference(results["kpam"], results["pose"]) if {"kpam", "pose"} <= set(results) else None
        (out / "summary.json").write_text(json.dumps({"command": command, "commit": commit, "machine": machine(), "task": args.task,
                                                      "split": args.split, "seed": args.seed, "start": args.start, "regrasp": args.regrasp,
                                                      "pipelines": {k: list(v) for k, v in pipelines_of(args).items()},
                                                      "methods": summaries, "kpam_minus_pose": difference}, indent=2))
        table = markdown(args.task, summaries, command, args.split, commit, difference)
        (out / "summary.md").write_text(table)
    finally:
        if report is not None:  # beside its claimed seed; a run that broke off keeps the trials it ran
            eval_ledger.keep(out, report)
    print(table + f"\nwritten to {out}" + (f" (the report: {report})" if report else ""))
    return 0
