"""The controller on the bus: a thin shell over ``ControllerCore``."""

from __future__ import annotations

import argparse

from common import keys
from common.bus import Bus
from common.messages import ExecuteRequest, GripperRequest, HoldRequest, ServoCommand, StepReply, StatusRequest
from common.service_shell import add_bus_args, bus_config, run_service
from services.controller.core import ControllerCore

STEP_TIMEOUT = 60.0  # [s] wall time for one lockstep chunk


def declare(bus: Bus, inst: str, watchdog_s: float) -> tuple[ControllerCore, callable]:
    status_pub = bus.publisher(keys.ctrl_status(inst), block=True)
    core = ControllerCore(
        inst,
        step=lambda sim, world, req: bus.call(keys.sim_step(sim, world), req, StepReply, timeout=STEP_TIMEOUT),
        on_status=status_pub.put,
        watchdog_s=watchdog_s,
    )
    bus.serve(keys.ctrl_execute(inst), ExecuteRequest, lambda r, _k: core.execute(r))
    bus.serve(keys.ctrl_gripper(inst), GripperRequest, lambda r, _k: core.gripper(r))
    bus.serve(keys.ctrl_hold(inst), HoldRequest, lambda r, _k: core.hold(r))
    bus.serve(keys.ctrl_status(inst), StatusRequest, lambda _r, _k: core.status())
    bus.subscribe(keys.ctrl_servo(inst), ServoCommand, lambda _k, cmd: core.servo(cmd))
    return core, lambda: {"mode": core.status().mode.value, "world": core.status().world_id}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="kpam controller", description="Executes joint paths (ruckig) and gripper moves against a simulated world.")
    parser.add_argument("--instance", default="ctrl0", help="instance name in the keys (default ctrl0)")
    parser.add_argument("--watchdog", type=float, default=0.25, metavar="S", help="hold the arm after S seconds without servo commands")
    add_bus_args(parser)
    args = parser.parse_args(argv)
    cores: list[ControllerCore] = []

    def setup(bus: Bus):
        core, detail = declare(bus, args.instance, args.watchdog)
        cores.append(core)
        return detail

    run_service("controller", args.instance, bus_config(args, "controller"), setup, tick=lambda _bus: cores[0].tick(), tick_period=0.01)
