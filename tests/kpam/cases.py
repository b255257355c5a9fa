"""Keypoints and fixture frames for the kPAM tests: procedural mugs and shoes at random poses."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from common.geometry import apply, make_X, rot_axis_angle
from common.objects.mug import mug_keypoints, sample_mug_params
from common.objects.shoe import sample_shoe_params, shoe_keypoints

PEG_TILT = np.radians(15.0)  # [rad] as common/objects/fixtures.add_mug_rack
X_W_RACK = make_X(rot_axis_angle([0, 0, 1], np.pi / 2), [0.5, 0.38, 0.0])  # as common/scenes.tabletop_fixtures
P_RACK_TIP = np.array([0.012, 0.0, 0.2]) + 0.09 * np.array([np.cos(PEG_TILT), 0.0, np.sin(PEG_TILT)])
FRAMES = {
    "shelf_surface": make_X(p=[0.45, -0.42, 0.10]),
    "rack_peg_tip": X_W_RACK @ make_X(rot_axis_angle([0, 1, 0], -PEG_TILT), P_RACK_TIP),
}


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """A pose on or above the table in front of the robot, any orientation."""
    return make_X(Rotation.random(random_state=rng).as_matrix(), rng.uniform([0.3, -0.3, 0.05], [0.7, 0.3, 0.3]))


def mug_keypoints_W(seed: int) -> dict[str, np.ndarray]:
    """Mug ``seed``'s keypoints (its parameters as the simulator samples them) at a random pose [m]."""
    X_WM = random_pose(np.random.default_rng([seed, 1]))
    return {k: apply(X_WM, p) for k, p in mug_keypoints(sample_mug_params(np.random.default_rng(seed))).items()}


def shoe_keypoints_W(seed: int) -> dict[str, np.ndarray]:
    """Shoe ``seed``'s keypoints (``common/objects/shoe.py``) at a random pose [m]."""
    X_WS = random_pose(np.random.default_rng([seed, 1]))
    return {k: apply(X_WS, p) for k, p in shoe_keypoints(sample_shoe_params(np.random.default_rng(seed))).items()}
