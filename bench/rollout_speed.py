"""Rollout speed (issue: rollouts as an engine): the same held-out rack trials, pinned to one core, as
- full perception-to-placement kPAM rollouts, in process and over the bus (services as processes);
- rollouts with given keypoints (the true ones: no keypoint network, the grasp planner's view still
  rendered), in process;
- the physics alone: every step request of each in-process full rollout replayed on a fresh world,
  with no perception, planning or bus;
- optionally (``--baseline REF``) the same trials at another commit, in process and over the bus, run
  by that commit's own `kpam eval` in a temporary worktree, for the before/after comparison in one run.

Targets: full rollout median ≤ 1.0 s, given keypoints ≤ 0.5 s, wall ≤ 1.5× physics only, bus ≤ 1.2× in
process, no lower success rate than the baseline. Writes bench/results/rollout_speed.md and the
trial-level bench/results/rollout_speed.jsonl.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.report import RESULTS, write
from common.messages import ResetRequest
from common.scenes import draw_scene_sample, scene_spec
from services.episodes.pick_place import EpisodeOptions, run_pick_place
from services.evaluate import trial_seed
from services.risk.pipeline import GEOMETRY
from services.simulator.core import SimulatorCore
from services.stacks import local_stack, served_stack

TASK = "mug_on_rack"
ROOT = Path(__file__).resolve().parents[1]


class StepLog:
    """Records every step request the in-process simulator core answers, per world, in order."""

    def __init__(self):
        self.requests: list = []
        self._step = SimulatorCore.step

    def __enter__(self):
        log = self.requests

        def step(core, world_id, req):
            log.append(req)
            return self._step(core, world_id, req)

        SimulatorCore.step = step
        return self

    def __exit__(self, *exc):
        SimulatorCore.step = self._step


def physics_only(scene, seed: int, requests: list) -> float:
    """[s] wall to replay ``requests`` on a fresh world of ``scene``: the physics alone."""
    core = SimulatorCore()
    core.reset(ResetRequest("replay", scene_spec(scene), seed))
    started = time.perf_counter()
    for req in requests:
        core.step("replay", req)
    return time.perf_counter() - started


def baseline(ref: str, trials: int, seed: int, endpoint: str) -> dict[str, list[dict]]:
    """The trials at commit ``ref``, by its own `kpam eval`, in process and over the bus."""
    out: dict[str, list[dict]] = {}
    with tempfile.TemporaryDirectory(prefix="kpam-baseline-") as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), ref], check=True, capture_output=True)
        try:
            for mode, extra in (("in-process", ["--in-process"]), ("bus", ["--endpoint", endpoint])):
                dest = Path(tmp) / mode
                subprocess.run([sys.executable, "-m", "services.cli", "eval", TASK, "--split", "test", "--trials", str(trials),
                                "--seed", str(seed), "--videos", "0", "--out", str(dest), *extra], cwd=tree, check=True)
                out[mode] = [json.loads(line) for line in (dest / "trials.jsonl").read_text().splitlines()]
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=True)
    return out


def run(stack, trials: int, seed: int, options: EpisodeOptions, desc: str, log: StepLog | None = None):
    """[(result, the step requests of its episode)] for trials 0..trials-1 of run ``seed``."""
    out = []
    for i in tqdm(range(trials), desc=desc, unit="rollout"):
        s = trial_seed(seed, i)
        start = len(log.requests) if log else 0
        r = run_pick_place(stack, TASK, draw_scene_sample("mug", "test", s), s, options)
        out.append((r, log.requests[start:] if log else []))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=30, help="rack trials per mode (default 30)")
    parser.add_argument("--seed", type=int, default=0, help="run seed: trial i is trial_seed(seed, i), as in `kpam eval` (default 0)")
    parser.add_argument("--core", type=int, default=0, help="the one CPU core everything runs on (default 0)")
    parser.add_argument("--baseline", metavar="REF", help="also run the trials at this commit (e.g. 4999e11), in process and over the bus")
    parser.add_argument("--endpoint", default="tcp/127.0.0.1:7463", help="router of the bus runs")
    args = parser.parse_args()
    os.sched_setaffinity(0, {args.core})  # children (the services, the baseline) inherit it

    before = baseline(args.baseline, args.trials, args.seed, "tcp/127.0.0.1:7464") if args.baseline else {}
    stack, _ = local_stack()
    with StepLog() as log:
        full = run(stack, args.trials, args.seed, EpisodeOptions(geometry=GEOMETRY), "full, in process", log)
    given_kp = run(stack, args.trials, args.seed, EpisodeOptions(keypoints="given", keypoint_offsets_W=({},), geometry=GEOMETRY), "given keypoints, in process")
    physics = [physics_only(draw_scene_sample("mug", "test", trial_seed(args.seed, i)), trial_seed(args.seed, i), reqs)
               for i, (_, reqs) in enumerate(tqdm(full, desc="physics only", unit="rollout"))]
    with tempfile.TemporaryDirectory(prefix="kpam-bench-") as logs, served_stack(args.endpoint, Path(logs)) as remote:
        bus = run(remote, args.trials, args.seed, EpisodeOptions(geometry=GEOMETRY, world_id="bench"), "full, over the bus")

    rows = []
    for i in range(args.trials):
        row = {"index": i, "seed": trial_seed(args.seed, i), "physics_only_wall_s": physics[i]}
        for name, results in (("full", full), ("given", given_kp), ("bus", bus)):
            r = results[i][0]
            row[name] = {"success": r.success, "believed": r.believed_success, "reason": r.reason, "wall_s": r.wall_time,
                         "sim_s": r.sim_time, "timings": r.timings}
        for mode, trials in before.items():
            b = trials[i]
            row[f"baseline {mode}"] = {"success": b["success"], "reason": b["reason"], "wall_s": b["wall_time"], "sim_s": b["sim_time"]}
        rows.append(row)
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "rollout_speed.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    write("rollout_speed", f"Rollout speed: {args.trials} held-out {TASK} trials on one core", report(rows, args))


def report(rows: list[dict], args) -> str:
    def med(key, field="wall_s"):
        return float(np.median([r[key][field] for r in rows]))

    def ok(key):
        return sum(r[key]["success"] for r in rows)

    physics = float(np.median([r["physics_only_wall_s"] for r in rows]))
    ratio_physics = float(np.median([r["full"]["wall_s"] / r["physics_only_wall_s"] for r in rows]))
    ratio_bus = float(np.sum([r["bus"]["wall_s"] for r in rows]) / np.sum([r["full"]["wall_s"] for r in rows]))
    lines = ["| rollout | successes | median wall [s] | median simulated [s] | target |", "|---|---|---|---|---|"]
    for key, what in (("baseline in-process", "before, in process"), ("baseline bus", "before, over the bus")):
        if key in rows[0]:
            lines.append(f"| {what} (`--baseline {args.baseline}`) | {ok(key)}/{len(rows)} | {med(key):.2f} | {med(key, 'sim_s'):.1f} | |")
    lines += [f"| full kPAM, in process | {ok('full')}/{len(rows)} | {med('full'):.2f} | {med('full', 'sim_s'):.1f} | ≤ 1.0 s |",
              f"| full kPAM, over the bus | {ok('bus')}/{len(rows)} | {med('bus'):.2f} | {med('bus', 'sim_s'):.1f} | |",
              f"| given keypoints, in process | {ok('given')}/{len(rows)} | {med('given'):.2f} | {med('given', 'sim_s'):.1f} | ≤ 0.5 s |",
              f"| physics only (the full rollouts' steps replayed) | | {physics:.2f} | | |", "",
              f"- Wall / physics only, median over trials: **{ratio_physics:.2f}** (target ≤ 1.5).",
              f"- Over the bus / in process, total wall: **{ratio_bus:.2f}** (target ≤ 1.2).", ""]
    phases = sorted({k for r in rows for k in r["full"]["timings"]}, key=list(rows[0]["full"]["timings"]).index)
    lines.append("Median wall per phase, full in process: " + ", ".join(
        f"{p} {np.median([r['full']['timings'].get(p, 0.0) for r in rows]):.3f} s" for p in phases) + ".")
    changed = [r for r in rows if "baseline in-process" in r and r["baseline in-process"]["success"] != r["full"]["success"]]
    if "baseline in-process" in rows[0]:
        lines += ["", f"Trials whose outcome changed from the baseline (in process): {len(changed) or 'none'}."]
        lines += [f"- trial {r['index']}: {r['baseline in-process']['reason']} → {r['full']['reason']}" for r in changed]
    lines += ["", "Trial by trial: `bench/results/rollout_speed.jsonl`."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
