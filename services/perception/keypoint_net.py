"""The integral keypoint network (thesis 3.3.2; Sun et al., "Integral Human Pose Regression", as in mankey).

An RGB-D crop of one instance goes in; per keypoint the network gives a heatmap (spatial softmax)
and a depth map. The integral is the expected crop position under the heatmap and the
heatmap-weighted depth. Crop positions map back to image pixels, and (u, v, z) with K and X_WC
to the world.

Coordinates: image pixels (u, v) have pixel centres at integers, as the projection with K gives
them. A crop is a square ``CropBox`` of the image (``x0``, ``y0`` its top-left corner at pixel
edges, ``side`` its width [px]); a normalised crop coordinate a = (u + 0.5 - x0) / side is 0 at
the crop's left edge and 1 at its right edge, whatever the crop's resolution.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from common.camera import back_project

CROP_SIZE = 96  # [px] side of the network input
CROP_MARGIN = 0.15  # extra side on each side of the mask's bounding box, as a fraction of its larger side
DEPTH_SCALE = 0.1  # [m] per unit of relative depth (input channel and depth output)
RGB_MEAN = np.array([0.485, 0.456, 0.406], np.float32)  # ImageNet statistics, the usual normalisation
RGB_STD = np.array([0.229, 0.224, 0.225], np.float32)
N_INPUT_CHANNELS = 6  # RGB, relative depth, depth valid, instance mask


@dataclass(frozen=True)
class CropBox:
    """A square image region: top-left corner at pixel edges and side, all in image pixels."""

    x0: float
    y0: float
    side: float

    def to_crop(self, uv: np.ndarray) -> np.ndarray:
        """Image pixels (..., 2) -> normalised crop coordinates (..., 2)."""
        return (uv + 0.5 - np.array([self.x0, self.y0])) / self.side

    def to_image(self, ab: np.ndarray) -> np.ndarray:
        """Normalised crop coordinates (..., 2) -> image pixels (..., 2)."""
        return np.array([self.x0, self.y0]) + ab * self.side - 0.5

    def grown(self, factor: float, shift: tuple[float, float] = (0.0, 0.0)) -> CropBox:
        """The box scaled by ``factor`` about its centre, the centre moved by ``shift`` (fractions of this side)."""
        side = self.side * factor
        return CropBox(self.x0 + (self.side - side) / 2.0 + shift[0] * self.side, self.y0 + (self.side - side) / 2.0 + shift[1] * self.side, side)

    def inner(self, box: CropBox, size: int) -> CropBox:
        """``box``, given in the pixels of a ``size``-pixel crop of this box, as a box of the image."""
        px = self.side / size
        return CropBox(self.x0 + box.x0 * px, self.y0 + box.y0 * px, box.side * px)


def mask_box(mask: np.ndarray, margin: float = CROP_MARGIN) -> CropBox:
    """The square around the mask's bounding box, grown by ``margin`` of its larger side on each side."""
    rows, cols = np.nonzero(mask)
    y_lo, y_hi, x_lo, x_hi = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    side = max(y_hi - y_lo, x_hi - x_lo) * (1.0 + 2.0 * margin)
    return CropBox((x_lo + x_hi - side) / 2.0, (y_lo + y_hi - side) / 2.0, float(side))


def crop(image: np.ndarray, box: CropBox, size: int) -> np.ndarray:
    """``size``×``size`` nearest-pixel samples of ``image`` (H, W, ...) over ``box``; zeros outside the image.

    Nearest sampling keeps depth edges sharp (no depth between an object and the background)."""
    centres = (np.arange(size) + 0.5) * (box.side / size) - 0.5
    cols = np.rint(box.x0 + centres).astype(np.int64)
    rows = np.rint(box.y0 + centres).astype(np.int64)
    h, w = image.shape[:2]
    inside = (rows[:, None] >= 0) & (rows[:, None] < h) & (cols[None, :] >= 0) & (cols[None, :] < w)
    out = image[np.clip(rows, 0, h - 1)[:, None], np.clip(cols, 0, w - 1)[None, :]]
    out[~inside] = 0
    return out


def reference_depth(depth: np.ndarray, mask: np.ndarray) -> float | None:
    """Median valid depth [m] over the mask, the crop's reference; None when the mask has no depth."""
    z = depth[(mask > 0) & (depth > 0)]
    return float(np.median(z)) if z.size else None


def input_tensor(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, z_ref: float) -> np.ndarray:
    """Crops (S, S, 3) uint8, (S, S) [m] (0 = missing), (S, S) uint8 -> network input (6, S, S) float32."""
    valid = depth > 0
    channels = [
        ((rgb.astype(np.float32) / 255.0 - RGB_MEAN) / RGB_STD).transpose(2, 0, 1),
        (np.where(valid, depth - z_ref, 0.0) / DEPTH_SCALE)[None],
        valid[None],
        (mask > 0)[None],
    ]
    return np.concatenate(channels, axis=0, dtype=np.float32)


def _block(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    """Two 3×3 convolutions with GroupNorm (batch-independent, so training and inference agree) and ReLU."""
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.GroupNorm(4, c_out), nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), nn.GroupNorm(4, c_out), nn.ReLU(inplace=True),
    )


@dataclass(frozen=True)
class NetConfig:
    """Everything needed to rebuild the network from a weights file."""

    n_keypoints: int
    widths: tuple[int, int, int] = (24, 48, 96)
    crop_size: int = CROP_SIZE

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        return cls(int(d["n_keypoints"]), tuple(d["widths"]), int(d["crop_size"]))


class KeypointNet(nn.Module):
    """A small U-Net: three strided blocks (S/2, S/4, S/8), two upsampling blocks with skips back to S/2,
    and per keypoint a heatmap logit map and a relative depth map at S/2."""

    def __init__(self, config: NetConfig):
        super().__init__()
        w1, w2, w3 = config.widths
        self.config = config
        self.enc1 = _block(N_INPUT_CHANNELS, w1, 2)
        self.enc2 = _block(w1, w2, 2)
        self.enc3 = _block(w2, w3, 2)
        self.dec2 = _block(w3 + w2, w2, 1)
        self.dec1 = _block(w2 + w1, w1, 1)
        self.head = nn.Conv2d(w1, 2 * config.n_keypoints, 1)
        self.up = nn.Upsample(scale_factor=2, mode="nearest")

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 6, S, S) -> heatmap logits and relative depth maps, each (B, k, S/2, S/2)."""
        e1 = self.enc1(x)
        e2 = self.enc2(e1)
        e3 = self.enc3(e2)
        d2 = self.dec2(torch.cat([self.up(e3), e2], 1))
        d1 = self.dec1(torch.cat([self.up(d2), e1], 1))
        logits, depth = self.head(d1).chunk(2, dim=1)
        return logits, depth

    def predict(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 6, S, S) -> normalised crop coordinates (B, k, 2) and relative depth (B, k) [DEPTH_SCALE]."""
        logits, depth = self(x)
        return integral(logits, depth)


def integral(logits: torch.Tensor, depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The integral operation: heatmap = spatial softmax of ``logits`` (B, k, R, R); returns the expected
    normalised crop coordinates (B, k, 2) of cell centres, (a, b) = ((j + 0.5) / R, (i + 0.5) / R) for column j
    and row i, and the heatmap-weighted ``depth`` (B, k)."""
    b, k, rows, cols = logits.shape
    heat = torch.softmax(logits.reshape(b, k, -1), dim=-1).reshape(b, k, rows, cols)
    a = (torch.arange(cols, dtype=heat.dtype) + 0.5) / cols
    b_ = (torch.arange(rows, dtype=heat.dtype) + 0.5) / rows
    ab = torch.stack([(heat.sum(2) * a).sum(-1), (heat.sum(3) * b_).sum(-1)], dim=-1)
    return ab, (heat * depth).sum((2, 3))


@dataclass(frozen=True)
class CroppedInstance:
    """A network input and what maps its outputs back to the image."""

    x: np.ndarray  # (6, S, S) float32
    box: CropBox
    z_ref: float  # [m]


def prepare(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, size: int = CROP_SIZE,
            box: CropBox | None = None) -> CroppedInstance | None:
    """The network input for the instance under ``mask`` (over ``box``, default the mask's); None when
    the mask is empty or has no valid depth."""
    if not mask.any():
        return None
    z_ref = reference_depth(depth, mask)
    if z_ref is None:
        return None
    box = box or mask_box(mask)
    x = input_tensor(crop(rgb, box, size), crop(depth, box, size), crop(mask, box, size), z_ref)
    return CroppedInstance(x, box, z_ref)


def image_uvz(ab: np.ndarray, z_rel: np.ndarray, box: CropBox, z_ref: float) -> np.ndarray:
    """Network outputs (k, 2) normalised and (k,) [DEPTH_SCALE] -> image pixels and camera depth (k, 3)."""
    return np.concatenate([box.to_image(ab), (z_ref + DEPTH_SCALE * z_rel)[:, None]], axis=1)


class KeypointDetector:
    """A trained network for one category: RGB-D + mask + calibration -> keypoints in the image and the world."""

    def __init__(self, category: str, keypoint_names: list[str], net: KeypointNet):
        self.category, self.keypoint_names, self.net = category, list(keypoint_names), net.eval()

    def detect(self, rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, K: np.ndarray,
               X_WC: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(k, 3) pixels and camera depth (u, v, z [m]) and (k, 3) points in W [m]; None when the mask
        is empty or has no valid depth."""
        return self.detect_many([(rgb, depth, mask, K, X_WC)])[0]

    @torch.no_grad()
    def detect_many(self, views: list[tuple[np.ndarray, ...]], chunk: int | None = None) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """``detect`` of each (rgb, depth, mask, K, X_WC), the network run on all of them at once, or on ``chunk``
        of them at a time, the last chunk padded with zeros: then a view's result does not depend on the others
        (torch's CPU kernels round differently at different batch sizes, not for different contents)."""
        instances = [prepare(rgb, depth, mask, self.net.config.crop_size) for rgb, depth, mask, _, _ in views]
        ready = [i for i, inst in enumerate(instances) if inst is not None]
        out: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(views)
        if not ready:
            return out
        x = np.stack([instances[i].x for i in ready])
        if chunk is not None:
            x = np.concatenate([x, np.zeros((-len(x) % chunk, *x.shape[1:]), x.dtype)])
        parts = [self.net.predict(torch.from_numpy(part)) for part in np.split(x, len(x) // (chunk or len(x)))]
        ab, z_rel = (torch.cat(p) for p in zip(*parts))
        for row, i in enumerate(ready):
            uvz = image_uvz(ab[row].double().numpy(), z_rel[row].double().numpy(), instances[i].box, instances[i].z_ref)
            out[i] = (uvz, back_project(views[i][3], views[i][4], uvz))
        return out

    def save(self, path: Path, **extra) -> None:
        """Write the weights atomically (a crash mid-write leaves the previous file); ``extra`` is stored beside them."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        torch.save({"category": self.category, "keypoint_names": self.keypoint_names, "config": self.net.config.to_dict(),
                    "state_dict": self.net.state_dict(), **extra}, tmp)
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> KeypointDetector:
        saved = torch.load(path, map_location="cpu", weights_only=True)
        net = KeypointNet(NetConfig.from_dict(saved["config"]))
        net.load_state_dict(saved["state_dict"])
        return cls(saved["category"], saved["keypoint_names"], net)
