"""Object textures: solid colours, checkers and small images, all added through MjSpec (no files)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from functools import lru_cache

import mujoco
import numpy as np

IMAGE_SIZE = 64  # [px] side of an image texture
_CHECKER_SIZE = 64  # [px] side of a builtin checker texture


class TextureKind(Enum):
    SOLID = "solid"
    CHECKER = "checker"
    IMAGE = "image"


@dataclass(frozen=True)
class TextureSpec:
    """How an object looks. `rgb` colours are in [0, 1]; `image` is (H, W, 3) uint8."""

    kind: TextureKind
    rgb1: tuple[float, float, float]
    rgb2: tuple[float, float, float] = (0.0, 0.0, 0.0)  # second checker colour
    scale: float = 1.0  # [-] texture repeats across the object (checker and image)
    image: np.ndarray | None = field(default=None, compare=False)


@lru_cache(maxsize=1)
def _digit_images() -> np.ndarray:
    """scikit-learn's bundled 8x8 digits (no download), as floats in [0, 1]: (n, 8, 8)."""
    from sklearn.datasets import load_digits

    return load_digits().images / 16.0


def _random_rgb(rng: np.random.Generator) -> tuple[float, float, float]:
    return tuple(float(c) for c in rng.uniform(0.05, 0.95, size=3))


N_DIGITS = 1797  # images in scikit-learn's digits


def digit_image(rng: np.random.Generator) -> np.ndarray:
    """A random digit, upscaled to IMAGE_SIZE and painted in two random colours: (H, W, 3) uint8."""
    return digit_texture(int(rng.integers(N_DIGITS)), rng)


def digit_texture(digit: int, rng: np.random.Generator) -> np.ndarray:
    """Digit image ``digit`` (of N_DIGITS), upscaled to IMAGE_SIZE and painted in two colours from ``rng``: (H, W, 3) uint8."""
    grey = np.kron(_digit_images()[digit], np.ones((IMAGE_SIZE // 8, IMAGE_SIZE // 8)))
    fg, bg = np.array(_random_rgb(rng)), np.array(_random_rgb(rng))
    return np.round(255.0 * (grey[..., None] * fg + (1.0 - grey[..., None]) * bg)).astype(np.uint8)


def sample_texture(rng: np.random.Generator) -> TextureSpec:
    """A solid, checker or digit-image texture, each kind equally likely."""
    kind = list(TextureKind)[rng.integers(3)]
    if kind is TextureKind.SOLID:
        return TextureSpec(kind, _random_rgb(rng))
    if kind is TextureKind.CHECKER:
        return TextureSpec(kind, _random_rgb(rng), _random_rgb(rng), float(rng.uniform(2.0, 8.0)))
    return TextureSpec(kind, (1.0, 1.0, 1.0), scale=float(rng.integers(1, 4)), image=digit_image(rng))


def add_material(spec: mujoco.MjSpec, name: str, texture: TextureSpec) -> mujoco.MjsMaterial:
    """Add material `name` (and texture `name`, unless solid) showing `texture`."""
    material = spec.add_material(name=name)
    if texture.kind is TextureKind.SOLID:
        material.rgba = [*texture.rgb1, 1.0]
        return material
    tex = spec.add_texture(name=name, type=mujoco.mjtTexture.mjTEXTURE_2D)
    if texture.kind is TextureKind.CHECKER:
        tex.builtin = mujoco.mjtBuiltin.mjBUILTIN_CHECKER
        tex.rgb1, tex.rgb2 = list(texture.rgb1), list(texture.rgb2)
        tex.width = tex.height = _CHECKER_SIZE
    else:
        image = np.ascontiguousarray(texture.image, dtype=np.uint8)
        tex.height, tex.width = image.shape[:2]
        tex.nchannel = 3
        tex.data = image.tobytes()
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = name
    material.texrepeat = [texture.scale, texture.scale]
    return material
