"""`kpam up`: every service as its own process, logs under runs/, stopped together on Ctrl-C."""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from common import keys
from common.bus import Bus, BusConfig

STOP_GRACE = 5.0  # [s] between SIGINT and SIGKILL
PR_SET_PDEATHSIG = 1
INSTANCES = {"simulator": "sim0", "planner": "planner0", "controller": "ctrl0", "perception": "perception0", "risk": "risk0"}


def _die_with(parent_pid: int):
    """Child side (before exec): the kernel sends SIGTERM if the supervisor dies, even by SIGKILL;
    a supervisor that died before this ran is caught by the parent check (no orphans)."""

    def arm() -> None:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent_pid:
            os._exit(1)

    return arm


@dataclass
class Supervisor:
    """Starts ``kpam <service>`` processes (and optionally a router) and stops them all."""

    endpoint: str
    log_dir: Path
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)

    def start(self, name: str, args: list[str]) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_dir / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args], stdout=log, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_die_with(os.getpid()),
        )
        log.close()

    def start_stack(self, router: bool = True, realtime: bool = False) -> None:
        if router:
            self.start("router", ["router", "--listen", self.endpoint])
        for service in INSTANCES:
            extra = ["--realtime"] if realtime and service == "simulator" else []
            self.start(service, [service, "--connect", self.endpoint, *extra])

    def wait_ready(self, timeout: float = 60.0, stop: Callable[[], bool] = lambda: False) -> None:
        """Until every service's liveliness token is up (or ``stop()``); a process that dies
        first is an error with its log."""
        wanted = [keys.alive(s, i) for s, i in INSTANCES.items()]
        with Bus(BusConfig(connect=(self.endpoint,))) as bus:
            deadline = time.monotonic() + timeout
            while set(wanted) - set(bus.alive()) and not stop():
                self.check_alive()
                if time.monotonic() > deadline:
                    raise TimeoutError(f"services not up after {timeout} s: {sorted(set(wanted) - set(bus.alive()))}; logs in {self.log_dir}")
                time.sleep(0.1)

    def check_alive(self) -> None:
        for name, p in self.procs.items():
            if p.poll() is not None:
                tail = (self.log_dir / f"{name}.log").read_text()[-2000:]
                raise RuntimeError(f"{name} exited with {p.returncode}; last log lines:\n{tail}")

    def stop(self) -> None:
        """SIGINT to every service, then to the router; SIGKILL what is left after the grace period."""
        services = [p for n, p in self.procs.items() if n != "router"]
        for group in (services, [p for n, p in self.procs.items() if n == "router"]):
            for p in group:
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
            self._wait(group)

    @staticmethod
    def _wait(procs: list[subprocess.Popen]) -> None:
        deadline = time.monotonic() + STOP_GRACE
        for p in procs:
            try:
                p.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def run_up(endpoint: str, log_dir: Path, router: bool, realtime: bool) -> int:
    sup = Supervisor(endpoint, log_dir)
    stop = {"flag": False}

    def on_signal(*_):
        stop["flag"] = True

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        sup.start_stack(router=router, realtime=realtime)
        sup.wait_ready(stop=lambda: stop["flag"])
        if stop["flag"]:
            return 0
        print(f"kpam up: all services live on {endpoint}; logs in {log_dir}. Ctrl-C stops them.", flush=True)
        while not stop["flag"]:
            sup.check_alive()
            time.sleep(0.2)
        return 0
    except (RuntimeError, TimeoutError) as exc:
        print(f"kpam up: {exc}", file=sys.stderr)
        return 1
    finally:
        sup.stop()
        print("kpam up: stopped", flush=True)
