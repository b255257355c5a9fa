"""The README's main job, `make demo`, runs verbatim: services as processes, a held-out mug hung on
the rack by the kPAM pipeline, the outcome and keypoint errors printed, a video written."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from common.objects.splits import split_of

ROOT = Path(__file__).parents[1]


@pytest.mark.slow
@pytest.mark.e2e
def test_make_demo_hangs_a_held_out_mug_and_writes_a_video():
    before = set((ROOT / "runs").glob("demo-*")) if (ROOT / "runs").exists() else set()
    result = subprocess.run(["make", "demo", "SEED=3"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "SUCCESS" in result.stdout and "keypoint error [cm]: bottom_center" in result.stdout
    (run,) = set((ROOT / "runs").glob("demo-*")) - before
    assert (run / "episode.mp4").stat().st_size > 10_000
    outcome = json.loads((run / "result.json").read_text())
    assert outcome["success"] and outcome["seed"] == 3 and outcome["task"] == "mug_on_rack"
    assert split_of(outcome["instance_seed"]) == "test"
    assert not outcome["failed_checks"] and max(outcome["keypoint_errors"].values()) < 0.03
