"""Durable campaign storage in SQLite: every evaluation is written before it counts.

Tables
- campaigns(id, config, created, status, result, owner, heartbeat): the config's TOML text makes a
  campaign rebuildable; result is the final JSON; owner (host:pid) is the process running it and
  heartbeat when it last stored an evaluation, so a campaign whose process was killed reads
  ``interrupted`` (``CampaignRow.state``) instead of ``running``.
- evaluations(campaign, idx, seed, x, y, risk, nan, worker, time, detail, code): one row per evaluation
  index, written at most once (primary key; a duplicate reply is ignored); code is the commit of the checkout
  that evaluated it (a campaign resumed on other code mixes them, and says so). A NaN risk is
  stored as `risk NULL, nan 1` (SQLite has no NaN) and read back as NaN: recorded, never dropped.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPLAYED_DETAILS = ("success", "failure", "reason", "sim_time_s")  # of an evaluation's details, what a rerun must repeat


def replay_differences(risk: float, detail: dict | None, stored_risk: float, stored_detail: dict | None) -> list[str]:
    """What an evaluation rerun from its stored (x, y, seed) gives otherwise than the stored one: "risk" (beyond
    1e-9; NaN equals NaN), then each of REPLAYED_DETAILS that both details hold and that differs."""
    detail, stored_detail = detail or {}, stored_detail or {}
    differs = [] if np.isclose(risk, stored_risk, rtol=0, atol=1e-9, equal_nan=True) else ["risk"]
    return differs + [k for k in REPLAYED_DETAILS if k in detail and k in stored_detail and detail[k] != stored_detail[k]]


SCHEMA = """
CREATE TABLE IF NOT EXISTS campaigns (
    id TEXT PRIMARY KEY, config TEXT NOT NULL, created REAL NOT NULL,
    status TEXT NOT NULL, result TEXT, owner TEXT, heartbeat REAL);
CREATE TABLE IF NOT EXISTS evaluations (
    campaign TEXT NOT NULL, idx INTEGER NOT NULL, seed INTEGER NOT NULL, x BLOB NOT NULL,
    y INTEGER NOT NULL, risk REAL, nan INTEGER NOT NULL, worker TEXT NOT NULL, time REAL NOT NULL, detail TEXT,
    code TEXT, PRIMARY KEY (campaign, idx));
"""


STALE_S = 600.0  # [s] a running campaign that stored nothing for this long, owned on another host, reads stale
HOST = socket.gethostname()


@dataclass(frozen=True)
class CampaignRow:
    id: str
    config: str
    created: float
    status: str
    result: dict | None
    owner: str | None = None  # host:pid of the process that runs it
    heartbeat: float | None = None  # [s] epoch of its last stored evaluation

    @property
    def state(self) -> str:
        """The status, except that a ``running`` campaign whose process is gone reads ``interrupted``."""
        if self.status != "running" or not self.owner:
            return self.status
        host, pid = self.owner.rsplit(":", 1)
        if host == HOST and not _alive(int(pid)):
            return "interrupted"  # its process died: `kpam risk resume ID` continues it
        if host != HOST and time.time() - (self.heartbeat or self.created) > STALE_S:
            return "stale"  # nothing stored for STALE_S by a process on another host
        return "running"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Store:
    """One SQLite file; safe to share between this process's threads (one connection, a lock)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.executescript(SCHEMA)
        for table, column, kind in (("campaigns", "owner", "TEXT"), ("campaigns", "heartbeat", "REAL"),
                                    ("evaluations", "detail", "TEXT"), ("evaluations", "code", "TEXT")):  # a store made before they existed
            if column not in {r[1] for r in self._db.execute(f"PRAGMA table_info({table})")}:
                self._db.execute(f"ALTER TABLE {table} ADD COLUMN {column} {kind}")
        self._lock = threading.Lock()

    def close(self) -> None:
        self._db.close()

    def create_campaign(self, config_text: str) -> str:
        campaign_id = time.strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]
        with self._lock:
            self._db.execute("INSERT INTO campaigns (id, config, created, status) VALUES (?, ?, ?, 'running')",
                             (campaign_id, config_text, time.time()))
        return campaign_id

    def campaign(self, campaign_id: str) -> CampaignRow:
        with self._lock:
            row = self._db.execute("SELECT id, config, created, status, result, owner, heartbeat FROM campaigns WHERE id = ?",
                                   (campaign_id,)).fetchone()
        if row is None:
            raise KeyError(f"no campaign {campaign_id!r} in {self.path}; `kpam risk list` shows the stored ones")
        return CampaignRow(row[0], row[1], row[2], row[3], None if row[4] is None else json.loads(row[4]), row[5], row[6])

    def campaigns(self) -> list[CampaignRow]:
        with self._lock:
            ids = [r[0] for r in self._db.execute("SELECT id FROM campaigns ORDER BY created")]
        return [self.campaign(i) for i in ids]

    def restore_campaign(self, campaign_id: str, config_text: str, created: float) -> None:
        """Add a campaign under its own id (``kpam risk import``), ``interrupted`` until resumed; one already
        stored must have the same config."""
        with self._lock:
            row = self._db.execute("SELECT config FROM campaigns WHERE id = ?", (campaign_id,)).fetchone()
            if row is None:
                self._db.execute("INSERT INTO campaigns (id, config, created, status) VALUES (?, ?, ?, 'interrupted')",
                                 (campaign_id, config_text, created))
        if row is not None and row[0] != config_text:
            raise KeyError(f"campaign {campaign_id!r} is in {self.path} with another config: not merged")

    def claim(self, campaign_id: str) -> None:
        """This process runs the campaign now (a run or a resume)."""
        with self._lock:
            self._db.execute("UPDATE campaigns SET status = 'running', owner = ?, heartbeat = ? WHERE id = ?",
                             (f"{HOST}:{os.getpid()}", time.time(), campaign_id))

    def set_status(self, campaign_id: str, status: str, result: dict | None = None) -> None:
        with self._lock:
            self._db.execute("UPDATE campaigns SET status = ?, result = ? WHERE id = ?",
                             (status, None if result is None else json.dumps(result), campaign_id))

    def insert(self, campaign_id: str, indices: np.ndarray, seeds: np.ndarray, xs: np.ndarray, ys: np.ndarray,
               risks: np.ndarray, worker: str | list[str], details: list[str] | None = None,
               times: np.ndarray | None = None, code: str | list[str | None] | None = None) -> None:
        """Write a batch in one transaction; indices already stored are left as they are. ``details``: per
        evaluation, JSON of what the risk reports beside the number (a rollout's outcome), or none; ``worker``
        and ``code`` (the evaluating checkout's commit, ``code_commit``; none: unknown) one for the batch or one
        per evaluation; ``times`` [s] epoch when each was stored (default now)."""
        now = time.time()
        details = details or [None] * len(indices)
        workers = [worker] * len(indices) if isinstance(worker, str) else worker
        codes = code if isinstance(code, list) else [code or None] * len(indices)
        stamps = np.full(len(indices), now) if times is None else times
        rows = [(campaign_id, int(i), int(s), np.ascontiguousarray(x, dtype=np.float64).tobytes(), int(y),
                 None if np.isnan(r) else float(r), int(np.isnan(r)), w, float(t), d or None, c)
                for i, s, x, y, r, w, t, d, c in zip(indices, seeds, xs, ys, risks, workers, stamps, details, codes)]
        with self._lock:
            self._db.execute("BEGIN")
            self._db.executemany("INSERT OR IGNORE INTO evaluations (campaign, idx, seed, x, y, risk, nan, worker, time, "
                                 "detail, code) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)
            self._db.execute("UPDATE campaigns SET heartbeat = ? WHERE id = ?", (now, campaign_id))
            self._db.execute("COMMIT")

    def risks(self, campaign_id: str, first: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Risks of indices first..first+n-1 (NaN where failed) and a mask of those stored."""
        with self._lock:
            rows = self._db.execute("SELECT idx, risk, nan FROM evaluations WHERE campaign = ? AND idx >= ? AND idx < ?",
                                    (campaign_id, first, first + n)).fetchall()
        risks, stored = np.full(n, np.nan), np.zeros(n, dtype=bool)
        for idx, risk, nan in rows:
            risks[idx - first] = np.nan if nan else risk
            stored[idx - first] = True
        return risks, stored

    def evaluations(self, campaign_id: str) -> dict[str, np.ndarray]:
        """Every stored evaluation of a campaign in index order (for reports and audits)."""
        with self._lock:
            rows = self._db.execute("SELECT idx, seed, x, y, risk, nan, worker, time, detail, code FROM evaluations WHERE campaign = ? "
                                    "ORDER BY idx", (campaign_id,)).fetchall()
        if not rows:
            return {"idx": np.zeros(0, int), "seed": np.zeros(0, int), "x": np.zeros((0, 0)), "y": np.zeros(0, int),
                    "risk": np.zeros(0), "worker": np.zeros(0, str), "time": np.zeros(0), "detail": [], "code": []}
        return {
            "idx": np.array([r[0] for r in rows]),
            "seed": np.array([r[1] for r in rows]),
            "x": np.stack([np.frombuffer(r[2], dtype=np.float64) for r in rows]),
            "y": np.array([r[3] for r in rows]),
            "risk": np.array([np.nan if r[5] else r[4] for r in rows], dtype=float),
            "worker": np.array([r[6] for r in rows]),
            "time": np.array([r[7] for r in rows]),
            "detail": [None if r[8] is None else json.loads(r[8]) for r in rows],  # per evaluation, what the risk reported
            "code": [r[9] for r in rows],  # per evaluation, the commit of the checkout that evaluated it (None: unknown)
        }
