"""Keypoint perception on held-out data: 3D keypoint error and latency of the perception core,
with the truth mask (the network alone) and with its own geometric segmentation (the whole
perception pipeline), on a `kpam data --split test` folder; for mugs also split into upright and
lying (axis within 60 degrees of horizontal) views."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.report import write
from common.errors import KpamError
from common.messages import DetectRequest
from services.perception.core import WEIGHTS_DIR, PerceptionCore


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--data", type=Path, default=Path("runs/data/mug-test-seed1"), help="a held-out dataset folder")
    parser.add_argument("--n", type=int, default=300, help="images to evaluate")
    parser.add_argument("--weights", type=Path, default=WEIGHTS_DIR, help=f"weights folder (default {WEIGHTS_DIR})")
    args = parser.parse_args()
    meta = json.loads((args.data / "meta.json").read_text())
    names, category = meta["keypoint_names"], meta["category"]
    core = PerceptionCore(args.weights)
    errors = {"truth mask": [], "own segmentation": []}
    lying = {"truth mask": [], "own segmentation": []}
    latency = {"truth mask": [], "own segmentation": []}
    failed = {"truth mask": 0, "own segmentation": 0}
    done = 0
    for shard in sorted(args.data.glob("shard_*.npz")):
        d = np.load(shard)
        for i in tqdm(range(len(d["rgb"])), desc=shard.name, leave=False):
            if done >= args.n:
                break
            for mode, mask in (("truth mask", d["mask"][i]), ("own segmentation", None)):
                try:
                    reply = core.detect(DetectRequest(category, d["rgb"][i], d["depth"][i], d["K"][i], d["X_WC"][i], mask))
                except KpamError:
                    failed[mode] += 1
                    continue
                p_W = np.stack([reply.keypoints_W[n] for n in names])
                errors[mode].append(np.linalg.norm(p_W - d["keypoints_W"][i], axis=1))
                lying[mode].append(_lying(names, d["keypoints_W"][i]))
                latency[mode].append(reply.latency_s)
            done += 1
    rows = ["| mask | images | failed | mean error [cm] | median [cm] | " + " | ".join(f"{n} mean [cm]" for n in names)
            + " | latency p50 [ms] |", "|---" * (6 + len(names)) + "|"]
    for mode, errs in errors.items():
        e, lie, lat = np.array(errs) * 100, np.array(lying[mode]), np.array(latency[mode])
        for label, rows_of in (("", np.ones(len(e), bool)), (", upright", ~lie), (", lying", lie)):
            if label and (category != "mug" or not rows_of.any()):
                continue
            es = e[rows_of]
            rows.append(f"| {mode}{label} | {len(es)} | {failed[mode] if not label else ''} | {es.mean():.2f} | "
                        f"{np.median(es):.2f} | " + " | ".join(f"{v:.2f}" for v in es.mean(axis=0))
                        + f" | {np.median(lat[rows_of]) * 1e3:.1f} |")
    body = ("\n".join(rows) + f"\n\nWeights: `{args.weights / (category + '.pt')}`; data: `{args.data}` "
            f"({meta['width']}x{meta['height']}, noise on). Latency is the perception core's (crop, network, integral, "
            "back-projection; plus segmentation when it has no mask), in this process on the 2-core CPU.\n")
    write("perception_eval", f"Keypoint perception on held-out {category}s", body)


def _lying(names: list[str], keypoints_W: np.ndarray) -> bool:
    """A mug view whose axis (bottom_center -> top_center) is within 60 degrees of horizontal."""
    if "top_center" not in names or "bottom_center" not in names:
        return False
    axis = keypoints_W[names.index("top_center")] - keypoints_W[names.index("bottom_center")]
    return bool(abs(axis[2]) < 0.5 * np.linalg.norm(axis))


if __name__ == "__main__":
    main()
