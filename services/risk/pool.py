"""Spreading a campaign's evaluations over risk workers.

`BusPool` sends sub-batches to the live workers over Zenoh (liveliness says who is up), one
request in flight per worker, and sends again what a lost worker had: a sub-batch counts only
when its reply has been stored. `LocalPool` evaluates in this process with the same core.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait

import numpy as np

from common import keys
from common.bus import Bus
from common.errors import ErrorCode, KpamError
from common.messages import EvaluateReply, EvaluateRequest
from services.risk.worker import WorkerCore

OnReply = Callable[[EvaluateRequest, EvaluateReply], None]
RETRYABLE = (ErrorCode.TIMEOUT, ErrorCode.BUSY, ErrorCode.INTERNAL)  # the worker died or failed: send elsewhere
MAX_ATTEMPTS = 5  # per sub-batch, before the campaign fails with the last error


def split(req: EvaluateRequest, batch_size: int) -> list[EvaluateRequest]:
    return [EvaluateRequest(req.campaign_id, req.scenario, req.indices[i:i + batch_size], req.seeds[i:i + batch_size],
                            req.xs[i:i + batch_size], req.ys[i:i + batch_size]) for i in range(0, len(req.indices), batch_size)]


class LocalPool:
    """Evaluates in-process, one sub-batch at a time (the same core a worker runs)."""

    def __init__(self, batch_size: int):
        self.core = WorkerCore("in-process")
        self.batch_size = batch_size

    def evaluate(self, req: EvaluateRequest, on_reply: OnReply) -> None:
        for part in split(req, self.batch_size):
            on_reply(part, self.core.evaluate(part))

    def close(self) -> None:
        pass


class BusPool:
    def __init__(self, bus: Bus, batch_size: int, call_timeout: float = 600.0, no_worker_timeout: float = 60.0,
                 only: frozenset[str] | None = None):
        self.bus = bus
        self.only = only  # restrict to these worker names (None: every live worker)
        self.batch_size = batch_size
        self.call_timeout = call_timeout  # [s] for one sub-batch on one worker
        self.no_worker_timeout = no_worker_timeout  # [s] with work queued and nobody to do it
        self._executor = ThreadPoolExecutor(max_workers=64, thread_name_prefix="risk-call")
        self.resent = 0  # sub-batches sent again after a worker was lost

    def live_workers(self) -> list[str]:
        prefix = keys.risk_worker_alive("")
        names = (k[len(prefix):] for k in self.bus.alive(keys.RISK_WORKERS_ALIVE, timeout=0.5))
        return sorted(n for n in names if self.only is None or n in self.only)

    def wait_for(self, n: int, timeout: float) -> list[str]:
        deadline = time.monotonic() + timeout
        while len(live := self.live_workers()) < n:
            if time.monotonic() > deadline:
                raise KpamError(ErrorCode.TIMEOUT, f"{len(live)} risk workers up after {timeout:.0f} s, the campaign wants {n}: "
                                "start them with `kpam risk worker`")
            time.sleep(0.2)
        return live

    def evaluate(self, req: EvaluateRequest, on_reply: OnReply) -> None:
        todo = deque(split(req, self.batch_size))
        attempts: dict[int, int] = {}  # first index of a sub-batch -> failed attempts
        running: dict[Future, tuple[str, EvaluateRequest]] = {}
        idle_since = time.monotonic()
        while todo or running:
            busy = {w for w, _ in running.values()}
            free = [w for w in self.live_workers() if w not in busy] if todo else []
            for worker in free:
                if not todo:
                    break
                part = todo.popleft()
                running[self._executor.submit(self._call, worker, part)] = (worker, part)
            if not running:
                if time.monotonic() - idle_since > self.no_worker_timeout:
                    raise KpamError(ErrorCode.TIMEOUT, f"no risk worker alive for {self.no_worker_timeout:.0f} s with "
                                    f"{len(todo)} batches left: start `kpam risk worker`")
                time.sleep(0.2)
                continue
            idle_since = time.monotonic()
            done, _ = wait(running, timeout=0.5, return_when=FIRST_COMPLETED)
            for future in done:
                worker, part = running.pop(future)
                try:
                    reply = future.result()
                except KpamError as exc:
                    key = int(part.indices[0])
                    attempts[key] = attempts.get(key, 0) + 1
                    if exc.code not in RETRYABLE or attempts[key] >= MAX_ATTEMPTS:
                        raise
                    todo.appendleft(part)  # lost with its worker: send it to another
                    self.resent += 1
                    continue
                on_reply(part, reply)

    def _call(self, worker: str, part: EvaluateRequest) -> EvaluateReply:
        reply = self.bus.call(keys.risk_worker_evaluate(worker), part, EvaluateReply, timeout=self.call_timeout)
        if not np.array_equal(reply.indices, part.indices):
            raise KpamError(ErrorCode.INTERNAL, f"worker {worker} answered for other indices")
        return reply

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
