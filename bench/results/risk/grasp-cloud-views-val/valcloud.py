"""Val check of the given-keypoints grasp cloud: the true-keypoint pipeline rollout on val instances.

Run from a checkout of the code to check: `PYTHONPATH=<checkout> python valcloud.py N OUT.json` (here at 17f0d79, one
view, and dd9e0a9, three views)."""
import json, sys, numpy as np
from common.objects.splits import split_range
from services.risk.pipeline import PipelineRisk, pose_prior
n = int(sys.argv[1]); out = sys.argv[2]
seeds = np.arange(split_range("val").start, split_range("val").start + 200)
risk = PipelineRisk("mug_on_shelf", seeds)
rng = np.random.default_rng(12345)
xs = pose_prior("mug").sample(rng, n); ys = rng.integers(0, len(seeds), n); ss = rng.integers(0, 2**62, n)
rows = []
for x, y, s in zip(xs, ys, ss):
    r, d = risk.with_details(x[None], np.array([y]), np.array([s]))
    rows.append({"risk": float(r[0]), "reason": d[0]["reason"], "first": d[0]["attempts"][0]["reason"] if d[0]["attempts"] else ""})
    print(len(rows), rows[-1]["risk"] >= 0.04, rows[-1]["first"][:80], flush=True)
json.dump(rows, open(out, "w"))
