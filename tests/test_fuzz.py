"""The fuzzer's short run: bad messages on every key of a stack of its own; no finding, nobody dies.

The long run (10,000 cases per key) is `python -m bench.fuzz`; its table is in docs/results.md."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest

from bench.fuzz import TARGETS, mutate, run_fuzz, seed_message, start_fuzz_stack
from common.bus import free_loopback_endpoint
from common.errors import KpamError
from common.messages import ServoCommand
from services.supervisor import Supervisor

pytestmark = pytest.mark.e2e
CASES = 200  # per key


def test_mutations_are_seeded_and_mostly_invalid():
    wire = seed_message(ServoCommand, {"sim": "sim0", "world_id": "w"})
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    assert [mutate(rng_a, wire) for _ in range(20)] == [mutate(rng_b, wire) for _ in range(20)]
    rng, invalid = np.random.default_rng(0), 0
    for _ in range(300):
        _kind, payload = mutate(rng, wire)
        try:
            ServoCommand.decode(payload)
        except KpamError:
            invalid += 1
    assert invalid > 200


def test_every_key_survives_the_short_fuzz():
    endpoint = free_loopback_endpoint()
    sup = Supervisor(endpoint, Path(tempfile.mkdtemp(prefix="kpam-fuzz-")))
    try:
        start_fuzz_stack(sup)
        result = run_fuzz(endpoint, sup, CASES, seed=1, show_progress=False)
    finally:
        sup.stop()
    assert result["dead"] == [] and all(result["healthy_after"].values())
    for report in result["reports"]:
        assert report.cases == CASES and report.findings == [], (report.target.key, report.findings[:3])
    assert {r.target.key for r in result["reports"]} == {t.key for t in TARGETS}
