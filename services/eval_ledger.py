"""The ledger of test seeds (docs/results.md, "Evaluation protocol"): a `test` number comes from a
seed run for the first time, after every choice was made on `val`.

``bench/results/eval/test_seeds.jsonl`` holds one line per `kpam eval --split test` run: task,
start, seed, commit, date, command. A run claims its seed before its first episode (an aborted run
has used it too); a seed already in the ledger for the task is refused, and so is one of the seeds
run on test before the protocol (``BEFORE_PROTOCOL``, for every task). The trial-level JSON and the
summary of each run are kept beside the ledger, in ``<task>-<start>-seed<S>/``.
"""

from __future__ import annotations

import json
import secrets
import shutil
from datetime import datetime, timezone
from pathlib import Path

from common.provenance import ROOT

REPORTS = ROOT / "bench" / "results" / "eval"
# seeds of `kpam eval --split test` runs of sessions 1-18 (docs/results.md, the README, dev runs), for every
# task (a seed draws the same instances and poses for every task of a category); the demo's random seeds
# were not recorded, which is why a fresh seed is drawn at random
BEFORE_PROTOCOL = frozenset({0, 1, 2, 3, 101, 55117, 20261218})
SEED_SPACE = 2**31  # fresh test seeds are drawn uniformly from [0, SEED_SPACE)


class SeedUsed(Exception):
    """A test run asked for a seed that has been run on test before."""


def ledger_path(reports: Path = REPORTS) -> Path:
    return reports / "test_seeds.jsonl"


def entries(reports: Path = REPORTS) -> list[dict]:
    path = ledger_path(reports)
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def fresh_seed(task: str, reports: Path = REPORTS) -> int:
    """A uniformly random seed not yet run on test for ``task``."""
    while True:
        seed = secrets.randbelow(SEED_SPACE)
        if _previous(task, seed, reports) is None:
            return seed


def claim(task: str, start: str, seed: int, command: str, commit: str, reports: Path = REPORTS) -> Path:
    """Record that ``task`` runs test seed ``seed`` now, at ``commit``; the folder its report goes to. SeedUsed
    if it ran before."""
    before = _previous(task, seed, reports)
    dest = report_dir(task, start, seed, reports)
    if before is None:
        try:
            dest.mkdir(parents=True)  # atomic: of two runs that claim one seed at once, one gets it
        except FileExistsError:
            before = f"its report folder {dest} exists"
    if before is not None:
        raise SeedUsed(f"test seed {seed} of {task} was run before ({before}): a test number needs a seed run for the "
                       "first time (leave --seed out to draw one), or run it with --split val")
    entry = {"task": task, "start": start, "seed": seed, "commit": commit,
             "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "command": command}
    with open(ledger_path(reports), "a") as ledger:
        ledger.write(json.dumps(entry) + "\n")
    return dest


def report_dir(task: str, start: str, seed: int, reports: Path = REPORTS) -> Path:
    return reports / f"{task}-{start}-seed{seed}"


def keep(run_dir: Path, dest: Path) -> None:
    """Copy a run's trial-level JSON and summaries into its report folder ``dest``: what there is (a run
    that broke off keeps the trials it ran)."""
    for name in ("trials.jsonl", "summary.json", "summary.md"):
        if (run_dir / name).exists():
            shutil.copyfile(run_dir / name, dest / name)


def _previous(task: str, seed: int, reports: Path) -> str | None:
    if seed in BEFORE_PROTOCOL:
        return "before the protocol"
    hit = next((e for e in entries(reports) if e["task"] == task and e["seed"] == seed), None)
    return None if hit is None else f"commit {hit['commit']}, {hit['date']}"
