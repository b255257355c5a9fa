"""`kpam up`: every service as its own process, logs under runs/, restarted when it dies, stopped together on Ctrl-C."""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from common import keys
from common.certs import make_certs
from common.bus import Bus, BusConfig, secure_config

STOP_GRACE = 5.0  # [s] between SIGINT and SIGKILL
RESTART_BACKOFF = (0.5, 30.0)  # [s] first and longest wait before restarting a dead process (doubling in between)
STABLE_S = 60.0  # [s] a process up this long restarts after the first wait again
WATCH_PERIOD = 0.2  # [s] between checks for dead processes
MALLOC_ARENA_MAX = "2"  # glibc arenas per service process: with one per thread, the arenas that decoded large payloads
# were kept (the fuzzer's planner grew 258 -> 372 MB over four passes; with 2, 258 / 268 / 268 / 256 MB)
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
class Restarts:
    """One process's restart history under the supervisor."""

    count: int = 0  # restarts since it last ran STABLE_S
    started: float = 0.0  # [s] monotonic
    due: float | None = None  # [s] monotonic time of the scheduled restart


@dataclass
class Supervisor:
    """Starts ``kpam <service>`` processes (and optionally a router), restarts those that die, and stops them all."""

    endpoint: str
    log_dir: Path
    tls_dir: Path | None = None  # certificates: every process authenticates, the router applies the ACL
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    args: dict[str, list[str]] = field(default_factory=dict)
    restarts: dict[str, Restarts] = field(default_factory=dict)
    _watching: threading.Event | None = field(default=None, repr=False)
    _watcher: threading.Thread | None = field(default=None, repr=False)

    def start(self, name: str, args: list[str]) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log = open(self.log_dir / f"{name}.log", "a" if name in self.procs else "w")  # a restart appends
        env = {"MALLOC_ARENA_MAX": MALLOC_ARENA_MAX, **os.environ}  # the user's setting wins
        self.procs[name] = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *args], stdout=log, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, start_new_session=True, preexec_fn=_die_with(os.getpid()), env=env,
        )
        log.close()
        self.args[name] = args
        self.restarts.setdefault(name, Restarts()).started = time.monotonic()

    def restart_dead(self, say: Callable[[str], None]) -> None:
        """Schedule a restart of each process that exited (waiting RESTART_BACKOFF, doubling per restart
        of a process that keeps dying), and start those that are due."""
        now = time.monotonic()
        for name, p in list(self.procs.items()):
            r = self.restarts[name]
            if p.poll() is None:
                continue
            if r.due is None:
                if now - r.started > STABLE_S:
                    r.count = 0
                wait = min(RESTART_BACKOFF[1], RESTART_BACKOFF[0] * 2 ** r.count)
                r.due = now + wait
                say(f"{name} exited with {p.returncode}; restarting in {wait:.1f} s (restart {r.count + 1}; log {self.log_dir / name}.log)")
            elif now >= r.due:
                r.due, r.count = None, r.count + 1
                self.start(name, self.args[name])

    def client_config(self, subject: str = "runner") -> BusConfig:
        """How a client joins this supervisor's bus (as ``subject`` when it is secure)."""
        return BusConfig(connect=(self.endpoint,)) if self.tls_dir is None else secure_config((self.endpoint,), self.tls_dir, subject)

    def start_stack(self, router: bool = True, realtime: bool = False) -> None:
        tls = [] if self.tls_dir is None else ["--tls", str(self.tls_dir)]
        if router:
            self.start("router", ["router", "--listen", self.endpoint, *tls])
        for service in INSTANCES:
            extra = ["--realtime"] if realtime and service == "simulator" else []
            self.start(service, [service, "--connect", self.endpoint, *tls, *extra])

    def wait_ready(self, timeout: float = 60.0, stop: Callable[[], bool] = lambda: False) -> None:
        """Until every service's liveliness token is up (or ``stop()``); a process that dies
        first is an error with its log."""
        wanted = [keys.alive(s, i) for s, i in INSTANCES.items()]
        with Bus(self.client_config()) as bus:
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

    def watch(self, say: Callable[[str], None] = lambda line: print(f"kpam: {line}", file=sys.stderr, flush=True)) -> None:
        """Restart the processes that die (``restart_dead``) from a background thread, until ``stop``."""
        self._watching = threading.Event()

        def loop():
            while not self._watching.wait(WATCH_PERIOD):
                self.restart_dead(say)

        self._watcher = threading.Thread(target=loop, name="supervisor watch", daemon=True)
        self._watcher.start()

    def stop(self) -> None:
        """SIGINT to every service, then to the router; SIGKILL what is left after the grace period."""
        if self._watcher is not None:
            self._watching.set()
            self._watcher.join()
            self._watcher = None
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


def run_up(endpoint: str, log_dir: Path, router: bool, realtime: bool, tls_dir: Path | None = None) -> int:
    if tls_dir is not None and not (tls_dir / "ca.pem").exists():
        make_certs(tls_dir)
        print(f"kpam up: made a CA and certificates in {tls_dir}", flush=True)
    sup = Supervisor(endpoint, log_dir, tls_dir)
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
        access = "insecure (no TLS, no ACL)" if tls_dir is None else f"mutual TLS + ACL; clients: export KPAM_TLS={tls_dir}"
        print(f"kpam up: all services live on {endpoint}, {access}; logs in {log_dir}. Ctrl-C stops them.", flush=True)
        while not stop["flag"]:
            sup.restart_dead(lambda line: print(f"kpam up: {line}", flush=True))
            time.sleep(0.2)
        return 0
    except (RuntimeError, TimeoutError) as exc:
        print(f"kpam up: {exc}", file=sys.stderr)
        return 1
    finally:
        sup.stop()
        print("kpam up: stopped", flush=True)
