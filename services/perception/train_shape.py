"""`kpam train shape`: train the shape-completion network of one category on `kpam data` folders.

A scene of a folder (its views share a ``scene_seed``) gives one example per epoch: the target's
masked depth from a random subset of its views (MIN_VIEWS to all of them) fused in W, moved into the
keypoint frame of its keypoints (the truth plus KEYPOINT_NOISE per coordinate: at run time they are
detected), voxelised; the target is the instance's true occupancy in that frame (its procedural
mesh). Choices and early stopping on ``--val-data`` (a ``val`` split folder): its scenes' first
EVAL_VIEWS views, keypoints with seeded noise. The weights and metrics (val IoU per epoch, the best
epoch's Chamfer distance [mm]) are written beside each other.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import trimesh
from tqdm import tqdm

from common.camera import depth_points_W
from common.geometry import apply, inv
from services.perception.shape_completion import (
    GRIDS, WEIGHTS_DIR, ShapeNet, chamfer_mm, cloud_to_surface_mm, instance_mesh_K, iou, keypoint_frame, network_input,
    occupancy_mesh, target_occupancy,
)

KEYPOINT_NOISE = 0.005  # [m] per coordinate, added to the true keypoints (the detector's median error is ~6 mm)
MIN_VIEWS = 2  # the fewest views an example fuses
EVAL_VIEWS = 3  # views per held-out scene: as many as an episode's look-around
MAX_VIEW_POINTS = 4000  # per view, subsampled


@dataclass
class Scene:
    """One scene's target: its views' points in W, its true keypoints in W, its instance seed."""

    views_W: list[np.ndarray]
    keypoints_W: dict[str, np.ndarray]
    instance_seed: int


def load_scenes(folders: list[Path], rng: np.random.Generator) -> tuple[str, list[Scene]]:
    """The category and the scenes of ``kpam data`` folders (format 1), views grouped by scene seed."""
    scenes: dict[tuple[str, int], Scene] = {}
    category = None
    for folder in folders:
        meta = json.loads((folder / "meta.json").read_text())
        category = category or meta["category"]
        if meta["category"] != category:
            raise ValueError(f"{folder}: category {meta['category']!r}, not {category!r}")
        names = meta["keypoint_names"]
        for shard in sorted(folder.glob("shard_*.npz")):
            with np.load(shard) as npz:  # each key decompresses its whole array: read each once
                z = {k: npz[k] for k in ("depth", "mask", "K", "X_WC", "scene_seed", "keypoints_W", "instance_seed")}
            for b in range(len(z["depth"])):
                points_W, _ = depth_points_W(np.where(z["mask"][b] > 0, z["depth"][b], 0.0), z["K"][b], z["X_WC"][b])
                if len(points_W) > MAX_VIEW_POINTS:
                    points_W = points_W[rng.choice(len(points_W), MAX_VIEW_POINTS, replace=False)]
                key = (str(folder), int(z["scene_seed"][b]))
                if key not in scenes:
                    scenes[key] = Scene([], dict(zip(names, z["keypoints_W"][b])), int(z["instance_seed"][b]))
                scenes[key].views_W.append(points_W)
    return category, list(scenes.values())


def true_occupancy(category: str, instance_seed: int) -> np.ndarray:
    """The instance's occupancy in its keypoint frame."""
    return target_occupancy(category, instance_mesh_K(category, instance_seed))


def example(category: str, scene: Scene, rng: np.random.Generator | None, n_views: int) -> np.ndarray:
    """The network input of ``n_views`` of the scene's views and noisy keypoints: random views and noise from
    ``rng``, or (None, held out) the first views and noise seeded by the instance."""
    if rng is None:
        views, noise_rng = scene.views_W[:n_views], np.random.default_rng(scene.instance_seed)
    else:
        views, noise_rng = [scene.views_W[i] for i in rng.permutation(len(scene.views_W))[:n_views]], rng
    keypoints = {k: v + noise_rng.normal(0.0, KEYPOINT_NOISE, 3) for k, v in scene.keypoints_W.items()}
    X_WK = keypoint_frame(category, keypoints)
    grid = GRIDS[category]
    return network_input(grid, grid.occupancy(apply(inv(X_WK), np.vstack(views))))


def evaluate(net: ShapeNet, category: str, scenes: list[Scene], targets: dict[int, np.ndarray], chamfer: bool = False) -> dict:
    """Mean IoU of the completed and of the raw partial occupancy, and (with ``chamfer``) the Chamfer distance [mm]
    of the completed mesh and of the raw partial cloud to the true surface, over held-out scenes."""
    grid = GRIDS[category]
    nx, ny, nz = grid.shape
    net.eval()
    ious, raw_ious, chamfers, raw_accuracy, raw_completeness = [], [], [], [], []
    with torch.no_grad():
        for scene in scenes:
            x = example(category, scene, None, EVAL_VIEWS)
            p = torch.sigmoid(net(torch.from_numpy(x)[None, None]))[0, 0].numpy()[:nx, :ny, :nz]
            truth = targets[scene.instance_seed] > 0.5
            ious.append(iou(p > 0.5, truth))
            raw_ious.append(iou(x[:nx, :ny, :nz] > 0.5, truth))
            if chamfer:
                mesh_K = instance_mesh_K(category, scene.instance_seed)
                try:
                    done = occupancy_mesh(grid, p, np.eye(4))
                    chamfers.append(chamfer_mm(trimesh.Trimesh(done.vertices, done.faces), mesh_K))
                except ValueError:  # nothing predicted: no mesh
                    chamfers.append(float("inf"))
                X_KW = inv(keypoint_frame(category, scene.keypoints_W))
                accuracy, completeness = cloud_to_surface_mm(apply(X_KW, np.vstack(scene.views_W[:EVAL_VIEWS])), mesh_K)
                raw_accuracy.append(accuracy)
                raw_completeness.append(completeness)
    out = {"iou": float(np.mean(ious)), "raw_iou": float(np.mean(raw_ious)), "n": len(scenes)}
    if chamfer:
        out.update(chamfer_mm=float(np.mean(chamfers)), chamfer_p90_mm=float(np.quantile(chamfers, 0.9, method="higher")),
                   raw_accuracy_mm=float(np.mean(raw_accuracy)), raw_completeness_mm=float(np.mean(raw_completeness)))
    return out


def train(category: str, scenes: list[Scene], val: list[Scene], epochs: int, batch: int, width: int, lr: float,
          seed: int, out: Path, progress: bool = True) -> dict:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    seeds = {s.instance_seed for s in scenes} | {s.instance_seed for s in val}
    targets = {i: true_occupancy(category, i) for i in tqdm(sorted(seeds), "true occupancy", disable=not progress)}
    grid = GRIDS[category]
    nx, ny, nz = grid.shape
    padded_targets = {i: network_input(grid, t) for i, t in targets.items()}
    valid = torch.from_numpy(network_input(grid, np.ones(grid.shape, np.float32)))  # the loss ignores the padding
    net = ShapeNet(width)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    history, best = [], None
    for epoch in range(1, epochs + 1):
        net.train()
        order = rng.permutation(len(scenes))
        losses, t0 = [], time.time()
        for start in tqdm(range(0, len(order), batch), f"epoch {epoch}", disable=not progress, leave=False):
            chunk = [scenes[i] for i in order[start:start + batch]]
            x = torch.from_numpy(np.stack([example(category, s, rng, int(rng.integers(MIN_VIEWS, len(s.views_W) + 1)))
                                           for s in chunk]))[:, None]
            y = torch.from_numpy(np.stack([padded_targets[s.instance_seed] for s in chunk]))[:, None]
            loss = (torch.nn.functional.binary_cross_entropy_with_logits(net(x), y, reduction="none") * valid).sum() / (valid.sum() * len(chunk))
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        metrics = evaluate(net, category, val, targets)
        history.append({"epoch": epoch, "train_loss": float(np.mean(losses)), "val_iou": metrics["iou"], "epoch_s": time.time() - t0})
        if progress:
            print(f"epoch {epoch}: loss {np.mean(losses):.4f}, val IoU {metrics['iou']:.3f}", file=sys.stderr)
        if best is None or metrics["iou"] > best[0]:
            best = (metrics["iou"], epoch)
            torch.save({"width": width, "model": net.state_dict(), "category": category}, out)
    net.load_state_dict(torch.load(out, weights_only=True)["model"])
    final = evaluate(net, category, val, targets, chamfer=True)
    return {"history": history, "best_epoch": best[1], "val": final}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kpam train shape", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, nargs="+", required=True, help="training folders (`kpam data --split train`)")
    p.add_argument("--val-data", type=Path, required=True, help="held-out folder for choices and early stopping (--split val)")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--width", type=int, default=8, help="channels of the network's first level")
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=None, help="weights (default services/perception/weights/CATEGORY_shape.pt)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    rng = np.random.default_rng(args.seed)
    category, scenes = load_scenes(args.data, rng)
    val_category, val = load_scenes([args.val_data], rng)
    if category not in GRIDS or val_category != category:
        raise SystemExit(f"kpam train shape: no completion grid for {category!r} (known: {sorted(GRIDS)}) or val is {val_category!r}")
    out = args.out or WEIGHTS_DIR / f"{category}_shape.pt"
    t0 = time.time()
    result = train(category, scenes, val, args.epochs, args.batch, args.width, args.lr, args.seed, out, not args.no_progress)
    metrics = {"command": "kpam train shape " + shlex.join(argv if argv is not None else sys.argv[1:]),
               "category": category, "n_train_scenes": len(scenes), "n_val_scenes": len(val), "train_s": time.time() - t0,
               "keypoint_noise_m": KEYPOINT_NOISE, "eval_views": EVAL_VIEWS, **result}
    out.with_suffix(".metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    print(json.dumps(metrics["val"]))
    return 0
