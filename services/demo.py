"""`kpam demo`: the main job. Starts the services as processes and hangs a held-out mug on the rack
by its handle with the kPAM pipeline (perception -> kPAM optimisation -> keypoint-guided grasp ->
pick and place), prints the outcome and the keypoint errors, and writes a video."""

from __future__ import annotations

import json
import secrets
from pathlib import Path

from common.scenes import draw_scene_sample
from services.episodes.pick_place import EpisodeOptions, run_pick_place
from services.episodes.task import episode_task
from services.stacks import served_stack

TASK = "mug_on_rack"


def _cm(errors: dict[str, float]) -> str:
    return ", ".join(f"{k} {v * 100:.2f}" for k, v in errors.items()) or "-"


def run_demo(seed: int | None, endpoint: str, out_dir: Path) -> int:
    """0 when the episode ran to an outcome (success or a categorised failure), 1 when the stack broke."""
    seed = secrets.randbelow(2**31) if seed is None else seed
    print(f"kpam demo: starting the services (router {endpoint}, logs in {out_dir / 'logs'})", flush=True)
    with served_stack(endpoint, out_dir / "logs") as stack:
        print(f"kpam demo: {TASK}, a held-out mug, seed {seed}", flush=True)
        scene = draw_scene_sample(episode_task(TASK).episode.category, "test", seed)
        result = run_pick_place(stack, TASK, scene, seed, EpisodeOptions(video=out_dir / "episode.mp4"))
    (out_dir / "result.json").write_text(json.dumps(result.to_dict(), indent=2))
    outcome = "SUCCESS" if result.success else f"FAILURE ({result.failure})"
    print(f"  outcome:            {outcome}: {result.reason}")
    print(f"  pipeline:           {result.method}, object geometry {result.geometry!r} (the task's default)")
    print(f"  keypoint error [cm]: {_cm(result.keypoint_errors)} (detected vs true, {result.perception_latency_s * 1000:.0f} ms per view)")
    print(f"  placement [cm]:     {_cm(result.placement_errors)} (final vs the task's targets)")
    print(f"  own check:          {'placed' if result.believed_success else 'not placed'}: {result.belief}")
    print(f"  simulated / wall:   {result.sim_time:.1f} s / {result.wall_time:.1f} s")
    print("  phases (wall):      " + ", ".join(f"{k} {v:.2f} s" for k, v in result.timings.items()))
    print(f"  video:              {out_dir / 'episode.mp4'}")
    print(f"  result:             {out_dir / 'result.json'}")
    print(f"  replay:             kpam demo --seed {seed}")
    return 0
