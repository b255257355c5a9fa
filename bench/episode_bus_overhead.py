"""The lift episode through the bus (services as processes on loopback) against an in-process
run of the same cores, alternating seeds in one run so both see the same machine load.
Target: the bus adds at most 20% of wall time."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.report import write
from services.episodes.lift import run_lift_episode
from services.stacks import local_stack, served_stack


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=10, help="episodes per mode")
    parser.add_argument("--endpoint", default="tcp/127.0.0.1:7461")
    args = parser.parse_args()
    local, _ = local_stack()
    walls = {"in-process": [], "bus": []}
    sims, ok = [], {"in-process": 0, "bus": 0}
    with served_stack(args.endpoint, Path(tempfile.mkdtemp(prefix="kpam-bench-"))) as remote:
        run_lift_episode(remote, 0, "warmup")
        run_lift_episode(local, 0, "warmup")
        for seed in tqdm(range(1, args.episodes + 1), desc="episodes"):
            for mode, stack in (("in-process", local), ("bus", remote)) if seed % 2 else (("bus", remote), ("in-process", local)):
                r = run_lift_episode(stack, seed, f"ep-{mode}")
                walls[mode].append(r.wall_time)
                ok[mode] += r.success
                sims.append(r.sim_time)
    w_local, w_bus = np.sum(walls["in-process"]), np.sum(walls["bus"])
    rtf = np.sum(sims) / (w_local + w_bus)
    body = (
        "| mode | episodes | successes | wall per episode [s] |\n|---|---|---|---|\n"
        f"| in-process cores (LocalBus) | {args.episodes} | {ok['in-process']} | {w_local / args.episodes:.3f} |\n"
        f"| services over Zenoh | {args.episodes} | {ok['bus']} | {w_bus / args.episodes:.3f} |\n\n"
        f"**Bus / in-process wall-time ratio: {w_bus / w_local:.3f}** (target ≤ 1.20), measured alternating in one run.\n"
        f"Simulated time per episode {np.mean(sims):.2f} s; real-time factor over both modes {rtf:.1f}×.\n"
    )
    write("episode_bus_overhead", "Lift episode: bus against in-process", body)


if __name__ == "__main__":
    main()
