"""Shape completion (kPAM-SC, thesis 4.2): the keypoint frame, the labels, the mesh, the service's boundary,
and the shipped network on a mug it never saw, from the views an episode takes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from common.errors import ErrorCode, KpamError
from common.geometry import apply, inv, make_X, rot_axis_angle
from common.messages import CompleteRequest
from common.objects.mug import mug_keypoints, sample_mug_params
from common.scenes import draw_scene_sample
from services.perception.core import PerceptionCore
from services.perception.shape_completion import (
    COLLISION_FACES, GRIDS, chamfer_mm, instance_mesh_K, instance_mesh_O, keypoint_frame, occupancy_mesh, target_occupancy,
)


def test_the_keypoint_frame_follows_the_object():
    keypoints_O = mug_keypoints(sample_mug_params(np.random.default_rng(4)))
    X_WO = make_X(rot_axis_angle([1, 2, 3], 1.1), [0.4, -0.1, 0.2])
    X_OK = keypoint_frame("mug", keypoints_O)
    np.testing.assert_allclose(keypoint_frame("mug", {k: apply(X_WO, p) for k, p in keypoints_O.items()}), X_WO @ X_OK, atol=1e-12)
    np.testing.assert_allclose(X_OK[:3, 3], keypoints_O["bottom_center"])
    assert apply(inv(X_OK), keypoints_O["handle_center"])[0] > 0.03  # the handle lies along +x


@pytest.mark.parametrize("category, seed, floor_mm", [("mug", 0, 4.0), ("mug", 7, 4.0), ("shoe", 0, 6.5), ("shoe", 7, 6.5)])
def test_the_true_occupancy_meshes_to_a_closed_surface_near_the_truth(category, seed, floor_mm):
    """The representation's floor: meshing (and simplifying) the labels is within 4 mm (symmetric Chamfer) of a mug's true surface,
    6.5 mm of a shoe's (8 mm voxels: 5.2-5.8 mm)."""
    mesh_K = instance_mesh_K(category, seed)
    occupancy = target_occupancy(category, mesh_K)
    assert 0 < occupancy.mean() < 0.2 and occupancy[0].sum() == occupancy[-1].sum() == 0  # the grid holds the object
    assert occupancy[:, 0].sum() == occupancy[:, -1].sum() == occupancy[:, :, -1].sum() == 0
    mesh = occupancy_mesh(GRIDS[category], occupancy, np.eye(4))
    done = trimesh.Trimesh(mesh.vertices, mesh.faces)
    assert done.is_watertight and len(done.faces) <= COLLISION_FACES  # closed, and simplified for collision
    assert chamfer_mm(done, mesh_K) < floor_mm
    with pytest.raises(ValueError):
        occupancy_mesh(GRIDS[category], np.zeros_like(occupancy), np.eye(4))


def test_bad_completion_requests_are_typed_errors(tmp_path):
    points = np.random.default_rng(0).normal(size=(100, 3)) * 0.03
    with pytest.raises(KpamError) as exc:
        CompleteRequest("mug", "target", points, {"bottom_center": np.zeros(3)})
    assert exc.value.code is ErrorCode.INVALID_FIELD and "handle_center" in exc.value.message
    keypoints = {"bottom_center": np.zeros(3), "top_center": np.array([0, 0, 0.1]), "handle_center": np.array([0.06, 0, 0.05])}
    with pytest.raises(KpamError) as exc:
        PerceptionCore(tmp_path).complete(CompleteRequest("mug", "target", points, keypoints))
    assert exc.value.code is ErrorCode.INVALID_FIELD and "kpam train shape" in exc.value.message


@pytest.mark.slow
@pytest.mark.parametrize("category, task, lying, chamfer_max_mm, surface_max_m", [
    ("mug", "mug_on_shelf", True, 6.0, 0.005),  # on its side: the views see one flank and the rim
    ("shoe", "shoe_on_rack", False, 7.0, 0.009),  # 8 mm voxels (the labels' floor 5.2-5.8 mm); measured 4.6 mm, 6.7 vs 12.5 mm
])
def test_a_val_object_is_completed_from_an_episodes_views(category, task, lying, chamfer_max_mm, surface_max_m):
    from services.episodes.pick_place import perceive_scene
    from services.stacks import local_stack

    stack, _ = local_stack()
    scene = draw_scene_sample(category, "val", 1, lying=lying)
    look = perceive_scene(stack, task, scene, 1, "shape")
    model = stack.complete(CompleteRequest(category, "target", look.points_W, look.keypoints_W))
    done = trimesh.Trimesh(model.mesh_W.vertices, model.mesh_W.faces)
    truth = instance_mesh_O(category, scene.instance_seed).apply_transform(stack.truth("shape").objects[category].X_WO)
    assert done.is_watertight and model.instance == "target"
    assert chamfer_mm(done, truth) < chamfer_max_mm
    # the back the views did not see is there: the true surface is nearer the completion than the cloud
    surface, _ = trimesh.sample.sample_surface(truth, 5000, seed=0)
    to_completion = cKDTree(trimesh.sample.sample_surface(done, 20000, seed=1)[0]).query(surface)[0].mean()
    to_cloud = cKDTree(look.points_W).query(surface)[0].mean()
    assert to_completion < surface_max_m < to_cloud


def test_a_decimation_that_opens_the_mesh_is_not_taken(monkeypatch):
    """The completed mesh stays closed: where decimating would open it (here, one face dropped), it keeps all its faces."""
    occupancy = target_occupancy("mug", instance_mesh_K("mug", 0))
    decimate = trimesh.Trimesh.simplify_quadric_decimation

    def opened(self, **kwargs):
        fewer = decimate(self, **kwargs)
        return trimesh.Trimesh(fewer.vertices, fewer.faces[1:])

    monkeypatch.setattr(trimesh.Trimesh, "simplify_quadric_decimation", opened)
    mesh = occupancy_mesh(GRIDS["mug"], occupancy, np.eye(4))
    assert trimesh.Trimesh(mesh.vertices, mesh.faces).is_watertight and len(mesh.faces) > COLLISION_FACES
