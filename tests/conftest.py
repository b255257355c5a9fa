"""Shared fixtures: a real service stack as separate processes on loopback, and a client bus."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from common.bus import Bus, BusConfig, free_loopback_endpoint  # noqa: E402
from services.supervisor import Supervisor  # noqa: E402


def _torch_threads_restored():
    """Torch's intra-op thread count as it was, once the test (or module) is done. A network's float sums, and so an
    episode's outcome, depend on it, and some code sets it process-wide (a risk worker runs torch on one thread)."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


torch_threads_per_test = pytest.fixture(autouse=True)(_torch_threads_restored)
torch_threads_per_module = pytest.fixture(scope="module", autouse=True)(_torch_threads_restored)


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
