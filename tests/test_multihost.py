"""Multi-host with no code change: the router in one network namespace, the services in another, the
runner on this host, all over mutual TLS (docker/netns.sh makes the namespaces; needs root)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from common import keys
from common.bus import Bus, secure_config
from common.certs import make_certs
from services.episodes.client import Stack
from services.episodes.lift import run_lift_episode

NETNS = Path(__file__).parents[1] / "docker" / "netns.sh"
ROUTER_IP = "10.77.0.1"
SERVICES = ("simulator", "planner", "controller", "perception")
pytestmark = [pytest.mark.e2e, pytest.mark.slow,
              pytest.mark.skipif(os.geteuid() != 0 or shutil.which("ip") is None, reason="network namespaces need root and iproute2")]


@pytest.fixture
def namespaces():
    subprocess.run(["sh", str(NETNS), "down"], check=True)
    made = subprocess.run(["sh", str(NETNS), "up"], capture_output=True, text=True)
    if made.returncode != 0:
        pytest.skip(f"cannot make network namespaces here: {made.stderr.strip()}")
    try:
        yield
    finally:
        subprocess.run(["sh", str(NETNS), "down"], check=True)


def in_namespace(ns: str, args: list[str], log: Path) -> subprocess.Popen:
    with open(log, "w") as out:
        return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "services.cli", *args],
                                stdout=out, stderr=subprocess.STDOUT, cwd=Path(__file__).parents[1])


def test_services_in_another_namespace_run_an_episode_for_a_runner_on_this_host(namespaces, tmp_path):
    certs = make_certs(tmp_path / "certs", hosts=(ROUTER_IP,))
    endpoint = f"tls/{ROUTER_IP}:7447"
    tls = ["--tls", str(certs)]
    procs = [in_namespace("kpam-router", ["router", "--listen", endpoint, *tls], tmp_path / "router.log")]
    procs += [in_namespace("kpam-services", [s, "--connect", endpoint, *tls], tmp_path / f"{s}.log") for s in SERVICES]
    try:
        with Bus(secure_config((endpoint,), certs, "runner")) as bus:
            bus.wait_alive([keys.alive(s, i) for s, i in (("simulator", "sim0"), ("planner", "planner0"),
                                                          ("controller", "ctrl0"), ("perception", "perception0"))], timeout=60)
            result = run_lift_episode(Stack(bus), seed=7, world_id="multihost")
        assert result.success, result.reason
    finally:
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
