"""The integral keypoint network: the integral, crop and camera geometry, the training path (a tiny set
overfits), the perception core and its typed errors, deterministic inference.

The data is a tiny synthetic set in the `kpam data` format (format 1): a textured disc on a tilted
plane, three keypoints on it (one sometimes out of view), seeded by the test."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from common import keys
from common.errors import ErrorCode, KpamError
from common.geometry import make_X, rot_axis_angle
from common.local_bus import LocalBus
from common.messages import DetectReply, DetectRequest
from services.perception import service, train_keypoints
from common.camera import back_project, project
from services.perception.core import PerceptionCore
from services.perception.keypoint_net import CropBox, KeypointDetector, KeypointNet, NetConfig, crop, integral, mask_box

WIDTH, HEIGHT = 80, 60  # [px]
K = np.array([[70.0, 0.0, 39.5], [0.0, 70.0, 29.5], [0.0, 0.0, 1.0]])
NAMES = ["bottom_center", "top_center", "handle_center"]  # the mug's, so the core accepts the weights
SMALL = NetConfig(3, (8, 16, 32), 48)  # the same network, narrower and on 48 px crops: fast on 2 cores


def synthetic_frame(rng: np.random.Generator) -> dict:
    """One image from a camera looking straight down: a disc (mask) with a bright spot, 15-25 cm above a
    table at 1.2 m; keypoints at the disc's centre, its rim and the spot."""
    X_WC = make_X(rot_axis_angle(np.array([1.0, 0.0, 0.0]), np.pi) @ rot_axis_angle(np.array([0.0, 0.0, 1.0]), rng.uniform(-np.pi, np.pi)),
                  np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.8]))
    u0, v0 = rng.uniform(20, 60), rng.uniform(18, 42)
    radius, z0, angle = rng.uniform(8, 14), rng.uniform(0.95, 1.05), rng.uniform(0, 2 * np.pi)
    vv, uu = np.mgrid[0:HEIGHT, 0:WIDTH].astype(float)
    mask = ((uu - u0) ** 2 + (vv - v0) ** 2 < radius**2).astype(np.uint8)
    depth = np.where(mask, z0 + 0.002 * (uu - u0), 1.2).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = 0.0  # missing depth
    spot = np.array([u0 + 0.6 * radius * np.cos(angle), v0 + 0.6 * radius * np.sin(angle)])
    rgb = np.where(mask[..., None], rng.integers(60, 120, 3), rng.integers(0, 255, 3)).astype(np.uint8)
    rgb[(uu - spot[0]) ** 2 + (vv - spot[1]) ** 2 < 4] = (255, 255, 0)
    uv = np.array([[u0, v0], [u0 + radius, v0], spot])
    if rng.random() < 0.3:
        uv[1] = (WIDTH + 20, v0)  # out of the image: masked from the loss
    uvz = np.column_stack([uv, z0 + 0.002 * (uv[:, 0] - u0)])
    return {"rgb": rgb, "depth": depth, "mask": mask, "K": K, "X_WC": X_WC, "keypoints_W": back_project(K, X_WC, uvz),
            "keypoints_uvz": uvz, "in_view": (uv[:, 0] < WIDTH), "occluded": np.zeros(3, bool)}


def write_dataset(folder, n: int, seed: int, n_instances: int = 4) -> None:
    rng = np.random.default_rng(seed)
    frames = [synthetic_frame(rng) for _ in range(n)]
    shard = {name: np.stack([f[name] for f in frames]) for name in frames[0]}
    shard["instance_seed"] = np.arange(n) % n_instances
    shard["scene_seed"] = np.arange(n)
    folder.mkdir(parents=True, exist_ok=True)
    half = n // 2
    for s, part in enumerate((slice(0, half), slice(half, n))):
        np.savez(folder / f"shard_{s:04d}.npz", **{name: a[part] for name, a in shard.items()})
    meta = {"format_version": 1, "category": "mug", "keypoint_names": NAMES, "n": n, "width": WIDTH, "height": HEIGHT}
    (folder / "meta.json").write_text(json.dumps(meta))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("data") / "mug"
    write_dataset(folder, 20, seed=3)
    return folder


@pytest.fixture(scope="module")
def weights_dir(dataset, tmp_path_factory):
    """``kpam train keypoints`` for one epoch on the tiny set, as the CLI runs it."""
    out = tmp_path_factory.mktemp("weights") / "mug.pt"
    assert train_keypoints.main(["--category", "mug", "--data", str(dataset), "--epochs", "1", "--batch", "8", "--out", str(out)]) == 0
    return out.parent


def test_integral_of_a_peaked_heatmap_is_that_cell():
    logits = torch.full((1, 2, 12, 16), -1e4)
    logits[0, 0, 3, 5] = logits[0, 1, 11, 0] = 0.0
    depth = torch.zeros(1, 2, 12, 16)
    depth[0, 0, 3, 5], depth[0, 1, 11, 0] = 0.7, -0.2
    ab, z = integral(logits, depth)
    assert torch.allclose(ab[0], torch.tensor([[5.5 / 16, 3.5 / 12], [0.5 / 16, 11.5 / 12]]))
    assert torch.allclose(z[0], torch.tensor([0.7, -0.2]))


def test_integral_of_a_uniform_heatmap_is_the_centre():
    ab, _ = integral(torch.zeros(1, 1, 8, 8), torch.zeros(1, 1, 8, 8))
    assert torch.allclose(ab, torch.full((1, 1, 2), 0.5))


def test_crop_and_image_coordinates_round_trip():
    box = CropBox(12.3, -4.5, 37.0)
    uv = np.random.default_rng(0).uniform(-10, 90, (50, 2))
    assert np.allclose(box.to_image(box.to_crop(uv)), uv)
    assert np.allclose(box.to_crop(np.array([12.3 - 0.5, -4.5 - 0.5])), 0.0)  # the box's corner at pixel edges
    inner = box.inner(CropBox(16.0, 16.0, 32.0), 64)  # the middle half of a 64 px crop of box
    assert np.allclose(inner.to_image(np.array([[0.0, 0.0], [1.0, 1.0]])), box.to_image(np.array([[0.25, 0.25], [0.75, 0.75]])))


def test_crop_samples_the_pixel_under_each_cell_and_mask_box_holds_the_mask():
    image = np.arange(60 * 80).reshape(60, 80)
    patch = crop(image, CropBox(10.0, 20.0, 16.0), 16)  # one image pixel per crop pixel
    assert np.array_equal(patch, image[20:36, 10:26])
    assert crop(image, CropBox(-8.0, 0.0, 16.0), 16)[0, 0] == 0  # outside the image
    mask = np.zeros((60, 80), np.uint8)
    mask[10:20, 30:50] = 1
    box = mask_box(mask)
    ab = box.to_crop(np.array([[30.0, 10.0], [49.0, 19.0]]))
    assert (ab > 0).all() and (ab < 1).all() and box.side == pytest.approx(20 * 1.3)


def test_back_projection_recovers_a_known_world_point():
    X_WC = make_X(rot_axis_angle(np.array([1.0, 0.0, 0.0]), 2.5), np.array([0.3, -0.2, 0.9]))
    p_W = np.array([[0.35, -0.1, 0.1]])
    uvz = project(K, X_WC, p_W)
    assert uvz[0, 2] > 0
    assert np.allclose(back_project(K, X_WC, uvz), p_W, atol=1e-12)


def test_the_network_overfits_a_tiny_set(dataset):
    torch.manual_seed(0)
    data, _, _, _ = train_keypoints.load([dataset], SMALL.crop_size, set())
    net = KeypointNet(SMALL)
    history = train_keypoints.fit(net, data, steps_per_epoch=1, epochs=150, batch=16, lr=3e-3, seed=0, augment=False, progress=False)
    start, end = np.mean(history[:5]), np.mean(history[-5:])
    assert end < start / 10, f"loss {start:.4f} -> {end:.4f}"


def test_own_segmentation_masks_replace_the_truth_where_they_overlap_it():
    f = synthetic_frame(np.random.default_rng(5))
    own = train_keypoints.own_mask(f["depth"], f["K"], f["X_WC"], f["mask"])
    truth = f["mask"] > 0
    assert own is not None and ((own > 0) & truth).sum() / ((own > 0) | truth).sum() >= train_keypoints.MIN_OWN_IOU
    elsewhere = np.zeros_like(f["mask"])
    elsewhere[:5, :5] = 1  # a "truth" the segmentation does not see
    assert train_keypoints.own_mask(f["depth"], f["K"], f["X_WC"], elsewhere) is None


def test_a_fraction_of_the_training_crops_is_cut_around_own_masks(dataset):
    size = SMALL.crop_size
    truth, _, _, none = train_keypoints.load([dataset], size, set())
    every, _, _, n_every = train_keypoints.load([dataset], size, set(), own_masks=1.0)
    half, _, _, n_half = train_keypoints.load([dataset], size, set(), own_masks=0.5, seed=1)
    again, _, _, n_again = train_keypoints.load([dataset], size, set(), own_masks=0.5, seed=1)
    assert none == 0 and n_every >= len(truth.z_ref) // 2 and 0 < n_half < n_every  # most synthetic discs segment
    assert n_again == n_half and np.array_equal(again.mask, half.mask)  # seeded
    assert not np.array_equal(every.mask, truth.mask)  # the crops and mask channel follow the own masks
    np.testing.assert_array_equal(every.uvz, truth.uvz)  # the labels stay the truth


def test_several_folders_train_as_one_set(dataset, tmp_path):
    second = tmp_path / "mug-more"
    write_dataset(second, 8, seed=4)
    size = SMALL.crop_size
    one, _, _, n_one = train_keypoints.load([dataset], size, set(), own_masks=0.5, seed=1)
    both, _, _, n_both = train_keypoints.load([dataset, second], size, set(), own_masks=0.5, seed=1)
    assert len(both.z_ref) == len(one.z_ref) + 8
    n = len(one.z_ref)
    assert np.array_equal(both.mask[:n], one.mask[:n]) and n_both >= n_one  # the first folder's draws are unchanged
    np.testing.assert_array_equal(both.uvz[n:], train_keypoints.load([second], size, set())[0].uvz)


def test_folders_with_other_keypoints_are_refused(dataset, tmp_path):
    other = tmp_path / "other"
    write_dataset(other, 4, seed=4)
    meta = json.loads((other / "meta.json").read_text())
    (other / "meta.json").write_text(json.dumps({**meta, "keypoint_names": NAMES[::-1]}))
    with pytest.raises(SystemExit, match="keypoints"):
        train_keypoints.main(["--category", "mug", "--data", str(dataset), str(other), "--epochs", "1",
                              "--out", str(tmp_path / "w.pt")])


@pytest.mark.parametrize("fraction", ["1.5", "-0.1", "nan"])
def test_an_own_mask_fraction_outside_0_1_is_refused(fraction):
    with pytest.raises(SystemExit, match="own-masks"):
        train_keypoints.main(["--category", "mug", "--own-masks", fraction])


def test_training_writes_weights_and_metrics(weights_dir):
    metrics = json.loads((weights_dir / "mug.metrics.json").read_text())
    assert metrics["command"].startswith("kpam train keypoints --category mug")
    assert metrics["epochs"] == 1 and metrics["n_train"] + metrics["n_val"] == 20
    assert set(metrics["held_out"]["per_keypoint"]) <= set(NAMES) and metrics["held_out"]["mean_cm"] > 0
    assert KeypointDetector.load(weights_dir / "mug.pt").keypoint_names == NAMES


def test_the_held_out_folder_only_monitors_training(dataset, tmp_path):
    """The weights are the last epoch's whatever --val-data is: a folder that only monitors selects nothing."""
    saved = []
    for k in (5, 6):
        write_dataset(tmp_path / f"val{k}", 6, seed=k)
        out = tmp_path / f"w{k}.pt"
        assert train_keypoints.main(["--category", "mug", "--data", str(dataset), "--val-data", str(tmp_path / f"val{k}"),
                                     "--epochs", "2", "--batch", "8", "--out", str(out)]) == 0
        saved.append(torch.load(out, weights_only=True))
    assert saved[0]["held_out_mean_cm"] != saved[1]["held_out_mean_cm"]
    assert saved[0]["state_dict"].keys() == saved[1]["state_dict"].keys()
    assert all(torch.equal(saved[0]["state_dict"][k], saved[1]["state_dict"][k]) for k in saved[0]["state_dict"])


def detect_request(seed: int = 11, **changes) -> DetectRequest:
    f = synthetic_frame(np.random.default_rng(seed))
    return DetectRequest("mug", f["rgb"], f["depth"], f["K"], f["X_WC"], f["mask"]).replace(**changes)


def test_core_answers_a_detect_request_deterministically(weights_dir):
    core = PerceptionCore(weights_dir)
    req = detect_request()
    first, second = core.detect(req), core.detect(req)
    assert set(first.keypoints_W) == set(NAMES) and first.mask_area == int(req.mask.sum())
    for name in NAMES:
        assert first.keypoints_W[name].tobytes() == second.keypoints_W[name].tobytes()
        assert np.allclose(back_project(req.K, req.X_WC, first.keypoints_uvz[name]), first.keypoints_W[name])
    assert core.loaded() == ["mug"]


def test_the_shell_serves_detect_and_bad_requests_get_typed_errors(weights_dir, tmp_path):
    with LocalBus() as bus:
        service.declare(bus, PerceptionCore(weights_dir), "p0")
        reply = bus.call(keys.perception_detect("p0"), detect_request(), DetectReply)
        assert set(reply.keypoints_uvz) == set(NAMES)
        segmented = bus.call(keys.perception_detect("p0"), detect_request(mask=None), DetectReply)  # the geometric segmentation's mask
        assert abs(segmented.mask_area - reply.mask_area) < 0.2 * reply.mask_area
        bad = {"no depth, no mask": detect_request(mask=None, depth=np.zeros((HEIGHT, WIDTH), np.float32)), "empty mask": detect_request(mask=np.zeros((HEIGHT, WIDTH), np.uint8)),
               "no depth": detect_request(depth=np.zeros((HEIGHT, WIDTH), np.float32)), "unknown category": detect_request(category="cup")}
        for what, req in bad.items():
            with pytest.raises(KpamError) as err:
                bus.call(keys.perception_detect("p0"), req, DetectReply)
            assert err.value.code is ErrorCode.INVALID_FIELD, what
    with pytest.raises(KpamError, match="kpam train keypoints --category mug") as err:
        PerceptionCore(tmp_path).detect(detect_request())
    assert err.value.code is ErrorCode.INVALID_FIELD
    with pytest.raises(KpamError, match="depth: shape"):
        detect_request(depth=np.zeros((HEIGHT, WIDTH + 1), np.float32))
