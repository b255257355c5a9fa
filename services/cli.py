"""The `kpam` command: run the stack, one service, a router, a spy, or the demo."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from common.bus import DEFAULT_ROUTER, DEFAULT_SECURE_ROUTER
from common.service_shell import add_bus_args, bus_config
from services.supervisor import INSTANCES

SERVICE_MAINS = {
    "simulator": "services.simulator.service",
    "planner": "services.planner.service",
    "controller": "services.controller.service",
    "perception": "services.perception.service",
    "risk": "services.risk.service",
}
TOOL_MAINS = {  # commands that are not services but parse their own flags too
    "data": ("services.datagen.views", "render self-labelled RGB-D keypoint and mask data (docs/data_format.md)"),
    "eval": ("services.evaluate", "pick-and-place episodes over the services on held-out instances: success rate, errors, videos"),
    "certs": ("common.certs", "make a CA and a certificate per bus subject for mutual TLS (`kpam up` makes runs/certs)"),
    "reproduce": ("services.reproduce", "a thesis result from its command: table-4.2, table-4.3 (kPAM-SC), table-8.1, fig-8-2, table-8.2, table-8.3, fig-8-4 (risk)"),
}
CERTS_DIR = Path("runs") / "certs"  # what `kpam up` uses (made if missing); clients: KPAM_TLS=runs/certs
TRAIN_MAINS = {"keypoints": "services.perception.train_keypoints", "shape": "services.perception.train_shape",
               "error-model": "services.risk.error_models", "texture-vae": "services.risk.textures.texture_set"}  # `kpam train <model> ...` parses its own flags


def _run_dir(name: str) -> Path:
    return Path("runs") / f"{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_up(args: argparse.Namespace) -> int:
    from services.supervisor import run_up

    tls_dir = None if args.insecure else CERTS_DIR
    endpoint = args.endpoint or (DEFAULT_ROUTER if args.insecure else DEFAULT_SECURE_ROUTER)
    if tls_dir is not None and not endpoint.startswith("tls/"):
        print(f"kpam up: {endpoint} is not a tls/ endpoint: with certificates the router speaks TLS only "
              "(or run --insecure)", file=sys.stderr)
        return 2
    return run_up(endpoint, _run_dir("up"), router=not args.no_router, realtime=args.realtime, tls_dir=tls_dir)


def cmd_router(args: argparse.Namespace) -> int:
    from common.bus import Bus, Shutdown, router_config

    shutdown = Shutdown().install()
    listen = args.listen or [DEFAULT_SECURE_ROUTER if args.tls else DEFAULT_ROUTER]
    with Bus(router_config(tuple(listen), args.tls)):
        print(f"kpam router: listening on {', '.join(listen)}{' with mutual TLS and the ACL' if args.tls else ''}", flush=True)
        shutdown.wait()
    return 0


def cmd_health(args: argparse.Namespace) -> int:
    """Ask one service instance for its health: the reply as JSON, exit 0; else the error, exit 1 (a healthcheck)."""
    import json

    from common import keys
    from common.bus import Bus
    from common.errors import KpamError
    from common.messages import HealthReply, HealthRequest
    from common.schema import to_json

    inst = args.instance or {"risk-worker": "w0"}.get(args.service) or INSTANCES[args.service]
    try:
        with Bus(bus_config(args, args.subject)) as bus:
            reply = bus.call(keys.health(args.service, inst), HealthRequest(), HealthReply, timeout=args.timeout)
    except (KpamError, OSError, RuntimeError) as exc:
        print(f"kpam health: {args.service}/{inst}: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(to_json(reply.to_wire())))
    return 0


def cmd_spy(args: argparse.Namespace) -> int:
    from services.spy import run_spy

    run_spy(args.keyexpr, bus_config(args), count=args.count, as_json=args.json)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from services.demo import run_demo

    return run_demo(seed=args.seed, endpoint=args.endpoint, out_dir=_run_dir("demo"))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kpam", description="kpam: category-level manipulation services on a Zenoh bus, in MuJoCo.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("up", help="start every service (and a router) as separate processes; Ctrl-C stops them all")
    p.add_argument("--endpoint", help=f"router endpoint (default {DEFAULT_SECURE_ROUTER}; --insecure: {DEFAULT_ROUTER})")
    p.add_argument("--insecure", action="store_true",
                   help=f"no TLS and no access control (development); by default every process authenticates with {CERTS_DIR}")
    p.add_argument("--no-router", action="store_true", help="connect to a router that is already running")
    p.add_argument("--realtime", action="store_true", help="run the simulator in real time, for watching")
    p.set_defaults(func=cmd_up)

    for name in SERVICE_MAINS:
        p = sub.add_parser(name, help=f"run the {name} service alone", add_help=False)
        p.set_defaults(func=None, service=name)

    p = sub.add_parser("train", help="train a model: `kpam train keypoints --category mug`, `kpam train error-model --data F` "
                                     "(see `kpam train MODEL --help`)")
    p.add_argument("model", choices=TRAIN_MAINS)

    for name, (_, help_text) in TOOL_MAINS.items():
        p = sub.add_parser(name, help=help_text, add_help=False)
        p.set_defaults(func=None)

    p = sub.add_parser("router", help="run a Zenoh router (Python session in router mode; no REST plugin)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER}, with --tls {DEFAULT_SECURE_ROUTER})")
    p.add_argument("--tls", metavar="DIR", help="certificates from `kpam certs DIR`: mutual TLS, and the ACL of common/access.py")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("health", help="ask a service for its health (JSON; exit 1 when it does not answer): a healthcheck")
    p.add_argument("service", choices=[*SERVICE_MAINS, "risk-worker"])
    p.add_argument("--instance", help="instance name (default: the service's default, e.g. sim0)")
    p.add_argument("--subject", default="runner", help="whose certificate with --tls (default runner; a container: its own service)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="seconds to wait for the reply (default 5)")
    add_bus_args(p)
    p.set_defaults(func=cmd_health)

    p = sub.add_parser("spy", help="print the decoded messages on a key expression, e.g. 'kpam/simulator/**' or 'kpam/alive/**'")
    p.add_argument("keyexpr")
    p.add_argument("--count", type=int, help="stop after this many messages")
    p.add_argument("--json", action="store_true", help="one JSON object per line (arrays as dtype, shape, data; see docs/messages.md), for jq")
    add_bus_args(p)
    p.set_defaults(func=cmd_spy)

    p = sub.add_parser("demo", help="the main job: start the services and hang a held-out mug on the rack with kPAM, with a video under runs/")
    p.add_argument("--seed", type=int, default=None, help="scene seed (default: random, printed)")
    p.add_argument("--endpoint", default="tls/127.0.0.1:7448",
                   help="router endpoint for the demo's own stack (tls/: mutual TLS and the ACL; tcp/: neither)")
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in SERVICE_MAINS:  # a service parses its own flags
        import importlib

        importlib.import_module(SERVICE_MAINS[argv[0]]).main(argv[1:])
        return
    if argv and argv[0] in TOOL_MAINS:
        import importlib

        sys.exit(importlib.import_module(TOOL_MAINS[argv[0]][0]).main(argv[1:]))
    if argv[:1] == ["train"] and argv[1:2] and argv[1] in TRAIN_MAINS:
        import importlib

        sys.exit(importlib.import_module(TRAIN_MAINS[argv[1]]).main(argv[2:]))
    args = build_parser().parse_args(argv)
    sys.exit(args.func(args))


if __name__ == "__main__":
    main()
