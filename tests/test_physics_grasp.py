"""Raw MuJoCo: the arm grasps a random mug by its rim, by friction alone, and lifts it 10 cm
(the scripted pick of tests/raw_grasp.py)."""

import mujoco
import numpy as np
import pytest

from common.objects.fixtures import add_table
from common.objects.mug import add_mug, sample_mug_params
from common.objects.textures import TextureKind, TextureSpec
from common.robot.model import MJCF_PATH, TCP_SITE
from services.planner.ik import IkSolver
from tests.raw_grasp import grasp_lift_hold

OPEN_PER_FINGER = 0.022  # [m] pre-grasp opening of each finger
PAD_DEPTH = 0.014  # [m] TCP (pad centre) below the rim
SEEDS = range(10)


def _build(seed: int):
    rng = np.random.default_rng(seed)
    params = sample_mug_params(rng)
    spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
    add_table(spec.worldbody)
    yaw = rng.uniform(-np.pi, np.pi)  # [rad] handle direction in the world
    pos = np.array([rng.uniform(0.5, 0.65), rng.uniform(-0.15, 0.15), 0.0])
    add_mug(spec, spec.worldbody, "mug", params, TextureSpec(TextureKind.SOLID, (0.8, 0.8, 0.8)),
            pos=pos, quat=np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]))
    model = spec.compile()
    # Grasp the rim opposite the handle: G's z down, its opening axis y radial.
    radial = -np.array([np.cos(yaw), np.sin(yaw), 0.0])
    r_rim = params.outer_radius(params.height) - params.wall_thickness / 2.0  # [m] mid-wall
    X_WG = np.eye(4)
    X_WG[:3, :3] = np.stack([np.cross(radial, [0.0, 0.0, -1.0]), radial, [0.0, 0.0, -1.0]], axis=1)
    X_WG[:3, 3] = pos + r_rim * radial + [0.0, 0.0, params.height - PAD_DEPTH]
    return model, params, X_WG


def _grasp_and_lift(seed: int) -> tuple[float, float]:
    """Run one trial; returns (rise of the mug [m] after the hold, worst mug-in-hand drift [m])."""
    model, params, X_WG_grasp = _build(seed)
    data = mujoco.MjData(model)
    seen = {"drift": 0.0}

    def on_phase(phase: str) -> None:
        if phase == "grasped":
            seen["z0"], seen["p_GM0"] = data.body("mug").xpos[2], _mug_in_gripper(model, data)
        elif phase == "hold":
            seen["drift"] = max(seen["drift"], np.linalg.norm(_mug_in_gripper(model, data) - seen["p_GM0"]))

    grasp_lift_hold(model, data, X_WG_grasp, OPEN_PER_FINGER, IkSolver(), seed, on_phase)
    return data.body("mug").xpos[2] - seen["z0"], seen["drift"]


def _mug_in_gripper(model, data) -> np.ndarray:
    """Mug origin in the gripper frame G [m]."""
    site = data.site(TCP_SITE)
    return site.xmat.reshape(3, 3).T @ (data.body("mug").xpos - site.xpos)


@pytest.mark.slow
@pytest.mark.parametrize("seed", SEEDS)
def test_mug_grasped_by_the_rim_rises_9_cm_and_stays_in_hand_for_2_s(seed):
    rise, drift = _grasp_and_lift(seed)
    assert rise >= 0.09, f"seed {seed}: mug rose only {rise * 100:.1f} cm"
    assert drift < 0.01, f"seed {seed}: mug slipped {drift * 1000:.1f} mm in the hand"
