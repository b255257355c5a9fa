"""Where a result came from: the code's commit and the machine, stored with every reported number."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def code_commit() -> str:
    """The checkout's commit (short), ``+dirty`` when tracked files other than results (``bench/results/``,
    ``docs/results.md``) differ from it; ``unknown`` outside git."""
    try:
        head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":(exclude)bench/results", ":(exclude)docs/results.md"],
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")


def run_commit(started: str) -> str:
    """A run's code: ``started`` (``code_commit()`` when it began: the code it imported), and the checkout at its
    end where that differs (a commit made while it ran)."""
    now = code_commit()
    return started if now == started else f"{started} (checkout at the end: {now})"


def machine() -> str:
    """The CPU model, core count and the Python and numpy versions."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as info:
            cpu = next(line.split(":", 1)[1].strip() for line in info if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"
