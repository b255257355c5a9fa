"""The texture-switching perception scenario (thesis 8.1): a texture swap changes the mug's pixels and nothing
else, an in-place scale scales the mug, and a risk is deterministic per seed in process and over a worker."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from common.camera import depth_points_W
from common.objects.textures import IMAGE_SIZE
from services.perception.segmentation import segment_target
from services.risk.campaign_config import parse_config
from services.risk.store import Store
from services.risk.textures import texture_set
from services.risk.textures.renderer import TextureSwitchRenderer
from services.risk.textures.scenario import RESOLUTION, X_NAMES, TextureRisk, mug_params, view_of, x_prior


@pytest.fixture(scope="module")
def renderer():
    r = TextureSwitchRenderer(mug_params(), *RESOLUTION)
    yield r
    r.close()


def upright_x(**changes) -> np.ndarray:
    """A mid-range upright view, with ``changes`` by coordinate name."""
    prior = x_prior()
    x = dict(zip(X_NAMES, (prior.low + prior.high) / 2.0))
    x.update(lying=0.9, azimuth=0.0, camera_roll=0.0, **changes)
    return np.array([x[k] for k in X_NAMES])


def solid(rgb: tuple[int, int, int]) -> np.ndarray:
    return np.broadcast_to(np.array(rgb, np.uint8), (IMAGE_SIZE, IMAGE_SIZE, 3)).copy()


def test_switching_the_texture_changes_the_mugs_pixels_and_nothing_else(renderer):
    view = view_of(upright_x(), renderer)
    red, blue = renderer.render(view, solid((230, 20, 20))), renderer.render(view, solid((20, 20, 230)))
    np.testing.assert_array_equal(red.depth, blue.depth)
    np.testing.assert_array_equal(red.keypoints_W, blue.keypoints_W)
    np.testing.assert_array_equal(red.X_WC, blue.X_WC)
    mask = segment_target(red.depth, red.K, red.X_WC).mask > 0
    np.testing.assert_array_equal(mask, segment_target(blue.depth, blue.K, blue.X_WC).mask > 0)
    assert mask.sum() > 200
    changed = np.any(red.rgb != blue.rgb, axis=2)
    p_W, pixels = depth_points_W(red.depth, red.K, red.X_WC)
    table = np.zeros_like(mask)
    table[tuple(pixels[np.abs(p_W[:, 2]) < 1e-4].T)] = True  # noiseless depth: the table top is z = 0
    table &= ~ndimage.binary_dilation(mask, iterations=3)  # and the mug's foot, at z = 0 too
    assert changed[mask].mean() > 0.9 and table.sum() > 5000 and not changed[table].any()
    r, b = red.rgb[mask].astype(int), blue.rgb[mask].astype(int)
    assert np.median(r[:, 0] - r[:, 2]) > 50 and np.median(b[:, 2] - b[:, 0]) > 50
    np.testing.assert_array_equal(renderer.render(view, solid((230, 20, 20))).rgb, red.rgb)  # nothing carried over


def test_scaling_the_mug_in_place_scales_its_height_in_depth_and_its_truth(renderer):
    def top_height(scale: float) -> tuple[float, float]:
        frame = renderer.render(view_of(upright_x(scale=scale, elevation=35.0), renderer), texture_set.textures()[0])
        p_W, _ = depth_points_W(frame.depth, frame.K, frame.X_WC)
        return float(p_W[:, 2].max()), float(frame.keypoints_W[1, 2])  # top_center

    (seen_small, true_small), (seen_large, true_large) = top_height(0.9), top_height(1.1)
    assert true_large / true_small == pytest.approx(1.1 / 0.9, rel=1e-6)
    assert seen_small == pytest.approx(true_small, abs=0.004) and seen_large == pytest.approx(true_large, abs=0.004)


def test_y_is_1797_textures_with_a_vae_embedding_whose_neighbours_look_alike():
    images, z = texture_set.textures(), texture_set.embedding()
    assert images.shape == (1797, IMAGE_SIZE, IMAGE_SIZE, 3) and z.shape == (1797, texture_set.LATENT)
    thumbs = texture_set.thumbnails(images)
    nearest = np.argsort(np.linalg.norm(z[:50, None] - z[None], axis=2), axis=1)[:, 1]
    random = np.random.default_rng(0).integers(0, len(z), 50)
    assert np.linalg.norm(thumbs[:50] - thumbs[nearest], axis=1).mean() < 0.6 * np.linalg.norm(thumbs[:50] - thumbs[random], axis=1).mean()


@pytest.fixture(scope="module")
def risk():
    return TextureRisk()


def test_a_risk_is_the_largest_keypoint_error_in_cm_and_deterministic_per_seed(risk):
    rng = np.random.default_rng(5)
    xs, ys = x_prior().sample(rng, 5), rng.integers(0, texture_set.N_TEXTURES, 5)
    seeds = rng.integers(0, 2**62, 5).astype(np.uint64)
    risks, details = risk.with_details(xs, ys, seeds)
    for r, d in zip(risks, details):
        assert d["detected"] and r == pytest.approx(max(d["errors_cm"].values()), abs=1e-3)
    assert np.median(risks) < 4.0  # the deployed network mostly works
    alone = np.array([risk(xs[i:i + 1], ys[i:i + 1], seeds[i:i + 1])[0] for i in range(5)])
    np.testing.assert_array_equal(alone, risks)  # whatever batch it comes in
    other_seed = risk(xs[:1], ys[:1], seeds[:1] + np.uint64(1))[0]
    assert other_seed != risks[0]  # the sensor noise comes from the seed


# A lying mug in full view, seen edge-on from 60° up, where the segmentation finds nothing: evaluation 10407 of
# table 8.1's naive campaign at 6f9ead6 (one of its 3 misses in 50,000).
MISSED_X = [0.4717797950934819, -0.10408651455079466, 3.087077704824739, 0.07134980378903066, 2.9446436402951264,
            0.8555652928109944, 0.4021667433530048, 60.79271620361769, -6.067177593571898, 0.010954419221246084,
            -0.018535849405501764, -0.028394019627615636, 37.44080059688936, 44.41789227417281, -125.81296625810864,
            0.5007036066095774, 0.31086328361577287, 0.22610207278749983]
MISSED_Y, MISSED_SEED = 1138, 1479278620119699714


def test_a_miss_scores_100_cm_and_0_in_the_detected_scenario_which_scores_detected_views_the_same(risk):
    from services.risk.scenarios import make_scenario

    rng = np.random.default_rng(8)
    xs = np.vstack([MISSED_X, x_prior().sample(rng, 2)])
    ys, seeds = np.array([MISSED_Y, 3, 4]), np.array([MISSED_SEED, 5, 6], np.uint64)
    every, details = risk.with_details(xs, ys, seeds)
    detected = make_scenario("textures/mug/detected").make_risk()
    try:
        silent = detected(xs, ys, seeds)
    finally:
        detected.renderer.close()
    assert not details[0]["detected"] and every[0] == 100.0 and silent[0] == 0.0
    assert details[1]["detected"] and details[2]["detected"]
    np.testing.assert_array_equal(silent[1:], every[1:])


@pytest.mark.slow
def test_a_worker_process_gives_the_in_process_risks(tmp_path):
    from services.risk.service import run_campaign

    def risks(mode: str) -> list[float]:
        text = 'scenario = "textures/mug"\nalgorithm = "naive"\nseed = 4\nbudget = 6\nworkers = 1\nbatch_size = 3\n'
        store = Store(tmp_path / f"{mode}.sqlite")
        cid = store.create_campaign(text)
        assert run_campaign(store, cid, parse_config(text), mode)["status"] == "done"
        return list(store.evaluations(cid)["risk"])

    in_process = risks("in-process")
    assert len(in_process) == 6 and in_process == risks("spawn")


def test_the_reproduce_campaigns_parse_with_their_threshold_and_y_proposal():
    from services.risk import texture_tables as tt
    from services.risk.campaign_config import Algorithm, YProposalKind

    for proposal in ("graph", "uniform"):
        config = parse_config(tt.splitting_text(tt.FULL, proposal, 3))
        assert config.algorithm is Algorithm.SPLITTING and config.threshold == max(tt.THRESHOLDS_CM)
        assert config.splitting.y_proposal is YProposalKind(proposal) and config.seed == tt.SEED + 3
        assert config.scenario == "textures/mug/detected" and config.splitting.max_levels == tt.MAX_LEVELS
    naive = parse_config(tt.naive_text(tt.FULL))
    assert naive.budget == tt.FULL.naive and naive.threshold == min(tt.THRESHOLDS_CM) and naive.scenario == "textures/mug"
    search = parse_config(tt.search_text(tt.FULL, "random", 15.0, 0))
    assert search.algorithm is Algorithm.SEARCH and search.search.expansion.value == "random" and search.threshold == 15.0
    assert search.scenario == "textures/mug/detected"


def test_a_stored_evaluation_replays_to_its_risk_with_a_picture_of_the_view(tmp_path, capsys):
    from services.risk.campaign import Campaign
    from services.risk.pool import LocalPool
    from services.risk.service import main as risk_main

    text = 'scenario = "textures/mug"\nalgorithm = "naive"\nseed = 2\nbudget = 3\nworkers = 1\nbatch_size = 3\n'
    store = Store(tmp_path / "s.sqlite")
    cid = store.create_campaign(text)
    Campaign(store, cid, parse_config(text), LocalPool(3), show_progress=False).run()
    with pytest.raises(SystemExit) as done:
        risk_main(["replay", cid, "2", "--store", str(tmp_path / "s.sqlite"), "--video", str(tmp_path / "view.mp4")])
    out = capsys.readouterr().out
    assert done.value.code == 0 and "replay matches" in out, out
    from PIL import Image

    assert Image.open(tmp_path / "view.png").size == (3 * RESOLUTION[0], 3 * RESOLUTION[1])
