"""kPAM solve time (p50, p99) for the three task specs, on procedural keypoints at random poses.

Times the solver alone (initial guess + SLSQP + residuals) and the planner core's whole
``solve_kpam`` (request validation, spec lookup, frame resolution, solve). Keypoints and fixture
frames are the kPAM tests' (``tests/kpam/cases.py``)."""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench.report import percentiles_us, write
from common.messages import KpamRequest
from services.planner.core import PlannerCore
from services.planner.kpam.solver import solve
from common.tasks import load_task
from services.planner.kpam.build import build_terms
from tests.kpam.cases import FRAMES, mug_keypoints_W, shoe_keypoints_W

TASKS = {"mug_on_shelf": mug_keypoints_W, "mug_on_rack": mug_keypoints_W, "shoe_on_rack": shoe_keypoints_W}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--solves", type=int, default=300, help="timed solves per task (one object and pose each)")
    args = parser.parse_args()
    core = PlannerCore()
    rows = ["| task | solver p50 [ms] | solver p99 [ms] | core p50 [ms] | core p99 [ms] | SLSQP iterations (mean) | all constraints met |",
            "|---|---|---|---|---|---|---|"]
    for task, keypoints in TASKS.items():
        spec = load_task(task).kpam
        cases = [keypoints(seed) for seed in range(args.solves)]
        for kp in cases[:20]:  # warm up
            solve(*build_terms(spec, kp, {}, FRAMES))
        solver_s, core_s, iterations, met = [], [], [], 0
        for kp in cases:
            sol = solve(*build_terms(spec, kp, {}, FRAMES), allow_infeasible=True)
            solver_s.append(sol.solve_time_s)
            iterations.append(sol.iterations)
            met += all(sol.satisfied.values())
            t0 = time.perf_counter()
            core.solve_kpam(KpamRequest(task, kp, FRAMES, allow_infeasible=True))
            core_s.append(time.perf_counter() - t0)
        (s50, s99), (c50, c99) = percentiles_us(solver_s), percentiles_us(core_s)
        rows.append(f"| {task} | {s50 / 1e3:.2f} | {s99 / 1e3:.2f} | {c50 / 1e3:.2f} | {c99 / 1e3:.2f} | "
                    f"{np.mean(iterations):.1f} | {met}/{len(cases)} |")
    body = "\n".join(rows) + (f"\n\n{args.solves} solves per task, each a different procedural object (mug seed or shoe seed) at a "
                              "random pose; single-threaded, on a machine shared with other work. Target: solver p50 <= 5 ms.\n")
    write("kpam_solve", "kPAM solve time", body)


if __name__ == "__main__":
    main()
