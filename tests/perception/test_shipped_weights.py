"""The shipped keypoint weights reach their recorded held-out accuracy on freshly generated
held-out views (test-split instances, a scene seed the training never used)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.messages import DetectRequest
from services.perception.core import WEIGHTS_DIR, PerceptionCore
from services.datagen.views import generate

N_VIEWS = 24


@pytest.mark.slow
@pytest.mark.parametrize("category", ["mug", "shoe"])
def test_shipped_weights_detect_held_out_keypoints_to_about_a_centimetre(category):
    recorded = json.loads((WEIGHTS_DIR / f"{category}.metrics.json").read_text())["held_out"]
    core = PerceptionCore()
    errors = []
    for sample in generate(category, N_VIEWS, split="test", seed=12345):
        reply = core.detect(DetectRequest(category, sample.rgb, sample.depth, sample.K, sample.X_WC, sample.mask))
        names = list(reply.keypoints_W)
        p_W = np.stack([reply.keypoints_W[n] for n in names])
        errors.append(np.linalg.norm(p_W - sample.keypoints_W, axis=1))
    errors_cm = np.concatenate(errors) * 100
    # The errors are heavy-tailed (mug, recorded on 500 views: median 0.47 cm, mean 0.94 cm): on 24 views
    # the median is the stable statistic (measured here: mug 0.65 cm, shoe 0.79 cm); the mean gets a wide
    # bound (measured: mug 1.56 cm, shoe 1.14 cm).
    median, mean = float(np.median(errors_cm)), float(errors_cm.mean())
    assert 0.0 < median < recorded["median_cm"] + 0.5, f"median {median:.2f} cm, recorded {recorded['median_cm']:.2f} cm"
    assert mean < 2.0 * recorded["mean_cm"], f"mean {mean:.2f} cm, recorded {recorded['mean_cm']:.2f} cm"
