"""Registry of procedural object categories, by name."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from common.errors import ErrorCode, KpamError
from common.objects import mug, shoe, textures


@dataclass(frozen=True)
class Category:
    """How to make instances of one category, and where their semantic keypoints are."""

    name: str
    keypoint_names: tuple[str, ...]
    sample_params: Callable[[np.random.Generator], object]
    sample_texture: Callable[[np.random.Generator], textures.TextureSpec]
    add_body: Callable[..., mujoco.MjsBody]  # (spec, parent, name, params, texture, pos, quat)
    keypoints: Callable[[object], dict[str, np.ndarray]]  # params -> keypoints in the object frame [m]


CATEGORIES: dict[str, Category] = {}


def register(category: Category) -> Category:
    CATEGORIES[category.name] = category
    return category


def get_category(name: str) -> Category:
    """The named category; an unknown name is an INVALID_FIELD error listing the known ones."""
    try:
        return CATEGORIES[name]
    except KeyError:
        raise KpamError(ErrorCode.INVALID_FIELD, f"unknown object category {name!r}; known: {sorted(CATEGORIES)}") from None


register(Category(
    name="mug",
    keypoint_names=("bottom_center", "top_center", "handle_center"),
    sample_params=mug.sample_mug_params,
    sample_texture=textures.sample_texture,
    add_body=mug.add_mug,
    keypoints=mug.mug_keypoints,
))

register(Category(
    name="shoe",
    keypoint_names=("toe", "sole_center", "heel_bottom", "heel_top", "opening_center", "toe_top"),
    sample_params=shoe.sample_shoe_params,
    sample_texture=textures.sample_texture,
    add_body=shoe.add_shoe,
    keypoints=shoe.shoe_keypoints,
))
