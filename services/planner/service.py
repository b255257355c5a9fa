"""The planner on the bus: a thin shell over ``PlannerCore``."""

from __future__ import annotations

import argparse

from common import keys
from common.bus import Bus
from common.messages import GraspRequest, IkRequest, KpamRequest, PlanRequest
from common.service_shell import add_bus_args, bus_config, run_service
from services.planner.core import PlannerCore


def declare(bus: Bus, core: PlannerCore, inst: str):
    bus.serve(keys.planner_ik(inst), IkRequest, lambda r, _k: core.solve_ik(r))
    bus.serve(keys.planner_plan(inst), PlanRequest, lambda r, _k: core.plan(r))
    bus.serve(keys.planner_kpam(inst), KpamRequest, lambda r, _k: core.solve_kpam(r))
    bus.serve(keys.planner_grasp(inst), GraspRequest, lambda r, _k: core.plan_grasp(r))
    return lambda: {}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="kpam planner", description="IK (placo, with restarts), joint-space paths to gripper poses, keypoint-guided grasps and the kPAM optimisation.")
    parser.add_argument("--instance", default="planner0", help="instance name in the keys (default planner0)")
    add_bus_args(parser)
    args = parser.parse_args(argv)
    core = PlannerCore()
    run_service("planner", args.instance, bus_config(args, "planner"), lambda bus: declare(bus, core, args.instance))
