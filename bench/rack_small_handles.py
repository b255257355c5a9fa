"""Hanging mugs whose handle opening is small: `kpam eval mug_on_rack`'s episode (kPAM-SC, upright starts, in-process)
on the `val` instances whose clear opening (height or width) is under --opening, the scenes of a run seed's trials
taken in order where the instance qualifies. The 12 mm peg leaves a 15 mm opening a 3 mm window: what the insertion
search's grid must not step over. Writes bench/results/rack_small_handles.md and the trial-level JSON beside it."""

from __future__ import annotations

import argparse
import json

import numpy as np
from tqdm import tqdm

from bench.report import RESULTS, write
from common.objects.registry import get_category
from common.scenes import SceneSample, draw_scene_sample
from services.episodes.pick_place import EpisodeOptions
from services.evaluate import run_trial, trial_seed
from services.stacks import local_stack

TASK = "mug_on_rack"
MAX_SCAN = 5000  # trial indices looked at for qualifying instances


def small_scenes(seed: int, opening: float, n: int) -> list[tuple[int, int, SceneSample, tuple[float, float]]]:
    """(trial index, trial seed, scene, (opening height, width) [m]) of the first ``n`` upright val scenes of run
    ``seed`` whose mug's opening is under ``opening`` [m]."""
    mug, out = get_category("mug"), []
    for index in range(MAX_SCAN):
        trial = trial_seed(seed, index)
        scene = draw_scene_sample("mug", "val", trial, False)
        params = mug.sample_params(np.random.default_rng(scene.instance_seed))
        if min(params.handle_height, params.handle_width) < opening:
            out.append((index, trial, scene, (params.handle_height, params.handle_width)))
            if len(out) == n:
                break
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[71, 72], help="val run seeds (default 71 72)")
    parser.add_argument("--trials", type=int, nargs="+", default=[16, 32],
                        help="qualifying scenes of each run seed, in turn (one: for every seed; default 16 32)")
    parser.add_argument("--opening", type=float, default=0.017, help="[m] the opening bound (default 0.017)")
    args = parser.parse_args()
    if len(args.trials) not in (1, len(args.seeds)):
        parser.error("--trials: one count, or one per seed")
    counts = args.trials * len(args.seeds) if len(args.trials) == 1 else args.trials
    stack = local_stack()[0]
    scenes = [(seed, *s) for seed, n in zip(args.seeds, counts) for s in small_scenes(seed, args.opening, n)]
    rows = []
    for seed, index, trial, scene, (height, width) in tqdm(scenes, desc="rack, small handles", unit="episode"):
        r = run_trial(stack, TASK, scene, trial, EpisodeOptions()).to_dict()
        rows.append({"run_seed": seed, "index": index, "seed": trial, "instance_seed": scene.instance_seed,
                     "opening_mm": [round(height * 1e3, 1), round(width * 1e3, 1)], "success": r["success"],
                     "failure": r["failure"], "reason": r["reason"], "keypoint_errors": r["keypoint_errors"],
                     "collisions": len(r["collisions"])})
    name = "rack_small_handles"
    (RESULTS / f"{name}.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    failed = [row for row in rows if not row["success"]]
    body = (f"{sum(row['success'] for row in rows)} of {len(rows)} placed (val run seeds {args.seeds}, openings under "
            f"{args.opening * 1e3:.0f} mm, upright starts, kPAM-SC); trials with a collision: "
            f"{sum(row['collisions'] > 0 for row in rows)}. Trials: `bench/results/{name}.jsonl`.\n\n"
            "| run seed | trial | opening h x w [mm] | failure | reason |\n|---|---|---|---|---|\n"
            + "".join(f"| {row['run_seed']} | {row['index']} | {row['opening_mm'][0]} x {row['opening_mm'][1]} | "
                      f"{row['failure']} | {row['reason'][:120]} |\n" for row in failed))
    write(name, "Rack insertions of mugs with small handle openings", body)


if __name__ == "__main__":
    main()
