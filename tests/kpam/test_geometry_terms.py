"""kPAM-SC's geometric predicates (thesis 4.3): half-spaces on the object's convex hull (``geometry_half_space``)."""

from __future__ import annotations

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.geometry import apply
from common.messages import KpamRequest
from common.objects.mug import mug_keypoints, mug_trimesh, sample_mug_params
from services.planner.core import PlannerCore
from tests.kpam.cases import random_pose

X_W_BIN_FLOOR = np.eye(4)
X_W_BIN_FLOOR[:3, 3] = [0.85, 0.0, 0.008]  # common.scenes.tabletop_fixtures' container, inside floor
WALL = """
[[terms]]
name = "inside_wall_nx"
kind = "geometry_half_space"
frame = "bin_floor"
normal = [-1.0, 0.0, 0.0]
offset = 0.098
tolerance = 1e-4
"""


def spec(target_x: float, bottom: str = "point_target") -> str:
    """A mug bottom at (target_x, 0, 0) in the container's floor frame, upright, and the wall at x = -0.1."""
    place = (f'kind = "point_target"\nkeypoint = "bottom_center"\ntarget = [{target_x}, 0.0, 0.0]\ntolerance = 1e-4'
             if bottom == "point_target" else
             f'kind = "keypoint_l2"\nkeypoints = ["bottom_center"]\ntargets = [[{target_x}, 0.0, 0.0]]\nweight = 1.0')
    return f"""name = "geometry_test"
keypoints = ["bottom_center", "top_center", "handle_center"]
[[terms]]
name = "place"
frame = "bin_floor"
{place}
[[terms]]
name = "upright"
kind = "axis_alignment"
from = "bottom_center"
to = "top_center"
frame = "bin_floor"
target_axis = [0.0, 0.0, 1.0]
tolerance = 0.01
[[terms]]
name = "handle_yaw"
kind = "keypoint_l2"
keypoints = ["handle_center"]
frame = "bin_floor"
targets = [[{target_x}, 0.07, 0.05]]
weight = 1.0
{WALL}"""


def mug(seed: int) -> tuple[dict[str, np.ndarray], np.ndarray, float]:
    """A mug's keypoints and convex-hull vertices at a random pose, and its top outer radius [m]."""
    params = sample_mug_params(np.random.default_rng(seed))
    X = random_pose(np.random.default_rng([seed, 2]))
    hull = apply(X, mug_trimesh(params).convex_hull.vertices)
    return {k: apply(X, p) for k, p in mug_keypoints(params).items()}, hull, float(params.outer_radius(params.height))


@pytest.fixture(scope="module")
def planner():
    return PlannerCore()


def test_without_geometry_the_terms_are_left_out(planner):
    keypoints, _, _ = mug(1)
    reply = planner.solve_kpam(KpamRequest(keypoints_W=keypoints, fixture_frames={"bin_floor": X_W_BIN_FLOOR},
                                           spec_toml=spec(-0.09)))
    assert "inside_wall_nx" not in reply.residuals  # a mug 9 cm from the centre would cross the wall: nobody knows


def test_a_place_that_puts_the_hull_into_a_wall_is_refused_and_one_clear_of_it_holds(planner):
    keypoints, hull, radius = mug(1)
    frames = {"bin_floor": X_W_BIN_FLOOR}
    with pytest.raises(KpamError) as exc:
        planner.solve_kpam(KpamRequest(keypoints_W=keypoints, fixture_frames=frames, spec_toml=spec(-0.098 + radius - 0.01),
                                       geometry_W=hull))
    assert exc.value.code is ErrorCode.UNREACHABLE and "inside_wall_nx" in exc.value.message
    clear = planner.solve_kpam(KpamRequest(keypoints_W=keypoints, fixture_frames=frames, spec_toml=spec(-0.098 + radius + 0.01),
                                           geometry_W=hull))
    assert clear.satisfied["inside_wall_nx"]


def test_a_cost_pulling_into_the_wall_stops_at_it(planner):
    keypoints, hull, radius = mug(2)
    reply = planner.solve_kpam(KpamRequest(keypoints_W=keypoints, fixture_frames={"bin_floor": X_W_BIN_FLOOR},
                                           spec_toml=spec(-0.2, bottom="l2"), geometry_W=hull))
    assert reply.satisfied["inside_wall_nx"]
    x_F = apply(reply.T_action, hull)[:, 0] - X_W_BIN_FLOOR[0, 3]
    assert x_F.min() == pytest.approx(-0.098, abs=5e-4)  # the constraint is active: the hull rests on the plane
