"""Shape completion on held-out instances from the views an episode takes (kPAM-SC, thesis 4.2): per scene,
an episode's first look (overview, settle, three aimed views, fused keypoints: ``perceive_scene``) on the
in-process stack, then the perception's completion of that cloud; scored against the instance's true
mesh at its true pose: the symmetric Chamfer distance [mm] of the completed mesh, and the volume IoU in
the detected keypoint frame; beside them, the raw cloud's accuracy (cloud to surface) and completeness
(surface to cloud) [mm] and IoU; over the looks whose keypoints are within the perception tolerance (4 cm:
completion is in their frame) and over all. Writes a trial-level JSONL, a PNG and bench/results/shape_completion.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from bench.report import RESULTS, write
from common.geometry import apply, inv
from common.messages import CompleteRequest
from common.provenance import code_commit
from common.scenes import draw_scene_sample
from services.episodes.pick_place import perceive_scene
from services.episodes.toolkit import EpisodeFailed
from services.risk.perception_errors import PERCEPTION_TOL
from services.perception.shape_completion import (
    GRIDS, chamfer_mm, cloud_to_surface_mm, instance_mesh_O, iou, keypoint_frame, target_occupancy,
)
from services.stacks import local_stack

TASK = {"mug": "mug_on_shelf", "shoe": "shoe_on_rack"}  # the episode whose first look is taken
LIES = {"mug"}  # categories whose odd seeds start lying (shoes always stand)
WORLD_ID = "shape"


def trial(stack, category: str, split: str, seed: int) -> dict:
    scene = draw_scene_sample(category, split, seed, lying=category in LIES and bool(seed % 2))
    row = {"seed": seed, "instance_seed": scene.instance_seed, "lying": scene.lying}
    try:
        look = perceive_scene(stack, TASK[category], scene, seed, WORLD_ID)
    except EpisodeFailed as exc:
        return {**row, "looked": False, "reason": exc.reason[:200]}
    model = stack.complete(CompleteRequest(category, "target", look.points_W, look.keypoints_W))
    truth = stack.truth(WORLD_ID).objects[category]
    mesh_W = instance_mesh_O(category, scene.instance_seed).apply_transform(truth.X_WO)
    completed = trimesh.Trimesh(model.mesh_W.vertices, model.mesh_W.faces)
    X_KW = inv(keypoint_frame(category, look.keypoints_W))
    grid = GRIDS[category]
    true_occ = target_occupancy(category, mesh_W.copy().apply_transform(X_KW)) > 0.5
    completed_occ = target_occupancy(category, completed.copy().apply_transform(X_KW)) > 0.5
    partial_K = apply(X_KW, look.points_W)
    accuracy, completeness = cloud_to_surface_mm(look.points_W, mesh_W)
    return {**row, "looked": True, "chamfer_mm": chamfer_mm(completed, mesh_W), "iou": iou(completed_occ, true_occ),
            "raw_iou": iou(grid.occupancy(partial_K) > 0.5, true_occ),
            "raw_accuracy_mm": accuracy, "raw_completeness_mm": completeness,
            "watertight": bool(completed.is_watertight), "faces": len(completed.faces),
            "keypoint_error_cm": 100 * max(float(np.linalg.norm(v)) for v in look.offsets_W.values()),
            "latency_s": model.latency_s}


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 3.5))
    ax[0].hist([r["chamfer_mm"] for r in rows], 20, color="tab:blue")
    ax[0].axvline(5.0, color="k", ls="--", label="target 5 mm")
    ax[0].set(xlabel="Chamfer distance of the completed mesh [mm]", ylabel="scenes")
    ax[0].legend()
    ax[1].scatter([r["raw_iou"] for r in rows], [r["iou"] for r in rows], s=10)
    ax[1].plot([0, 1], [0, 1], "k:", lw=1)
    ax[1].set(xlabel="IoU of the raw cloud's voxels", ylabel="IoU of the completion", xlim=(0, 1), ylim=(0, 1))
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--category", default="mug", choices=sorted(TASK))
    parser.add_argument("--split", default="val", choices=("val", "test"), help="val for choices; test once, on fresh seeds")
    parser.add_argument("--n", type=int, default=50, help="scenes (a mug's odd seeds start lying)")
    parser.add_argument("--seed", type=int, default=0, help="scene i is seed + i")
    args = parser.parse_args()
    stack, _ = local_stack()
    rows = [trial(stack, args.category, args.split, args.seed + i) for i in tqdm(range(args.n), "scenes")]
    out = RESULTS / "shape" / f"{args.category}-{args.split}-seed{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    done = [r for r in rows if r["looked"]]
    plot([r for r in done if r["keypoint_error_cm"] < 100 * PERCEPTION_TOL], out / "shape_completion.png")

    good = [r for r in done if r["keypoint_error_cm"] < 100 * PERCEPTION_TOL]

    def stat(key: str, rows: list[dict]) -> str:
        v = np.array([r[key] for r in rows])
        return f"{v.mean():.2f} (median {np.median(v):.2f}, p90 {np.quantile(v, 0.9):.2f})"

    table = ["| looks | n | Chamfer of the completed mesh [mm] | raw cloud: accuracy / completeness [mm] | volume IoU: completed / raw |",
             "|---|---|---|---|---|"]
    for label, rows_of in ((f"keypoints within {100 * PERCEPTION_TOL:.0f} cm", good), ("all", done)):
        table.append(f"| {label} | {len(rows_of)} | {stat('chamfer_mm', rows_of)} | {stat('raw_accuracy_mm', rows_of)} / "
                     f"{stat('raw_completeness_mm', rows_of)} | {stat('iou', rows_of)} / {stat('raw_iou', rows_of)} |")
    starts = "odd seeds start lying" if args.category in LIES else "standing"
    body = (f"{args.category}, `{args.split}` split, {args.n} scenes from seed {args.seed} ({starts}); "
            f"{len(done)} looked, {args.n - len(done)} looks failed; commit {code_commit()}.\n\n" + "\n".join(table) + "\n\n"
            f"IoU is of both meshes voxelised alike (shell and fill, the category's voxels, in the detected keypoint frame). Watertight meshes "
            f"{sum(r['watertight'] for r in done)}/{len(done)}, faces {stat('faces', done)}, completion latency [s] "
            f"{stat('latency_s', done)}; worst keypoint error of the look [cm] {stat('keypoint_error_cm', done)}.\n"
            f"Trials: `{out / 'trials.jsonl'}`; plot: `{out / 'shape_completion.png'}`.\n")
    write(f"shape_completion-{args.category}-{args.split}", f"Shape completion from an episode's views ({args.category})", body)


if __name__ == "__main__":
    main()
