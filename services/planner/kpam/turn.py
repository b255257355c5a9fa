"""A ``[turn]`` task's T_action (``common.tasks.kpam_spec.TurnSpec``), in closed form."""

from __future__ import annotations

import numpy as np

from common.geometry import apply, inv, make_X, rot_axis_angle
from common.tasks.kpam_spec import TurnSpec, fixture_frame
from common.tasks.toml_table import MIN_NORM, invalid


def turn_action(spec: TurnSpec, keypoints_W: dict[str, np.ndarray], X_WF: dict[str, np.ndarray]) -> np.ndarray:
    """T_action (in W): about the frame's vertical through ``keypoint_from``, turning the keypoints' axis (its
    projection on the frame's xy plane) onto ``axis_F``, then shifting ``keypoint_from`` to ``target_F`` in that
    plane. INVALID_FIELD where the axis stands (no horizontal direction to turn)."""
    X_WF_turn = fixture_frame(X_WF, spec.frame, spec.path)
    p_F = apply(inv(X_WF_turn), np.stack([keypoints_W[spec.keypoint_from], keypoints_W[spec.keypoint_to]]))
    axis_xy = (p_F[1] - p_F[0])[:2]
    if np.linalg.norm(axis_xy) < MIN_NORM:
        raise invalid("keypoints_W", f"{spec.keypoint_from} -> {spec.keypoint_to} is vertical: a turn needs it to lie")
    angle = np.arctan2(spec.axis_F[1], spec.axis_F[0]) - np.arctan2(axis_xy[1], axis_xy[0])
    shift_F = np.array([*(spec.target_F - p_F[0][:2]), 0.0])
    T_F = make_X(p=p_F[0] + shift_F) @ make_X(rot_axis_angle([0.0, 0.0, 1.0], angle)) @ make_X(p=-p_F[0])
    return X_WF_turn @ T_F @ inv(X_WF_turn)
