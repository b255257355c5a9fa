"""Geometric segmentation: the table plane and mask IoU against the truth on held-out scenes."""

from __future__ import annotations

import numpy as np

from services.perception import datagen
from services.perception.segmentation import iou, segment_target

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
