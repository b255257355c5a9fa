"""A risk worker: evaluates batches of a campaign's risks for a named scenario.

`kpam risk worker` puts `WorkerCore.evaluate` on `kpam/risk/worker/{inst}/evaluate`, announced
by liveliness on `kpam/alive/risk-worker/{inst}`; any number of them can run, on any host.

Policy for a risk function that raises: the batch is retried one evaluation at a time, and
each evaluation that still raises gets a NaN risk, a failed evaluation that the campaign
records and counts (see services/risk/evaluation.py). The worker never dies of it.
"""

from __future__ import annotations

import json
import logging
import os
import time

import numpy as np

from common.errors import ErrorCode, KpamError
from common.messages import MAX_DETAIL_TEXT, EvaluateReply, EvaluateRequest
from common.provenance import code_commit
from services.risk.scenarios import Scenario, SeededRisk, make_scenario

log = logging.getLogger(__name__)


def use_one_core() -> None:
    """A worker is one core (adding a core adds a worker): BLAS and OpenMP pools of one thread, and one for Mesa's
    software rasteriser (llvmpipe) where no GL context exists yet; a user's LP_NUM_THREADS wins. On 2 cores
    two `textures/mug` workers make ~100 evaluations/s single-threaded, 48 with the default pools
    (`python -m bench.texture_risk_speed`)."""
    from threadpoolctl import threadpool_limits

    os.environ.setdefault("LP_NUM_THREADS", "1")
    threadpool_limits(1)


class WorkerCore:
    def __init__(self, name: str):
        self.name = name
        self.code = code_commit()  # stored with every evaluation this worker makes
        self._loaded: dict[str, tuple[Scenario, SeededRisk]] = {}

    def loaded(self) -> list[str]:
        """The scenarios whose risk functions are in memory."""
        return sorted(self._loaded)

    def _scenario(self, name: str) -> tuple[Scenario, SeededRisk]:
        if name not in self._loaded:
            try:
                scenario = make_scenario(name)
            except ValueError as exc:
                raise KpamError(ErrorCode.INVALID_FIELD, f"EvaluateRequest.scenario: {exc}") from None
            self._loaded[name] = (scenario, scenario.make_risk())
        return self._loaded[name]

    def evaluate(self, req: EvaluateRequest) -> EvaluateReply:
        scenario, risk = self._scenario(req.scenario)
        dim = 0 if scenario.x_prior is None else scenario.x_prior.dim
        if req.xs.shape[1] != dim:
            raise KpamError(ErrorCode.INVALID_FIELD, f"EvaluateRequest.xs: scenario {req.scenario} has {dim} continuous inputs, got {req.xs.shape[1]}")
        size = None if scenario.y_set is None else scenario.y_set.size
        if size is not None and (req.ys.min(initial=0) < 0 or req.ys.max(initial=0) >= size):
            raise KpamError(ErrorCode.OUT_OF_LIMITS, f"EvaluateRequest.ys: indices must be in [0, {size})")
        t0 = time.perf_counter()
        try:
            risks, details = self._call(risk, req.xs, req.ys, req.seeds)
        except Exception:
            log.exception("risk of %s failed on a batch; retrying one by one", req.scenario)
            ones = [self._one(risk, req.xs[i:i + 1], req.ys[i:i + 1], req.seeds[i:i + 1]) for i in range(len(req.ys))]
            risks, details = np.array([r for r, _ in ones]), [d for _, d in ones]
        return EvaluateReply(self.name, req.indices, risks, time.perf_counter() - t0, details if any(details) else [], self.code)

    @staticmethod
    def _call(risk: SeededRisk, xs, ys, seeds) -> tuple[np.ndarray, list[str]]:
        """The risks, and each evaluation's details as JSON where the risk gives them (``with_details``)."""
        if hasattr(risk, "with_details"):
            out, details = risk.with_details(xs, ys, seeds)
            details = [json.dumps(d, allow_nan=False)[:MAX_DETAIL_TEXT] for d in details]
        else:
            out, details = risk(xs, ys, seeds), [""] * len(ys)
        out = np.asarray(out, dtype=float)
        if out.shape != (len(ys),) or len(details) != len(ys):
            raise ValueError(f"risk returned shape {out.shape} and {len(details)} details for {len(ys)} evaluations")
        return out, details

    def _one(self, risk: SeededRisk, xs, ys, seeds) -> tuple[float, str]:
        try:
            risks, details = self._call(risk, xs, ys, seeds)
            return float(risks[0]), details[0]
        except Exception as exc:
            log.exception("risk evaluation failed: recorded as NaN")
            return float("nan"), json.dumps({"error": f"{type(exc).__name__}: {exc}"[:500]})
