"""Shared fixtures: a real service stack as separate processes on loopback, and a client bus."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from common.bus import Bus, BusConfig, free_loopback_endpoint  # noqa: E402
from services.supervisor import Supervisor  # noqa: E402


@pytest.fixture(scope="session")
def stack_endpoint():
    """Router + every service, each its own process, on a free loopback port."""
    endpoint = free_loopback_endpoint()
    sup = Supervisor(endpoint, Path(tempfile.mkdtemp(prefix="kpam-stack-")))
    sup.start_stack()
    try:
        sup.wait_ready()
        yield endpoint
    finally:
        sup.stop()


@pytest.fixture
def bus(stack_endpoint):
    with Bus(BusConfig(connect=(stack_endpoint,))) as b:
        yield b
