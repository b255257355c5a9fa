"""Render-and-detect throughput of the `textures/mug` risk (thesis 8.1.2): two risk workers over the bus (the way
campaigns run), one in the benchmark's process, and each stage of one evaluation on its own.
Target: >= 100 evaluations per second on 2 cores (moonshot 200).

    python -m bench.texture_risk_speed
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench.report import write
from bench.risk_common import rate, spawn_risk_workers
from common.bus import Bus, BusConfig
from common.messages import EvaluateRequest
from services.risk.pool import BusPool, LocalPool
from services.risk.scenarios import make_scenario
from services.risk.worker import use_one_core

SCENARIO = "textures/mug"
TARGET = 100.0  # [evaluations/s] on 2 cores


def batch(n: int, seed: int) -> EvaluateRequest:
    scenario = make_scenario(SCENARIO)
    rng = np.random.default_rng(seed)
    xs, ys = scenario.x_prior.sample(rng, n), scenario.y_set.sample(rng, n)
    return EvaluateRequest("bench", SCENARIO, np.arange(n), rng.integers(0, 2**62, n), xs, ys)


def stage_ms(req: EvaluateRequest) -> dict[str, float]:
    """[ms] per evaluation of each stage of the risk, run alone over the batch, in this process."""
    from services.perception.segmentation import segment_target
    from services.risk.textures.scenario import NET_CHUNK, TextureRisk, view_of
    from services.simulator.sensor_noise import SensorNoise

    risk, n, out = TextureRisk(), len(req.indices), {}

    def timed(name, fn, items):
        started = time.perf_counter()
        result = [fn(item) for item in items]
        out[name] = (time.perf_counter() - started) / n * 1e3
        return result

    views = timed("pose the scene (x -> view)", lambda x: view_of(x, risk.renderer), req.xs)
    frames = timed("render RGB + depth (texture switched)", lambda vy: risk.renderer.render(vy[0], risk.textures[vy[1]]),
                   list(zip(views, req.ys)))
    noisy = timed("sensor noise", lambda fs: SensorNoise().apply(fs[0].rgb, fs[0].depth, fs[0].K, np.random.default_rng(int(fs[1]))),
                  list(zip(frames, req.seeds)))
    masks = timed("segmentation", lambda fi: segment_target(fi[1][1], fi[0].K, fi[0].X_WC).mask, list(zip(frames, noisy)))
    started = time.perf_counter()
    risk.detector.detect_many([(rgb, depth, m, f.K, f.X_WC) for f, (rgb, depth), m in zip(frames, noisy, masks)], chunk=NET_CHUNK)
    out["keypoint network (crops, batched)"] = (time.perf_counter() - started) / n * 1e3
    risk.renderer.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--evaluations", type=int, default=1000, help="evaluations per measurement")
    parser.add_argument("--batch-size", type=int, default=25, help="evaluations per request to a worker")
    parser.add_argument("--repeats", type=int, default=3, help="measurements per case (alternated)")
    args = parser.parse_args()
    sup = spawn_risk_workers(2)
    rates: dict[str, list[float]] = {"2 workers over the bus": [], "1 in-process": []}
    try:
        with Bus(BusConfig(connect=(sup.endpoint,))) as bus:
            pool = BusPool(bus, args.batch_size)
            pool.wait_for(2, timeout=60)
            rate(pool, batch(100, 99))  # warm up: the workers load the scenario
            for r in range(args.repeats):
                rates["2 workers over the bus"].append(rate(pool, batch(args.evaluations, r)))
            pool.close()
    finally:
        sup.stop()
    use_one_core()  # as a worker is: the 1-process case and the stages run alone on an otherwise idle machine
    local = LocalPool(args.batch_size)
    rate(local, batch(50, 99))
    for r in range(args.repeats):
        rates["1 in-process"].append(rate(local, batch(args.evaluations // 2, r)))
    stages = stage_ms(batch(300, 7))
    med = {k: float(np.median(v)) for k, v in rates.items()}
    two = med["2 workers over the bus"]
    body = ("| case | evaluations/s (median of %d) |\n|---|---|\n" % args.repeats
            + "".join(f"| {k} | {v:.1f} |\n" for k, v in med.items())
            + f"\n- **2 workers over the bus: {two:.1f} evaluations/s** (target ≥ {TARGET:.0f}: "
            f"{'met' if two >= TARGET else 'not met'}); 2 workers / 1 process: {two / med['1 in-process']:.2f}\n\n"
            "Stages of one evaluation, each run alone over 300 evaluations in one single-threaded process:\n\n"
            "| stage | ms per evaluation |\n|---|---|\n"
            + "".join(f"| {k} | {v:.2f} |\n" for k, v in stages.items())
            + f"| sum | {sum(stages.values()):.2f} |\n\n"
            f"{args.evaluations} evaluations of `{SCENARIO}` per measurement (x and y from the prior), {args.batch_size} "
            "per request; workers are separate processes (`kpam risk worker`, one core each) on loopback through a router, "
            "sharing the machine's 2 cores with the dispatching process. Render at the keypoint network's training "
            "resolution (160x120); the network sees a 96x96 crop.\n")
    write("texture_risk_speed", "Texture-switching perception risk: render-and-detect throughput", body)


if __name__ == "__main__":
    main()
