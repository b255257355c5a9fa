"""RGB-D sensor noise like the thesis's Primesense Carmine 1.09 (a structured-light sensor, as the Kinect v1).

Depth z [m] comes from a disparity d = f b / z [px] between the projected pattern and its image
(f: the render's focal length [px], so the emulated sensor has the render's resolution; b: the
projector-camera baseline [m]). The model, applied in that order:
1. Random error: Gaussian in disparity with sigma_d = k f b [px], which gives sigma_z ~= k z^2
   (Khoshelham & Elberink 2012, Sensors 12(2):1437, eq. 10-11: the random error grows with z^2,
   from a few mm at 1 m to about 4 cm at 5 m; k = 1.425e-3 1/m is the fit used by later Kinect
   noise models and matches those numbers: 1.4 mm at 1 m, 3.6 cm at 5 m).
2. Quantisation: disparity is measured in 1/8 px (the Kinect v1 / Primesense disparity unit,
   Khoshelham & Elberink 2012 sec. 2), so depth comes in steps of z^2 / (8 f b).
3. Missing depth (0): beyond the working range (0.35-1.4 m for the Carmine 1.09, PrimeSense's data
   sheet), next to depth discontinuities (the projector's shadow and mixed pixels: the deeper
   pixels within `edge_width_px` of a jump larger than `edge_jump` * z), and on grazing surfaces
   whose normal, estimated from the depth image, is more than `max_incidence_deg` from the ray.
RGB gets a per-frame exposure gain and Gaussian pixel noise; it stays uint8.

Everything random comes from the Generator passed in: the same generator state gives the same frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

REFERENCE_WIDTH = 640  # [px] width at which `edge_width_px` is given


@dataclass(frozen=True)
class SensorNoise:
    """Noise parameters; the defaults emulate a Primesense Carmine 1.09 (see the module docstring)."""

    depth_k: float = 1.425e-3  # [1/m] sigma_z = depth_k * z^2 (Khoshelham & Elberink 2012)
    baseline: float = 0.075  # [m] projector-camera baseline
    disparity_step: float = 1.0 / 8.0  # [px] disparity resolution; 0 disables quantisation
    z_range: tuple[float, float] = (0.35, 1.4)  # [m] working range (Carmine 1.09 data sheet)
    edge_jump: float = 0.03  # [-] a neighbour this much nearer (relative to z) makes an edge
    edge_width_px: float = 2.0  # [px] at REFERENCE_WIDTH, scaled with the image width
    max_incidence_deg: float = 80.0  # [deg] surfaces seen more obliquely return no depth
    rgb_sigma: float = 2.0  # [intensity levels] Gaussian pixel noise
    exposure_sigma: float = 0.04  # [-] std of the per-frame multiplicative exposure gain

    def apply(self, rgb: np.ndarray, depth: np.ndarray | None, K: np.ndarray,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
        """Noisy copies of rgb (H, W, 3) uint8 and depth (H, W) [m] (0 = no return) for intrinsics K."""
        gain = 1.0 + self.exposure_sigma * rng.standard_normal()
        noisy = rgb.astype(np.float32)
        noisy *= np.float32(gain)
        noisy += np.float32(self.rgb_sigma) * rng.standard_normal(rgb.shape, dtype=np.float32)
        rgb_out = np.clip(np.rint(noisy, out=noisy), 0, 255, out=noisy).astype(np.uint8)
        if depth is None:
            return rgb_out, None
        return rgb_out, self.noisy_depth(depth, K, rng)

    def noisy_depth(self, depth: np.ndarray, K: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Depth [m] with disparity noise and quantisation, and dropped (0) pixels."""
        valid = depth > 0.0
        drop = ~valid | edge_pixels(depth, self.edge_jump, self._edge_width(depth.shape[1]))
        drop |= grazing_pixels(depth, K, self.max_incidence_deg)
        fb = float(K[0, 0]) * self.baseline  # [px m]
        disparity = np.where(valid, fb / np.where(valid, depth, 1.0), 0.0)  # [px]
        disparity = disparity + self.depth_k * fb * rng.standard_normal(depth.shape)
        if self.disparity_step > 0.0:
            disparity = np.rint(disparity / self.disparity_step) * self.disparity_step
        z = np.where(disparity > 0.0, fb / np.where(disparity > 0.0, disparity, 1.0), 0.0)
        drop |= (z < self.z_range[0]) | (z > self.z_range[1])
        return np.where(drop, 0.0, z).astype(depth.dtype)

    def _edge_width(self, width: int) -> int:
        return max(1, round(self.edge_width_px * width / REFERENCE_WIDTH))


def edge_pixels(depth: np.ndarray, jump: float, width_px: int) -> np.ndarray:
    """(H, W) bool: valid pixels with a valid neighbour within width_px (Chebyshev distance) nearer
    by more than jump * z: the far side of a depth discontinuity."""
    z = np.where(depth > 0.0, depth, np.inf)
    nearest = z.copy()
    h, w = z.shape
    padded = np.pad(z, width_px, constant_values=np.inf)
    for dv in range(-width_px, width_px + 1):
        for du in range(-width_px, width_px + 1):
            nearest = np.minimum(nearest, padded[width_px + dv:width_px + dv + h, width_px + du:width_px + du + w])
    valid = depth > 0.0
    nearer_by = np.subtract(z, nearest, out=np.zeros_like(z), where=valid)  # [m]
    return valid & (nearer_by > jump * z)


def grazing_pixels(depth: np.ndarray, K: np.ndarray, max_incidence_deg: float) -> np.ndarray:
    """(H, W) bool: pixels whose surface normal (from central differences of the back-projected
    points; none on the border or where a neighbour is missing) is more than max_incidence_deg from
    the viewing ray. Per coordinate plane, no (H, W, 3) temporaries: ~3 ms at 320x240."""
    h, w = depth.shape
    ray_x, ray_y = (np.arange(w) - K[0, 2]) / K[0, 0], (np.arange(h) - K[1, 2]) / K[1, 1]  # the ray (x, y, 1) per column, row
    x, y = ray_x[None, :] * depth, ray_y[:, None] * depth  # [m] in the camera frame (CV convention); z is the depth
    dux, duy, duz = (c[1:-1, 2:] - c[1:-1, :-2] for c in (x, y, depth))
    dvx, dvy, dvz = (c[2:, 1:-1] - c[:-2, 1:-1] for c in (x, y, depth))
    nx, ny, nz = duy * dvz - duz * dvy, duz * dvx - dux * dvz, dux * dvy - duy * dvx
    rx, ry = ray_x[None, 1:-1], ray_y[1:-1, None]
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    cos = np.abs(nx * rx + ny * ry + nz) / np.maximum(norm * np.sqrt(rx * rx + ry * ry + 1.0), 1e-300)
    valid = depth > 0.0
    out = np.zeros_like(valid)
    out[1:-1, 1:-1] = (valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1] & (norm > 0.0)
                       & (cos < np.cos(np.radians(max_incidence_deg))))
    return out
