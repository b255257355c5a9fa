"""`kpam demo`: the main job. Starts the services as processes, lifts a random mug through
planner and controller, prints what happened, and writes a video."""

from __future__ import annotations

import json
import secrets
from pathlib import Path

from common.bus import Bus, BusConfig
from services.episode import run_lift_episode
from services.stack import Stack
from services.supervisor import Supervisor


def run_demo(seed: int | None, endpoint: str, out_dir: Path) -> int:
    seed = secrets.randbelow(2**31) if seed is None else seed
    sup = Supervisor(endpoint, out_dir / "logs")
    try:
        print(f"kpam demo: starting the services (router {endpoint}, logs in {sup.log_dir})", flush=True)
        sup.start_stack()
        sup.wait_ready()
        with Bus(BusConfig(connect=(endpoint,))) as bus:
            print(f"kpam demo: lifting a random procedural mug, seed {seed}", flush=True)
            result = run_lift_episode(Stack(bus), seed, video=out_dir / "lift.mp4")
    finally:
        sup.stop()
    (out_dir / "result.json").write_text(json.dumps(result.to_dict(), indent=2))
    print(f"  outcome:            {'SUCCESS' if result.success else 'FAILURE'}: {result.reason}")
    print(f"  mug rise (truth):   {result.rise * 100:.1f} cm; slip in the grasp during 2 s: {result.slip * 1000:.1f} mm")
    print(f"  pre-grasp error:    {result.pre_grasp_pos_err * 1000:.2f} mm, {result.pre_grasp_rot_err * 57.2958:.3f} deg")
    print(f"  simulated / wall:   {result.sim_time:.1f} s / {result.wall_time:.1f} s "
          f"(real-time factor {result.sim_time / max(result.wall_time, 1e-9):.1f}x)")
    print("  phases (wall):      " + ", ".join(f"{k} {v:.2f} s" for k, v in result.timings.items()))
    print(f"  video:              {out_dir / 'lift.mp4'}")
    print(f"  result:             {out_dir / 'result.json'}")
    print(f"  replay:             kpam demo --seed {seed}")
    return 0 if result.success else 1
