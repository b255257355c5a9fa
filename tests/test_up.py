"""`kpam up` starts every service as its own process; Ctrl-C stops them all, leaving no process behind."""

from __future__ import annotations

import queue
import signal
import subprocess
import sys
import threading
import time

import psutil
import pytest

from common import keys
from common.bus import Bus, free_loopback_endpoint as free_endpoint, secure_config
from common.errors import KpamError
from common.messages import HealthReply, HealthRequest

pytestmark = pytest.mark.e2e
READY = "all services live"


def start_up(cwd):
    up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--endpoint", free_endpoint().replace("tcp/", "tls/")],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=cwd)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in up.stdout], daemon=True).start()
    seen, deadline = [], time.monotonic() + 90
    while time.monotonic() < deadline:
        try:
            seen.append(lines.get(timeout=1.0))
        except queue.Empty:
            continue
        if READY in seen[-1]:
            return up
    up.kill()
    raise AssertionError(f"kpam up did not come up in 90 s:\n{''.join(seen)}")


def test_kpam_up_then_ctrl_c_leaves_no_process(tmp_path):
    up = start_up(tmp_path)
    children = psutil.Process(up.pid).children(recursive=True)
    assert len(children) >= 6  # router + five services
    up.send_signal(signal.SIGINT)
    assert up.wait(timeout=30) == 0
    gone, alive = psutil.wait_procs(children, timeout=10)
    assert alive == [], f"left behind: {[p.pid for p in alive]}"
    assert (tmp_path / "runs").is_dir() and any((tmp_path / "runs").glob("up-*/simulator.log"))


def test_a_killed_supervisor_takes_its_services_with_it(tmp_path):
    up = start_up(tmp_path)
    children = psutil.Process(up.pid).children(recursive=True)
    assert len(children) >= 6
    up.kill()  # SIGKILL: no chance to clean up; PR_SET_PDEATHSIG must
    up.wait()
    gone, alive = psutil.wait_procs(children, timeout=30)
    assert alive == [], f"left behind: {[(p.pid, p.cmdline()) for p in alive]}"


def test_a_service_killed_under_kpam_up_is_restarted_and_answers_again(tmp_path):
    up = start_up(tmp_path)
    try:
        planner = next(p for p in psutil.Process(up.pid).children() if "planner" in p.cmdline())
        endpoint = up.args[up.args.index("--endpoint") + 1]
        planner.kill()
        with Bus(secure_config((endpoint,), tmp_path / "runs" / "certs")) as bus:
            deadline = time.monotonic() + 60
            while True:
                try:
                    reply = bus.call(keys.health("planner", "planner0"), HealthRequest(), HealthReply, timeout=2.0)
                    break
                except KpamError:
                    assert time.monotonic() < deadline, "the planner did not come back in 60 s"
                    time.sleep(0.5)
        assert reply.uptime_s < 60
        replacement = next(p for p in psutil.Process(up.pid).children() if "planner" in p.cmdline())
        assert replacement.pid != planner.pid and up.poll() is None  # the rest of the stack stayed up
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(timeout=30)
    assert (next(tmp_path.glob("runs/up-*")) / "planner.log").read_text().count(" up: ") == 2  # one log across restarts
