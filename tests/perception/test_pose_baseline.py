"""Pose baseline: the template fit recovers known poses, ICP improves on the keypoint init, and on rendered
views of other mugs the template fits the cloud while its keypoints are off by the shape difference."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from common.errors import ErrorCode, KpamError
from common.geometry import apply, make_X, pose_error
from common.objects.registry import get_category
from common.camera import depth_points_W
from services.datagen.views import generate
from services.perception.pose_baseline import SURFACES, fit_template, keypoint_pose, template


def _template_view(category: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """X_WT_true and a partial noisy cloud in W of the template: a fresh surface sample cut to the half seen
    from one direction, 1 mm noise, plus 10 % outliers within 20 cm."""
    tmpl = template(category)
    p_T, _ = trimesh.sample.sample_surface(SURFACES[category](tmpl.params), 3000, seed=int(rng.integers(2**31)))
    centre_T = p_T.mean(axis=0)
    seen_from = np.array([1.0, -1.0, 1.0]) / np.sqrt(3.0)  # the mug's handle (+x) is in view
    p_T = p_T[(p_T - centre_T) @ seen_from > 0.0]
    p_T = p_T + rng.normal(0.0, 0.001, p_T.shape)
    outliers_T = centre_T + rng.uniform(-0.2, 0.2, (len(p_T) // 10, 3))
    X_WT = make_X(Rotation.random(random_state=int(rng.integers(2**31))).as_matrix(), rng.uniform(-0.5, 0.5, 3))
    return X_WT, apply(X_WT, np.vstack([p_T, outliers_T]))


def _perturbed_keypoints(category: str, X_WT: np.ndarray, rng: np.random.Generator, amplitude: float) -> dict[str, np.ndarray]:
    """The template's keypoints under X_WT, each moved by up to ``amplitude`` [m] per axis."""
    return {k: apply(X_WT, p) + rng.uniform(-amplitude, amplitude, 3) for k, p in template(category).keypoints_T.items()}


@pytest.mark.parametrize("category", ["mug", "shoe"])
def test_fit_recovers_the_pose_of_the_template(category):
    rng = np.random.default_rng(1)
    for _ in range(3):
        X_WT, points_W = _template_view(category, rng)
        fit = fit_template(category, points_W, _perturbed_keypoints(category, X_WT, rng, 0.005))
        dp, dr = pose_error(fit.X_WT, X_WT)
        assert dp < 0.002 and np.degrees(dr) < 1.0, (dp, np.degrees(dr))
        assert fit.rmse < 0.002 and 0.88 < fit.fitness < 0.93  # the 10 % outliers (a few land near the surface)


def test_icp_improves_on_the_keypoint_init():
    rng = np.random.default_rng(2)
    for _ in range(5):
        X_WT, points_W = _template_view("mug", rng)
        keypoints_W = _perturbed_keypoints("mug", X_WT, rng, 0.01)
        fit = fit_template("mug", points_W, keypoints_W, seed=3)
        init, final = pose_error(keypoint_pose(template("mug"), keypoints_W), X_WT), pose_error(fit.X_WT, X_WT)
        assert final[0] < 0.5 * init[0] and final[1] < 0.5 * init[1], (init, final)
        again = fit_template("mug", points_W, keypoints_W, seed=3)
        assert np.array_equal(again.X_WT, fit.X_WT) and again.iterations == fit.iterations


def test_on_rendered_mugs_the_template_fits_and_its_keypoints_are_off_by_the_shape_difference():
    mug = get_category("mug")
    tmpl = template("mug")
    for seed in range(4):  # the first four test scenes, one of them lying
        view = next(generate("mug", 1, "test", seed=seed))
        points_W, _ = depth_points_W(np.where(view.mask > 0, view.depth, 0.0), view.K, view.X_WC)
        keypoints_W = dict(zip(mug.keypoint_names, view.keypoints_W))
        fit = fit_template("mug", points_W, keypoints_W)
        assert fit.rmse < 0.005 and fit.fitness > 0.95, (seed, fit.rmse, fit.fitness)
        keypoints_O = mug.keypoints(mug.sample_params(np.random.default_rng(view.scene.instance_seed)))
        for k in mug.keypoint_names:  # the template at the instance's pose is off by the shape difference alone
            shape_difference = np.linalg.norm(tmpl.keypoints_T[k] - keypoints_O[k])  # [m]
            error = np.linalg.norm(fit.keypoints_W[k] - keypoints_W[k])  # [m]
            assert abs(error - shape_difference) < 0.015, (seed, k, error, shape_difference)


def test_missing_keypoints_are_invalid_and_a_cloud_away_from_them_is_unreachable():
    with pytest.raises(KpamError, match="handle_center") as err:
        fit_template("mug", np.zeros((10, 3)), {"bottom_center": np.zeros(3), "top_center": np.ones(3)})
    assert err.value.code is ErrorCode.INVALID_FIELD
    X_WT, points_W = _template_view("mug", np.random.default_rng(4))
    with pytest.raises(KpamError, match="observed points within") as err:
        fit_template("mug", points_W + 1.0, _perturbed_keypoints("mug", X_WT, np.random.default_rng(5), 0.0))
    assert err.value.code is ErrorCode.UNREACHABLE


def test_the_perception_core_serves_the_template_mesh_at_the_fitted_pose():
    from common.messages import FitTemplateRequest
    from services.perception.core import PerceptionCore

    rng = np.random.default_rng(7)
    X_WT, points_W = _template_view("mug", rng)
    reply = PerceptionCore.fit_template(FitTemplateRequest("mug", points_W, _perturbed_keypoints("mug", X_WT, rng, 0.005)))
    mesh_T = template("mug").mesh_T
    assert np.allclose(reply.mesh_W.vertices, apply(reply.X_WT, np.asarray(mesh_T.vertices)))
    assert np.array_equal(reply.mesh_W.faces, mesh_T.faces) and trimesh.Trimesh(reply.mesh_W.vertices, reply.mesh_W.faces).is_watertight
