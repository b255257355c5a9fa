"""Shared by every benchmark: the machine, the command and the date, written atop a results file."""

from __future__ import annotations

import shlex
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from common.provenance import machine

RESULTS = Path(__file__).parent / "results"


def header(title: str) -> str:
    command = " ".join(shlex.quote(arg) for arg in [Path(sys.executable).name, *sys.argv])
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return f"# {title}\n\n- Machine: {machine()}\n- Command: `{command}`\n- Date: {stamp}\n\n"


def write(name: str, title: str, body: str) -> Path:
    """Write bench/results/<name>.md and echo it."""
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.md"
    path.write_text(header(title) + body)
    print(path.read_text())
    return path


def percentiles_us(samples_s: list[float]) -> tuple[float, float]:
    """p50 and p99 in microseconds."""
    p50, p99 = np.percentile(np.array(samples_s) * 1e6, [50, 99])
    return float(p50), float(p99)
