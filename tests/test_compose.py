"""The compose file is valid, and it runs every service of the stack against one router."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from services.cli import SERVICE_MAINS

COMPOSE = Path(__file__).parents[1] / "docker" / "compose.yaml"


@pytest.mark.skipif(shutil.which("docker-compose") is None, reason="needs Debian's docker-compose (make system installs it as root)")
def test_compose_file_validates():
    result = subprocess.run(["docker-compose", "-f", str(COMPOSE), "config", "-q"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr


def test_compose_runs_every_service_connected_to_the_router():
    services = yaml.safe_load(COMPOSE.read_text())["services"]
    assert set(services) == {"router", *SERVICE_MAINS}
    assert {"7447:7447", "8000:8000"} <= set(services["router"]["ports"])
    assert "--rest-http-port" in services["router"]["command"]
    for name in SERVICE_MAINS:
        assert services[name]["command"][:1] == [name] and "tcp/router:7447" in services[name]["command"]
