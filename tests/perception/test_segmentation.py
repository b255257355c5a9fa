"""Geometric segmentation: the table plane and mask IoU against the truth on held-out scenes."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.cluster import DBSCAN

from services.datagen import views as datagen
from services.perception.segmentation import Plane, SegmentationParams, dbscan, iou, raised_supports, segment_target

MEDIAN_IOU_BAR = 0.7  # bench/results/segmentation_iou.md measures 0.83 median on 200 test images


def test_segmentation_finds_the_table_and_the_mug():
    samples = list(datagen.generate("mug", 8, "test", seed=21))
    results = [segment_target(s.depth, s.K, s.X_WC) for s in samples]
    for r in results:
        assert abs(r.plane.n[2]) > 0.999 and abs(r.plane.d) < 0.006  # the table: z = 0, normal up
    scores = [iou(r.mask, s.mask) for r, s in zip(results, samples)]
    assert np.median(scores) >= MEDIAN_IOU_BAR, scores


def test_iou():
    a = np.zeros((4, 4), np.uint8)
    b = a.copy()
    a[:2], b[1:3] = 1, 1
    assert iou(a, b) == 1 / 3 and iou(a * 0, b * 0) == 1.0


SPACING = 0.002  # [m] between the synthetic points
CAMERA_W = np.array([0.0, 0.0, 0.7])  # straight above: each point covers SPACING² when f = z / SPACING
TABLE = Plane(np.array([0.0, 0.0, 1.0]), 0.0)


def _patch(centre, half_x, half_y, z):
    xs = np.arange(-half_x, half_x + 1e-9, SPACING) + centre[0]
    ys = np.arange(-half_y, half_y + 1e-9, SPACING) + centre[1]
    g = np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)
    return np.column_stack([g, np.full(len(g), z)])


def _ring(centre, radius, z):
    a = np.arange(0.0, 2.0 * np.pi, SPACING / radius)
    return np.column_stack([centre[0] + radius * np.cos(a), centre[1] + radius * np.sin(a), np.full(len(a), z)])


CASES = {  # name: (points, reaches the image's edge, is support)
    "shelf": (_patch((0.0, 0.0), 0.075, 0.075, 0.10), True, True),
    "shelf inside the image": (_patch((0.0, 0.0), 0.075, 0.075, 0.10), False, False),
    "rim ring": (_ring((0.0, 0.0), 0.04, 0.10), True, False),
    "thick ring": (np.vstack([_ring((0.0, 0.0), r, 0.10) for r in np.arange(0.08, 0.1, SPACING)]), True, False),
    "small face": (_patch((0.0, 0.0), 0.03, 0.03, 0.10), True, False),
    "low face (an insole)": (_patch((0.0, 0.0), 0.075, 0.075, 0.02), True, False),
}


@pytest.mark.parametrize("case", list(CASES))
def test_raised_level_surfaces_running_out_of_view_are_support_not_object(case):
    """A 15 x 15 cm level face 10 cm up that reaches the image's edge is a shelf. Not support: the
    same face inside the image, a rim ring and a 2 cm thick one (113 cm², but 36 % of its
    outline), a 6 x 6 cm face, and a face 2 cm up, each at the edge and at the shelf's density."""
    p_W, at_border, support = CASES[case]
    # the camera straight above, x_W to the right: each point is one pixel of a 640 x 640 image
    cols = np.round(p_W[:, 0] / SPACING).astype(int)
    cols += 639 - cols.max() if at_border else 320
    pixels = np.column_stack([np.round(p_W[:, 1] / SPACING).astype(int) + 320, cols])
    depth = np.zeros((640, 640))
    depth[pixels[:, 0], pixels[:, 1]] = CAMERA_W[2] - p_W[:, 2]
    K = np.diag([0.6 / SPACING, 0.6 / SPACING, 1.0])  # at the 0.6 m of the raised faces, a pixel is SPACING wide
    flagged = raised_supports(p_W, pixels, depth, K, CAMERA_W, TABLE, SegmentationParams())
    assert flagged.mean() == (1.0 if support else 0.0)


def test_dbscan_matches_scikit_learn_label_for_label():
    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(5, 1500))
        centres = rng.uniform(0.0, 0.2, (3, 3))
        points = np.concatenate([rng.normal(c, 0.01 * rng.uniform(0.3, 3.0), (n, 3)) for c in centres])
        np.testing.assert_array_equal(dbscan(points, 0.015, 4), DBSCAN(eps=0.015, min_samples=4).fit_predict(points))


@pytest.mark.parametrize("seed", range(4))
def test_completing_a_mask_on_its_box_gives_the_whole_images_closing_and_filling(seed):
    from scipy import ndimage

    from services.perception.segmentation import _disk, complete_mask

    rng = np.random.default_rng(seed)
    mask = np.zeros((60, 80), np.uint8)
    r0, c0 = rng.integers(0, 50), rng.integers(0, 70)  # near the border too
    mask[r0:r0 + 12, c0:c0 + 12] = rng.random((12, 12))[: 60 - r0, : 80 - c0] < 0.6
    missing = rng.random(mask.shape) < 0.3
    disk = _disk(2)
    grown = mask.astype(bool) | (missing & ndimage.binary_dilation(mask, disk))  # the definition, on the whole image
    whole = ndimage.binary_fill_holes(ndimage.binary_closing(grown, disk, border_value=0) | grown)
    np.testing.assert_array_equal(complete_mask(mask, missing, 2), whole)
