"""The WSG 50-like gripper's geometry and grip, as the planners and the episode runner see it.

Frame G (site ``tcp``): +z the approach, +y the opening axis, the pads' centre at the origin.
"""

from __future__ import annotations

import numpy as np

GRIP_FORCE = 40.0  # [N] per finger when closing on an object
RIM_DEPTH = 0.014  # [m] the pads' centre below a rim they straddle
PRE_GRASP_DISTANCE = 0.10  # [m] a pre-grasp pose: this far back along the approach from the grasp

# Gripper boxes in G at opening width w, (centre, half extents) [m], from iiwa14_wsg50.xml:
# each finger (pad + finger box) spans |y| in [w/2, w/2 + FINGER_THICKNESS], z in FINGER_Z; the hand base.
PAD_HALF = np.array([0.011, 0.003, 0.016])  # [m] half extents of a pad
FINGER_THICKNESS = 0.016  # [m] pad + finger along y
FINGER_HALF_X = 0.011  # [m]
FINGER_Z = (-0.050, 0.018)  # [m] along the approach, relative to the pads' centre
HAND_CENTRE_G = np.array([0.0, 0.0, -0.086])  # [m] the WSG base box
HAND_HALF = np.array([0.025, 0.073, 0.036])  # [m]


def gripper_boxes_G(width_open: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre, half extents) [m] in G of the two fingers and the hand base at ``width_open`` [m]."""
    z_mid, z_half = np.mean(FINGER_Z), (FINGER_Z[1] - FINGER_Z[0]) / 2.0
    y_mid = width_open / 2.0 + FINGER_THICKNESS / 2.0
    half = np.array([FINGER_HALF_X, FINGER_THICKNESS / 2.0, z_half])
    return [(np.array([0.0, y_mid, z_mid]), half), (np.array([0.0, -y_mid, z_mid]), half), (HAND_CENTRE_G, HAND_HALF)]


def gripper_corners_G(width_open: float) -> np.ndarray:
    """(24, 3) [m] in G: the corners of ``gripper_boxes_G(width_open)``."""
    return np.vstack([box_corners(c, h) for c, h in gripper_boxes_G(width_open)])


def box_corners(centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an axis-aligned box."""
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    return centre + signs * half
