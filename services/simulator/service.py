"""The simulator on the bus: a thin shell over ``SimulatorCore``."""

from __future__ import annotations

import argparse
import threading

from common import keys
from common.bus import Bus
from common.messages import DeleteWorldRequest, RecordRequest, RenderRequest, ResetRequest, SegmentationRequest, StepRequest, TruthRequest
from common.service_shell import add_bus_args, bus_config, run_service
from services.simulator.core import MAX_WORLDS, WORLD_TTL_S, SimulatorCore

REALTIME_TICK = 0.02  # [s] physics advanced per hold tick in real-time mode (50 Hz joint state)


def world_of(key: str) -> str:
    """The world id in ``kpam/<svc>/<inst>/<world>/...``."""
    return key.split("/")[3]


def declare(bus: Bus, core: SimulatorCore, inst: str):
    state_publishers = {}
    publishers_lock = threading.Lock()  # a zenoh publisher undeclared while another thread puts on it raises

    def publish_state(world_id: str, reply):
        """Joint state after a step; encoded only when someone subscribes (matching)."""
        with publishers_lock:
            pub = state_publishers.get(world_id)
            if pub is None:
                pub = state_publishers[world_id] = bus.publisher(keys.sim_joint_state(inst, world_id))
            if pub.has_subscribers():
                pub.put(reply.state)
        return reply

    def forget_removed_worlds():
        """Undeclare the joint-state publishers of worlds deleted or expired."""
        with publishers_lock:
            for world_id in set(state_publishers) - set(core.world_ids()):
                bus.undeclare(state_publishers.pop(world_id))

    def on_reset(req, _key):
        reply = core.reset(req)
        forget_removed_worlds()
        bus.put(keys.truth(inst, req.world_id), core.truth(req.world_id))
        return reply

    def on_delete(_req, key):
        reply = core.delete(world_of(key))
        forget_removed_worlds()
        return reply

    bus.serve(keys.sim_reset(inst), ResetRequest, on_reset)
    bus.serve(keys.sim_delete(inst, "*"), DeleteWorldRequest, on_delete)
    bus.serve(keys.sim_step(inst, "*"), StepRequest, lambda r, k: publish_state(world_of(k), core.step(world_of(k), r)))
    bus.serve(keys.sim_render(inst, "*"), RenderRequest, lambda r, k: core.render(world_of(k), r))
    bus.serve(keys.sim_record(inst, "*"), RecordRequest, lambda r, k: core.record(world_of(k), r))
    bus.serve(keys.truth(inst, "*"), TruthRequest, lambda _r, k: core.truth(world_of(k)))
    bus.serve(keys.truth_segmentation(inst, "*"), SegmentationRequest, lambda r, k: core.segmentation(world_of(k), r))
    return lambda: {"worlds": ",".join(core.world_ids()), "realtime": str(core.realtime)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="kpam simulator", description="MuJoCo worlds by id: reset, lockstep step, render, truth.")
    parser.add_argument("--instance", default="sim0", help="instance name in the keys (default sim0)")
    parser.add_argument("--realtime", action="store_true", help="pace to the wall clock and keep worlds moving (for watching)")
    parser.add_argument("--world-ttl", type=float, default=WORLD_TTL_S, metavar="S",
                        help=f"a reset that finds {MAX_WORLDS} worlds removes those idle for S seconds (default {WORLD_TTL_S:.0f})")
    add_bus_args(parser)
    args = parser.parse_args(argv)
    core = SimulatorCore(realtime=args.realtime, world_ttl_s=args.world_ttl)

    def tick(bus: Bus):
        core.hold_tick(REALTIME_TICK)
        for w in core.world_ids():
            bus.put(keys.sim_joint_state(args.instance, w), core.state(w))

    try:
        run_service("simulator", args.instance, bus_config(args, "simulator"), lambda bus: declare(bus, core, args.instance),
                    tick=tick if args.realtime else None, tick_period=REALTIME_TICK)
    finally:
        core.close()
