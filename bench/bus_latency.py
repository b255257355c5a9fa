"""Zenoh lockstep step-call latency (p50, p99) against the in-process call of the same core.

Starts a router and a simulator process on loopback, resets a world, then times
StepRequests of one physics step each, through the bus and in-process."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from bench.report import percentiles_us, write
from common import keys
from common.bus import Bus, BusConfig
from common.messages import ControlMode, HealthReply, HealthRequest, ResetRequest, StepReply, StepRequest
from common.robot.model import Q_HOME
from common.scenes import single_object_scene
from services.simulator.core import SimulatorCore
from services.episodes.client import Stack
from services.supervisor import Supervisor
from tqdm import tqdm


def time_calls(fn, n: int, label: str) -> list[float]:
    out = []
    for _ in tqdm(range(n), desc=label, leave=False):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--calls", type=int, default=3000, help="timed calls per case")
    parser.add_argument("--endpoint", default="tcp/127.0.0.1:7460")
    args = parser.parse_args()

    req = StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=1)
    scene = single_object_scene("mug", 0)
    local = SimulatorCore()
    local.reset(ResetRequest("bench", scene, 0))
    sup = Supervisor(args.endpoint, Path(tempfile.mkdtemp(prefix="kpam-bench-")))
    sup.start("router", ["router", "--listen", args.endpoint])
    sup.start("simulator", ["simulator", "--connect", args.endpoint])
    try:
        with Bus(BusConfig(connect=(args.endpoint,))) as bus:
            bus.wait_alive([keys.alive("simulator", "sim0")])
            Stack(bus).reset("bench", scene, 0)
            step_key = keys.sim_step("sim0", "bench")
            for _ in range(200):  # warm up
                bus.call(step_key, req, StepReply)
            cases = {
                "step, in-process core": time_calls(lambda: local.step("bench", req), args.calls, "local"),
                "step over Zenoh (1 physics step)": time_calls(lambda: bus.call(step_key, req, StepReply), args.calls, "bus"),
                "health over Zenoh (no work)": time_calls(lambda: bus.call(keys.health("simulator", "sim0"), HealthRequest(), HealthReply),
                                                          args.calls, "health"),
            }
    finally:
        sup.stop()
    rows = ["| call | p50 [µs] | p99 [µs] |", "|---|---|---|"]
    for name, samples in cases.items():
        p50, p99 = percentiles_us(samples)
        rows.append(f"| {name} | {p50:.0f} | {p99:.0f} |")
    bus_p50 = percentiles_us(cases["step over Zenoh (1 physics step)"])[0]
    local_p50 = percentiles_us(cases["step, in-process core"])[0]
    body = "\n".join(rows) + (f"\n\n{args.calls} calls each; the bus adds {bus_p50 - local_p50:.0f} µs (p50) to a lockstep step call: "
                              "peers on loopback, connected through the router and then directly.\n")
    write("bus_latency", "Zenoh lockstep step-call latency", body)


if __name__ == "__main__":
    main()
