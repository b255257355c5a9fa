"""Mask IoU of the geometric segmentation (services/perception/segmentation.py) against the truth
masks on held-out (test-split) mug scenes: `python -m bench.segmentation_iou [--n N] [--seed S]`."""

from __future__ import annotations

import argparse
import time

import numpy as np

from bench import report
from services.datagen import views as datagen
from services.perception.segmentation import iou, segment_target


def row(name: str, scores: list[float]) -> str:
    if not scores:
        return f"| {name} | 0 | | | | |\n"
    a = np.array(scores)
    return f"| {name} | {len(a)} | {a.mean():.3f} | {np.median(a):.3f} | {np.percentile(a, 10):.3f} | {(a >= 0.5).mean():.0%} |\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=200, help="test images (default 200)")
    parser.add_argument("--seed", type=int, default=100, help="dataset seed (default 100)")
    args = parser.parse_args(argv)
    groups: dict[str, list[float]] = {"all": [], "upright": [], "lying": [], "with distractor": [], "alone": []}
    seconds = []
    for s in datagen.generate("mug", args.n, "test", args.seed):
        start = time.perf_counter()
        mask = segment_target(s.depth, s.K, s.X_WC).mask
        seconds.append(time.perf_counter() - start)
        score = iou(mask, s.mask)
        for name in ("all", "lying" if s.scene.lying else "upright", "with distractor" if s.scene.distractor else "alone"):
            groups[name].append(score)
    body = (f"Test-split mugs (instance seeds in `SPLITS['test']`), `kpam data` scenes (seed {args.seed}), "
            f"{datagen.DEFAULT_SIZE[0]}x{datagen.DEFAULT_SIZE[1]} wrist-camera views, sensor noise on; the "
            "segmentation sees depth, K and X_WC only.\n\n"
            "| scenes | images | mean IoU | median | p10 | IoU >= 0.5 |\n| --- | --- | --- | --- | --- | --- |\n"
            + "".join(row(name, scores) for name, scores in groups.items())
            + f"\nSegmentation time: p50 {np.median(seconds) * 1e3:.0f} ms per image (2 shared cores).\n")
    report.write("segmentation_iou", "Geometric instance segmentation: mask IoU on held-out mugs", body)


if __name__ == "__main__":
    main()
