"""The compose deployment: valid, secure (TLS and the ACL everywhere, loopback ports), healthy-ordered,
with its store on a volume, scalable risk workers, and an image that caches its dependencies."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest
import yaml
import zenoh

from common.access import ZENOHD_CONFIG, zenohd_config
from common.bus import Bus, free_loopback_endpoint, secure_config
from common.certs import make_certs
from services.cli import SERVICE_MAINS

DOCKER = Path(__file__).parents[1] / "docker"
COMPOSE = DOCKER / "compose.yaml"
SERVICES = yaml.safe_load(COMPOSE.read_text())["services"]


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="needs Debian's docker-compose (make system installs it as root)")
def test_compose_file_validates():
    result = subprocess.run(["docker-compose", "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_every_service_and_a_scalable_risk_worker_join_the_router_over_tls():
    assert set(SERVICES) == {"router", "risk-worker", *SERVICE_MAINS}
    for name in [*SERVICE_MAINS, "risk-worker"]:
        service = SERVICES[name]
        command = " ".join(service.get("entrypoint", []) + service.get("command", []))
        assert "tls/router:7447" in command and "tcp/" not in command, name
        assert service["environment"]["KPAM_TLS"] == "/certs" and "./certs:/certs:ro" in service["volumes"]
        assert service["depends_on"]["router"]["condition"] == "service_healthy"
        assert "kpam health" in " ".join(service["healthcheck"]["test"])
        assert "runs:/opt/kpam/runs" in service["volumes"]
    assert "w-$$HOSTNAME" in " ".join(SERVICES["risk-worker"]["entrypoint"])  # distinct names when scaled


def test_the_router_publishes_only_on_loopback_with_its_acl_mounted():
    router = SERVICES["router"]
    assert all(p.startswith("127.0.0.1:") for p in router["ports"])
    assert "./zenohd.json5:/config/zenohd.json5:ro" in router["volumes"] and router["command"] == ["-c", "/config/zenohd.json5"]
    assert "healthcheck" in router


def test_the_router_config_is_current_and_loads_in_zenoh(tmp_path):
    text = ZENOHD_CONFIG.read_text()
    assert json.loads(text.split("\n", 1)[1]) == json.loads(json.dumps(zenohd_config())), "run `python -m common.access`"
    certs = make_certs(tmp_path / "certs")
    endpoint = free_loopback_endpoint().replace("tcp/", "tls/")
    local = text.split("\n", 1)[1].replace("/certs", str(certs)).replace("tls/0.0.0.0:7447", endpoint)
    config = zenoh.Config.from_json5(local)
    config.insert_json5("plugins", "{}")  # the REST plugin is zenohd's, not the Python library's
    with zenoh.open(config):
        time.sleep(0.2)
        with Bus(secure_config((endpoint,), certs, "runner", client_wait_s=5.0)) as bus:
            assert list(bus.session.info.routers_zid())


def test_the_image_installs_dependencies_before_the_code_and_runs_unprivileged():
    lines = [line for line in (DOCKER / "Dockerfile").read_text().splitlines() if line and not line.startswith("#")]
    first_code = next(i for i, line in enumerate(lines) if line.startswith("COPY common"))
    assert any("pip install" in line for line in lines[:first_code])
    assert any(line.startswith("USER ") and "root" not in line for line in lines)
    ignored = (DOCKER.parent / ".dockerignore").read_text().split()
    assert {".git", ".venv", "runs", "docker/certs"} <= set(ignored)
