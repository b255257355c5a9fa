"""Simulator throughput: physics steps per second of the world core, renders per second per
OpenGL backend, and the real-time factor of the lift episode (in-process cores)."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.report import write

RENDER_PROBE = """
import json, time
from common.messages import RenderRequest, ResetRequest
from common.scenes import single_object_scene
from services.simulator.core import SimulatorCore
core = SimulatorCore(); core.reset(ResetRequest("r", single_object_scene("mug", 0), 0))
out = {}
for w, h in ((128, 128), (320, 240), (640, 480)):
    for depth in (False, True):
        core.render("r", RenderRequest("wrist_camera", w, h, depth))
        t = time.perf_counter(); n = 40
        for _ in range(n):
            core.render("r", RenderRequest("wrist_camera", w, h, depth))
        out[f"{w}x{h} {'RGB-D' if depth else 'RGB'}"] = n / (time.perf_counter() - t)
core.close()
print(json.dumps(out))
"""


def steps_per_second(n_steps: int) -> dict[str, float]:
    from common.messages import ControlMode, ResetRequest, StepRequest
    from common.robot.model import Q_HOME
    from common.scenes import single_object_scene
    from services.simulator.core import SimulatorCore

    core = SimulatorCore()
    core.reset(ResetRequest("s", single_object_scene("mug", 0), 0))
    out = {}
    hold = StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=n_steps)
    t = time.perf_counter()
    core.step("s", hold)
    out["arm holding, mug resting on the table (one request)"] = n_steps / (time.perf_counter() - t)
    wave = Q_HOME + 0.3 * np.sin(np.linspace(0, 6, n_steps // 2))[:, None]
    moving = StepRequest(ControlMode.POSITION, wave, n_steps=2)
    t = time.perf_counter()
    core.step("s", moving)
    out["arm moving, 2 physics steps per setpoint"] = n_steps / (time.perf_counter() - t)
    single = StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=1)
    t = time.perf_counter()
    for _ in range(2000):
        core.step("s", single)
    out["one physics step per request (Python call overhead)"] = 2000 / (time.perf_counter() - t)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=10000, help="physics steps per case (at most 10,000 per request)")
    parser.add_argument("--episodes", type=int, default=5, help="lift episodes for the real-time factor")
    args = parser.parse_args()
    root = str(Path(__file__).resolve().parents[1])
    rows = ["| case | steps/s |", "|---|---|"]
    rows += [f"| {k} | {v:,.0f} |" for k, v in steps_per_second(args.steps).items()]

    renders = {}
    for backend in ("egl", "osmesa"):
        env = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"} | {"MUJOCO_GL": backend}  # mujoco set it for this process
        r = subprocess.run([sys.executable, "-c", RENDER_PROBE], capture_output=True, text=True, env=env, cwd=root)
        renders[backend] = json.loads(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 else None
        if r.returncode:
            print(f"{backend} failed:\n{r.stderr[-2000:]}", file=sys.stderr)
    sizes = next(v for v in renders.values() if v)
    rrows = ["| image | " + " | ".join(f"{b} [frames/s]" for b in renders) + " |", "|---" * (len(renders) + 1) + "|"]
    for k in sizes:
        rrows.append(f"| {k} | " + " | ".join(f"{v[k]:.0f}" if v else "failed" for v in renders.values()) + " |")

    from services.episodes.lift import run_lift_episode
    from services.stacks import local_stack

    stack, _ = local_stack()
    sims, walls = [], []
    for seed in range(args.episodes):
        r = run_lift_episode(stack, seed, "rtf")
        sims.append(r.sim_time)
        walls.append(r.wall_time)
    rtf = sum(sims) / sum(walls)
    body = ("## Physics\n\n" + "\n".join(rows) + "\n\n## Rendering (wrist camera, no shadows, no MSAA)\n\n" + "\n".join(rrows)
            + f"\n\n## Lift episode\n\n{args.episodes} episodes in-process: {np.mean(sims):.2f} s simulated in {np.mean(walls):.3f} s wall "
            f"each, **real-time factor {rtf:.1f}×**.\n")
    write("sim_throughput", "Simulator throughput", body)


if __name__ == "__main__":
    main()
