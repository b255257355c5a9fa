"""`kpam train keypoints`: train the integral keypoint network of one category on `kpam data` folders.

Each folder holds ``meta.json`` and ``shard_*.npz`` (rgb, depth [m], mask, K, X_WC, keypoints_W,
keypoints_uvz, in_view, instance_seed…; format 1). Each image is cut once around its mask into a
context crop with room for jitter; every epoch draws a jittered crop and colour from it. Several
training folders are read as one set (e.g. the default data and a lying-heavy one). Held-out
images are whole instances (by instance seed) the network never trains on, or another folder.
With ``--own-masks F`` a seeded fraction F of the training images takes its crop and mask channel
from the perception's own geometric segmentation (``segmentation.segment_target``, where it overlaps
the truth by MIN_OWN_IOU) instead of the truth mask: at run time the network sees those masks, which
are closed over the missing-depth ring around the object and have the handle's hole filled.
The weights are written after every epoch, the metrics (3D error per keypoint [cm]) beside them.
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
from tqdm import tqdm

from common.camera import back_project
from services.perception.segmentation import iou, segment_target
from services.perception.keypoint_net import (
    DEPTH_SCALE, CropBox, KeypointDetector, KeypointNet, NetConfig, crop, image_uvz, input_tensor, mask_box, prepare,
    reference_depth,
)

FORMAT_VERSION = 1
WEIGHTS_DIR = Path(__file__).parent / "weights"
CONTEXT_SCALE = 1.3  # context crop side / nominal crop side: room for the jitter
CONTEXT_SIZE = 128  # [px] side of the stored context crops
JITTER_SHIFT = 0.05  # crop centre shift, fraction of the side (uniform ±)
JITTER_SCALE = 0.1  # crop side scale, fraction (uniform ±)
COLOUR_GAIN = 0.2  # per-channel gain (uniform 1 ±)
COLOUR_OFFSET = 20.0  # brightness offset [levels] (uniform ±)
MIN_OWN_IOU = 0.5  # an own segmentation mask overlapping the truth less picked something else: the truth is kept


@dataclass
class TrainSet:
    """Context crops (N, C, C, ...) with their boxes in the image and labels in image pixels."""

    rgb: np.ndarray  # (N, C, C, 3) uint8
    depth: np.ndarray  # (N, C, C) [m], 0 = missing
    mask: np.ndarray  # (N, C, C) uint8
    boxes: list[CropBox]  # context box of each sample in its image
    z_ref: np.ndarray  # (N,) [m]
    uvz: np.ndarray  # (N, k, 3) pixels and camera depth [m]
    in_view: np.ndarray  # (N, k) bool


@dataclass
class HeldOutSet:
    """Inference inputs exactly as the detector builds them, with calibration and ground truth for scoring."""

    x: np.ndarray  # (N, 6, S, S)
    boxes: list[CropBox]
    z_ref: np.ndarray  # (N,) [m]
    K: np.ndarray  # (N, 3, 3)
    X_WC: np.ndarray  # (N, 4, 4)
    p_W: np.ndarray  # (N, k, 3) [m], labels for scoring only
    in_view: np.ndarray  # (N, k) bool


def read_meta(data_dir: Path, category: str) -> dict:
    path = data_dir / "meta.json"
    if not path.exists():
        raise SystemExit(f"{path} not found: generate the data first (kpam data ...) or pass --data DIR")
    meta = json.loads(path.read_text())
    if meta.get("format_version") != FORMAT_VERSION:
        raise SystemExit(f"{path}: format_version {meta.get('format_version')!r}, this trainer reads {FORMAT_VERSION}")
    if meta.get("category") != category:
        raise SystemExit(f"{path}: data of category {meta.get('category')!r}, not {category!r}")
    return meta


def shards(data_dirs: list[Path]) -> list[Path]:
    """Every folder's shards, folder by folder in the order given, each folder's in name order."""
    found = []
    for data_dir in data_dirs:
        folder = sorted(data_dir.glob("shard_*.npz"))
        if not folder:
            raise SystemExit(f"{data_dir}: no shard_*.npz")
        found += folder
    return found


def held_out_instances(data_dirs: list[Path], fraction: float, seed: int) -> set[int]:
    """A seeded ``fraction`` of the folders' instance seeds (at least one, never all)."""
    seeds = np.unique(np.concatenate([np.load(p)["instance_seed"] for p in shards(data_dirs)]))
    if len(seeds) < 2:
        raise SystemExit(f"{', '.join(map(str, data_dirs))}: one instance only, nothing to hold out; pass --val-data DIR")
    n = min(len(seeds) - 1, max(1, round(fraction * len(seeds))))
    return set(np.random.default_rng(seed).choice(seeds, n, replace=False).tolist())


def own_mask(depth: np.ndarray, K: np.ndarray, X_WC: np.ndarray, truth: np.ndarray) -> np.ndarray | None:
    """The perception's own segmentation mask of the image where it overlaps ``truth`` by MIN_OWN_IOU, else None."""
    try:
        mask = segment_target(depth, K, X_WC).mask > 0
    except ValueError:  # no support plane in view
        return None
    return mask.astype(np.uint8) if iou(mask, truth) >= MIN_OWN_IOU else None


def load(data_dirs: list[Path], size: int, held_out: set[int] | None, own_masks: float = 0.0,
         seed: int = 0) -> tuple[TrainSet | None, HeldOutSet | None, int, int]:
    """Training context crops of the folders' instances not in ``held_out`` and held-out inputs of
    those in it (``held_out`` None: every image is held out), None where there are none, the number of
    images skipped for want of a mask, depth in it or a keypoint in view, and the number of training
    images cut around their own segmentation mask (drawn with probability ``own_masks``, seeded by
    ``seed``, the shard's place in ``shards`` and the image; held-out images keep the truth mask)."""
    train, val, skipped, own = [], [], 0, 0
    names = "+".join(d.name for d in data_dirs)
    for s, path in enumerate(tqdm(shards(data_dirs), desc=f"loading {names}", unit="shard")):
        shard = dict(np.load(path))
        for i in range(len(shard["rgb"])):
            rgb, depth, mask = shard["rgb"][i], shard["depth"][i], shard["mask"][i]
            if not mask.any() or reference_depth(depth, mask) is None or not shard["in_view"][i].any():
                skipped += 1
            elif held_out is None or int(shard["instance_seed"][i]) in held_out:
                inst = prepare(rgb, depth, mask, size)
                val.append((inst.x, inst.box, inst.z_ref, shard["K"][i], shard["X_WC"][i], shard["keypoints_W"][i], shard["in_view"][i]))
            else:
                if own_masks > 0.0 and np.random.default_rng([seed, s, i]).random() < own_masks:
                    seen = own_mask(depth, shard["K"][i], shard["X_WC"][i], mask)
                    if seen is not None and reference_depth(depth, seen) is not None:
                        mask, own = seen, own + 1
                ctx = mask_box(mask).grown(CONTEXT_SCALE)
                train.append((crop(rgb, ctx, CONTEXT_SIZE), crop(depth, ctx, CONTEXT_SIZE), crop(mask, ctx, CONTEXT_SIZE), ctx,
                              reference_depth(depth, mask), shard["keypoints_uvz"][i], shard["in_view"][i]))
    return _train_set(train), _held_out_set(val), skipped, own


def _train_set(rows: list) -> TrainSet | None:
    if not rows:
        return None
    rgb, depth, mask, boxes, z_ref, uvz, in_view = zip(*rows)
    return TrainSet(np.stack(rgb), np.stack(depth), np.stack(mask), list(boxes), np.array(z_ref), np.stack(uvz), np.stack(in_view))


def _held_out_set(rows: list) -> HeldOutSet | None:
    if not rows:
        return None
    x, boxes, z_ref, K, X_WC, p_W, in_view = zip(*rows)
    return HeldOutSet(np.stack(x), list(boxes), np.array(z_ref), np.stack(K), np.stack(X_WC), np.stack(p_W), np.stack(in_view))


def training_batch(data: TrainSet, idx: np.ndarray, size: int, rng: np.random.Generator | None
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Inputs (B, 6, S, S), targets: normalised crop coordinates (B, k, 2), relative depth (B, k), in-view (B, k).
    ``rng`` draws crop and colour jitter; None gives the nominal crop."""
    xs, ab, z_rel = [], [], []
    nominal = CropBox(0.0, 0.0, CONTEXT_SIZE).grown(1.0 / CONTEXT_SCALE)  # in context pixels: the inference crop
    for i in idx:
        box = nominal if rng is None else nominal.grown(rng.uniform(1 - JITTER_SCALE, 1 + JITTER_SCALE),
                                                        tuple(rng.uniform(-JITTER_SHIFT, JITTER_SHIFT, 2)))
        rgb = crop(data.rgb[i], box, size)
        if rng is not None:
            rgb = np.clip(rgb * rng.uniform(1 - COLOUR_GAIN, 1 + COLOUR_GAIN, 3) + rng.uniform(-COLOUR_OFFSET, COLOUR_OFFSET), 0, 255).astype(np.uint8)
        xs.append(input_tensor(rgb, crop(data.depth[i], box, size), crop(data.mask[i], box, size), data.z_ref[i]))
        ab.append(data.boxes[i].inner(box, CONTEXT_SIZE).to_crop(data.uvz[i, :, :2]))
        z_rel.append((data.uvz[i, :, 2] - data.z_ref[i]) / DEPTH_SCALE)
    return (torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ab)).float(), torch.from_numpy(np.stack(z_rel)).float(),
            torch.from_numpy(data.in_view[idx]))


def loss_fn(net: KeypointNet, x, ab, z_rel, in_view) -> torch.Tensor:
    """L1 on normalised crop coordinates plus L1 on relative depth [DEPTH_SCALE], over in-view keypoints."""
    ab_hat, z_hat = net.predict(x)
    per_keypoint = (ab_hat - ab).abs().sum(-1) + (z_hat - z_rel).abs()
    return (per_keypoint * in_view).sum() / in_view.sum().clamp(min=1)


@torch.no_grad()
def evaluate(net: KeypointNet, data: HeldOutSet, names: list[str], batch: int = 64) -> dict:
    """Held-out 3D error [cm] per keypoint (in-view keypoints only): mean, median and count."""
    net.eval()
    errors = []
    for start in range(0, len(data.x), batch):
        ab, z_rel = net.predict(torch.from_numpy(data.x[start:start + batch]))
        for j in range(len(ab)):
            i = start + j
            uvz = image_uvz(ab[j].double().numpy(), z_rel[j].double().numpy(), data.boxes[i], data.z_ref[i])
            errors.append(np.linalg.norm(back_project(data.K[i], data.X_WC[i], uvz) - data.p_W[i], axis=1))
    err_cm, seen = 100.0 * np.stack(errors), data.in_view
    per = {name: {"mean_cm": float(err_cm[seen[:, k], k].mean()), "median_cm": float(np.median(err_cm[seen[:, k], k])),
                  "n": int(seen[:, k].sum())} for k, name in enumerate(names) if seen[:, k].any()}
    return {"mean_cm": float(err_cm[seen].mean()), "median_cm": float(np.median(err_cm[seen])), "per_keypoint": per}


def configure_determinism(seed: int) -> None:
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True)


def fit(net: KeypointNet, data: TrainSet, steps_per_epoch: int, epochs: int, batch: int, lr: float, seed: int,
        augment: bool = True, progress: bool = True, on_epoch=None) -> list[float]:
    """Adam with a cosine learning rate; returns the mean training loss per epoch. ``on_epoch(epoch, loss)``
    runs after each epoch (checkpoints, evaluation)."""
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs * steps_per_epoch))
    history = []
    for epoch in range(epochs):
        net.train()
        order = np.concatenate([rng.permutation(len(data.z_ref)) for _ in range(-(-steps_per_epoch * batch // len(data.z_ref)))])
        losses = []
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{epochs}", unit="step", leave=False, disable=not progress)
        for step in bar:
            idx = order[step * batch:(step + 1) * batch]
            loss = loss_fn(net, *training_batch(data, idx, net.config.crop_size, rng if augment else None))
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
        history.append(float(np.mean(losses)))
        if on_epoch:
            on_epoch(epoch, history[-1])
    return history


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="kpam train keypoints", description=__doc__.splitlines()[0])
    parser.add_argument("--category", required=True, help="object category (mug, shoe, ...)")
    parser.add_argument("--data", type=Path, nargs="+", metavar="DIR",
                        help="training folders from `kpam data`, read as one set (default runs/data/<category>-train-seed0, its default)")
    parser.add_argument("--val-data", type=Path, help="held-out folder (default: hold out --val-fraction of the instances of --data)")
    parser.add_argument("--val-fraction", type=float, default=0.1, help="instances held out when there is no --val-data (default 0.1)")
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0, help="seeds the split, the initial weights, the order and the jitter")
    parser.add_argument("--own-masks", type=float, default=0.0, metavar="F",
                        help="fraction of the training images cut around the perception's own segmentation mask "
                             "instead of the truth (default 0; the shipped mug weights use 0.5)")
    parser.add_argument("--out", type=Path, help="weights file (default services/perception/weights/<category>.pt)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not 0.0 <= args.own_masks <= 1.0:  # also refuses NaN
        raise SystemExit(f"--own-masks {args.own_masks}: a fraction in [0, 1]")
    command = "kpam train keypoints " + shlex.join(sys.argv[1:] if argv is None else argv)
    data_dirs = args.data or [Path("runs/data") / f"{args.category}-train-seed0"]
    out = args.out or WEIGHTS_DIR / f"{args.category}.pt"
    names = list(read_meta(data_dirs[0], args.category)["keypoint_names"])
    for data_dir in data_dirs[1:]:
        other = read_meta(data_dir, args.category)["keypoint_names"]
        if other != names:
            raise SystemExit(f"{data_dir}: keypoints {other}, {data_dirs[0]} has {names}")
    configure_determinism(args.seed)
    net = KeypointNet(NetConfig(len(names)))
    size = net.config.crop_size
    if args.val_data:
        read_meta(args.val_data, args.category)
        train, _, skipped, own = load(data_dirs, size, set(), args.own_masks, args.seed)
        _, val, val_skipped, _ = load([args.val_data], size, None)
        skipped += val_skipped
    else:
        train, val, skipped, own = load(data_dirs, size, held_out_instances(data_dirs, args.val_fraction, args.seed),
                                        args.own_masks, args.seed)
    if train is None or val is None:
        raise SystemExit(f"no usable {'training' if train is None else 'held-out'} images: every one lacked a mask, depth in it or a keypoint in view")
    steps_per_epoch = max(1, len(train.z_ref) // args.batch)
    print(f"{len(train.z_ref)} training ({own} cut around their own segmentation mask) and {len(val.x)} held-out images "
          f"({skipped} skipped), "
          f"{sum(p.numel() for p in net.parameters())} parameters, {steps_per_epoch} steps per epoch", flush=True)
    detector = KeypointDetector(args.category, names, net)
    metrics_path = out.with_suffix(".metrics.json")
    report = {"command": command, "data": [str(d) for d in data_dirs],
              "val_data": str(args.val_data) if args.val_data else [str(d) for d in data_dirs],
              "seed": args.seed,
              "n_train": len(train.z_ref), "n_train_own_mask": own, "n_val": len(val.x), "n_skipped": skipped,
              "history": []}
    started = time.perf_counter()

    def on_epoch(epoch: int, loss: float) -> None:
        held_out = evaluate(net, val, names)
        report["history"].append({"epoch": epoch + 1, "train_loss": loss, "val_mean_cm": held_out["mean_cm"]})
        report.update(epochs=epoch + 1, train_s=time.perf_counter() - started, held_out=held_out)
        detector.save(out, epoch=epoch + 1, held_out_mean_cm=held_out["mean_cm"])
        metrics_path.write_text(json.dumps(report, indent=2) + "\n")
        tqdm.write(f"epoch {epoch + 1}: loss {loss:.4f}, held-out {held_out['mean_cm']:.2f} cm mean")

    fit(net, train, steps_per_epoch, args.epochs, args.batch, args.lr, args.seed, on_epoch=on_epoch)
    print(f"weights: {out}\nmetrics: {metrics_path}")
    return 0
