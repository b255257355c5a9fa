"""kpam data: labels against the truth, the on-disk format, determinism, splits."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.errors import ErrorCode, KpamError
from common.messages import ControlMode, ResetRequest, SegmentationRequest, StepRequest
from common.objects.splits import SPLITS
from common.robot.model import Q_HOME, WRIST_CAMERA
from services.datagen import views as datagen
from common.scenes import look_at
from common.camera import back_project, in_image, project
from services.simulator.core import SimulatorCore

SIZE = (160, 120)


@pytest.fixture(scope="module")
def samples():
    return list(datagen.generate("mug", 8, "test", seed=5, width=SIZE[0], height=SIZE[1]))


def test_projection_round_trip():
    rng = np.random.default_rng(0)
    K = np.array([[131.0, 0.0, 79.5], [0.0, 131.0, 59.5], [0.0, 0.0, 1.0]])
    X_WC = look_at(np.array([0.2, 0.3, 0.5]), np.array([0.5, 0.0, 0.0]))
    p_W = rng.uniform([0.3, -0.2, 0.0], [0.7, 0.2, 0.2], (50, 3))
    uvz = project(K, X_WC, p_W)
    assert np.abs(back_project(K, X_WC, uvz) - p_W).max() < 1e-12
    centre = back_project(K, X_WC, np.array([[79.5, 59.5, 0.4]]))[0]
    assert np.allclose(centre, X_WC[:3, 3] + 0.4 * X_WC[:3, 2])  # the optical axis is the CV +z


def test_labels_back_project_onto_the_truth(samples):
    for s in samples:
        front = s.keypoints_uvz[:, 2] > 0
        assert np.abs(back_project(s.K, s.X_WC, s.keypoints_uvz[front]) - s.keypoints_W[front]).max() < 1e-6
        assert np.array_equal(s.in_view, in_image(s.keypoints_uvz, *SIZE))
        assert not (s.occluded & ~s.in_view).any()
    assert np.mean([s.in_view.mean() for s in samples]) > 0.8  # the camera looks at the object


def test_masks_are_the_truth_segmentation(samples):
    core = SimulatorCore()
    try:
        for s in samples[::3]:
            core.reset(ResetRequest(datagen.WORLD_ID, s.scene.spec, s.scene.scene_seed))
            core.step(datagen.WORLD_ID, StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=datagen.SETTLE_STEPS))
            datagen.set_arm_configuration(core.world(datagen.WORLD_ID), s.q_arm)
            ids = core.segmentation(datagen.WORLD_ID, SegmentationRequest(WRIST_CAMERA, *SIZE)).ids
            target = core.truth(datagen.WORLD_ID).objects[datagen.TARGET]
            assert np.array_equal(s.mask, (ids == target.segmentation_id).astype(np.uint8))
            assert s.mask.mean() >= datagen.MIN_TARGET_FRACTION
    finally:
        core.close()


def test_instances_come_from_the_split(samples):
    assert all(s.scene.instance_seed in SPLITS["test"] for s in samples)
    assert all(o.instance_seed in SPLITS["test"] for s in samples for o in s.scene.spec.objects)


def _read(folder):
    shards = sorted(folder.glob("shard_*.npz"))
    return json.loads((folder / "meta.json").read_text()), [dict(np.load(p)) for p in shards]


def test_format_matches_meta_and_is_deterministic(tmp_path, monkeypatch):
    monkeypatch.setattr(datagen, "SHARD_SIZE", 3)
    for name in ("a", "b"):
        datagen.make_dataset(tmp_path / name, "mug", 5, "train", 11, *SIZE, "test", progress=False)
    meta, shards = _read(tmp_path / "a")
    _, again = _read(tmp_path / "b")
    assert set(meta) == {"format_version", "category", "keypoint_names", "n", "width", "height", "split", "seed", "command", "noise",
                         "lying_fraction"}
    assert meta["format_version"] == 1 and meta["noise"] is True and meta["lying_fraction"] == datagen.LYING_PROBABILITY["mug"] and meta["n"] == 5 and len(shards) == 2
    w, h, k = meta["width"], meta["height"], len(meta["keypoint_names"])
    expected = {"rgb": ((h, w, 3), np.uint8), "depth": ((h, w), np.float32), "mask": ((h, w), np.uint8),
                "K": ((3, 3), np.float64), "X_WC": ((4, 4), np.float64), "keypoints_W": ((k, 3), np.float64),
                "keypoints_uvz": ((k, 3), np.float64), "in_view": ((k,), np.bool_), "occluded": ((k,), np.bool_),
                "instance_seed": ((), np.int64), "scene_seed": ((), np.int64)}
    assert sum(len(s["rgb"]) for s in shards) == meta["n"]
    for shard, same in zip(shards, again):
        assert set(shard) == set(expected)
        for name, (shape, dtype) in expected.items():
            assert shard[name].shape[1:] == shape and shard[name].dtype == dtype, name
            assert np.array_equal(shard[name], same[name]), name
        assert set(np.unique(shard["mask"])) <= {0, 1}


def test_refuses_a_non_empty_folder(tmp_path):
    (tmp_path / "x").write_text("")
    with pytest.raises(Exception, match="choose another --out"):
        datagen.make_dataset(tmp_path, "mug", 1, "train", 0, *SIZE, "test", progress=False)


def test_the_lying_fraction_decides_how_scenes_start():
    seeds = range(40)
    default = [datagen.draw_scene("mug", "train", k).lying for k in seeds]
    assert default == [datagen.draw_scene("mug", "train", k, datagen.LYING_PROBABILITY["mug"]).lying for k in seeds]
    assert default[:12] == [False, True, False, True, False, True, False, True, False, False, False, True]  # as before the option
    assert all(datagen.draw_scene("mug", "train", k, 1.0).lying for k in seeds)
    assert not any(datagen.draw_scene("mug", "train", k, 0.0).lying for k in seeds)
    same = datagen.draw_scene("mug", "train", 7, 1.0), datagen.draw_scene("mug", "train", 7, 0.0)
    assert same[0].instance_seed == same[1].instance_seed  # drawn before the start pose


@pytest.mark.parametrize("category, fraction", [("mug", 1.5), ("mug", -0.1), ("mug", float("nan")), ("shoe", 0.3)])
def test_a_lying_fraction_out_of_range_or_for_an_upright_category_is_refused(category, fraction):
    with pytest.raises(KpamError) as err:
        next(datagen.generate(category, 1, "train", 0, *SIZE, lying_fraction=fraction))
    assert err.value.code is ErrorCode.INVALID_FIELD and "lying fraction" in err.value.message
    assert datagen.lying_probability("shoe", 0.0) == 0.0
