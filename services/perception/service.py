"""The perception service on the bus: a thin shell over ``PerceptionCore``."""

from __future__ import annotations

import argparse
from pathlib import Path

from common import keys
from common.bus import Bus
from common.messages import CompleteRequest, DetectRequest, FitTemplateRequest, FuseRequest
from common.service_shell import add_bus_args, bus_config, run_service
from services.perception.core import WEIGHTS_DIR, PerceptionCore


def declare(bus: Bus, core: PerceptionCore, inst: str):
    bus.serve(keys.perception_detect(inst), DetectRequest, lambda r, _k: core.detect(r))
    bus.serve(keys.perception_fuse(inst), FuseRequest, lambda r, _k: core.fuse(r))
    bus.serve(keys.perception_fit_template(inst), FitTemplateRequest, lambda r, _k: core.fit_template(r))
    bus.serve(keys.perception_complete(inst), CompleteRequest, lambda r, _k: core.complete(r))
    return lambda: {"weights_dir": str(core.weights_dir), "loaded": ",".join(core.loaded())}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="kpam perception", description="RGB-D + calibration (+ instance mask) -> keypoints (integral network) and the instance cloud; the pose baseline's template fit.")
    parser.add_argument("--instance", default="perception0", help="instance name in the keys (default perception0)")
    parser.add_argument("--weights-dir", type=Path, default=WEIGHTS_DIR, help=f"<category>.pt files, loaded on first use (default {WEIGHTS_DIR})")
    add_bus_args(parser)
    args = parser.parse_args(argv)
    core = PerceptionCore(args.weights_dir)
    run_service("perception", args.instance, bus_config(args, "perception"), lambda bus: declare(bus, core, args.instance))
