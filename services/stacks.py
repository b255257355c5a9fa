"""The two ways to get a ``Stack``: every core in this process (the composition root, for tests and
benchmarks), or the services as processes under the supervisor. The episode runner takes either."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from common.bus import Bus
from common.local_bus import LocalBus
from services.episodes.client import Stack
from common.certs import make_certs
from services.supervisor import Supervisor


def local_stack() -> tuple[Stack, LocalBus]:
    """Every core in this process, declared on a ``LocalBus`` exactly as the services declare them."""
    from services.controller import service as controller
    from services.perception import service as perception
    from services.perception.core import PerceptionCore
    from services.planner import service as planner
    from services.planner.core import PlannerCore
    from services.simulator import service as simulator
    from services.simulator.core import SimulatorCore

    bus = LocalBus()
    simulator.declare(bus, SimulatorCore(), "sim0")
    planner.declare(bus, PlannerCore(), "planner0")
    controller.declare(bus, "ctrl0", watchdog_s=0.25)
    perception.declare(bus, PerceptionCore(), "perception0")
    return Stack(bus), bus


@contextmanager
def served_stack(endpoint: str, log_dir: Path) -> Iterator[Stack]:
    """A router on ``endpoint`` and every service as its own process (logs in ``log_dir``), a client
    session on it; everything is stopped on exit. A ``tls/`` endpoint is secure: mutual TLS and the
    ACL, with a new CA and certificates in ``log_dir/certs`` (the client is a runner)."""
    secure = endpoint.startswith("tls/")
    sup = Supervisor(endpoint, log_dir, make_certs(log_dir / "certs") if secure else None)
    try:
        sup.start_stack()
        sup.wait_ready()
        sup.watch()  # a service that dies is restarted; the runner retries the trial it broke
        with Bus(sup.client_config()) as bus:
            yield Stack(bus)
    finally:
        sup.stop()


@contextmanager
def stack_session(endpoint: str | None, log_dir: Path) -> Iterator[Stack]:
    """``served_stack(endpoint, log_dir)``, or with ``endpoint`` None the cores in this process."""
    if endpoint is None:
        yield local_stack()[0]
    else:
        with served_stack(endpoint, log_dir) as stack:
            yield stack
