"""What every service process shares: join the bus, announce liveliness, answer health, stop cleanly."""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from collections.abc import Callable

from common import keys
from common.bus import DEFAULT_ROUTER, DEFAULT_SECURE_ROUTER, Bus, BusConfig, Shutdown, secure_config
from common.messages import HealthReply, HealthRequest

VERSION = "0.1.0"
STOP_TIMEOUT = 10.0  # [s] from a stop signal to a hard exit
HEALTH_POLL = 0.5  # [s] how often a service without a tick checks its serving threads
EXIT_CANNOT_SERVE = 70  # exit status of a service whose serving threads stopped (EX_SOFTWARE): restart it


def add_bus_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_ROUTER})")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on (repeatable; default tcp/127.0.0.1:0)")
    parser.add_argument("--mode", choices=("peer", "client"), default="peer", help="Zenoh session mode (with --tls always client)")
    parser.add_argument("--tls", metavar="DIR", default=os.environ.get("KPAM_TLS") or None,
                        help=f"certificates from `kpam certs DIR`: mutual TLS to the router (default $KPAM_TLS; then the "
                             f"router defaults to {DEFAULT_SECURE_ROUTER})")


def bus_config(args: argparse.Namespace, subject: str = "runner") -> BusConfig:
    """The session the command line asks for; with ``--tls``, a client of the router as ``subject``."""
    if args.tls:
        return secure_config(tuple(args.connect or [DEFAULT_SECURE_ROUTER]), args.tls, subject)
    default = BusConfig()
    return BusConfig(
        mode=args.mode,
        connect=tuple(args.connect or default.connect),
        listen=tuple(args.listen or default.listen),
    )


def run_service(service: str, instance: str, config: BusConfig, declare: Callable[[Bus], Callable[[], dict[str, str]]],
                tick: Callable[[Bus], None] | None = None, tick_period: float = 0.02) -> None:
    """Run one service until SIGINT/SIGTERM.

    ``declare(bus)`` declares the service's keys and returns a function giving its health
    detail. ``tick(bus)`` (optional) runs every ``tick_period`` seconds on the main thread.
    Health is served like every other key and fails while any key's serving thread has stopped;
    the process then exits with EXIT_CANNOT_SERVE, for its supervisor to restart it.
    """
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {service}/{instance} %(levelname)s %(message)s")
    log = logging.getLogger(service)
    shutdown = Shutdown().install()
    started = time.monotonic()
    with Bus(config) as bus:
        detail = declare(bus)

        def health(_req, _key) -> HealthReply:
            bus.check_serving()
            return HealthReply(service, instance, VERSION, time.monotonic() - started, detail())

        bus.serve(keys.health(service, instance), HealthRequest, health, json_if_empty=True)  # `curl` through REST
        bus.announce(keys.alive(service, instance))
        log.info("up: %s", ", ".join(config.connect))
        while not shutdown.wait(tick_period if tick else HEALTH_POLL) and not bus.failed:
            if tick:
                try:
                    tick(bus)
                except Exception:  # a failing tick is logged; the service goes on answering
                    log.exception("periodic tick failed")
        failed = bus.failed
        log.info("stopping" if not failed else f"cannot serve ({failed}): exiting")
        _exit_if_stuck(log)
    if failed:
        raise SystemExit(EXIT_CANNOT_SERVE)


def _exit_if_stuck(log: logging.Logger) -> None:
    """Leave no orphan: if closing the session takes longer than STOP_TIMEOUT, exit hard."""

    def force():
        log.error("closing took over %.0f s: exiting hard", STOP_TIMEOUT)
        os._exit(1)

    timer = threading.Timer(STOP_TIMEOUT, force)
    timer.daemon = True
    timer.start()

