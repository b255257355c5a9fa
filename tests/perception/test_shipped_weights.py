"""The shipped mug keypoint weights reach their recorded held-out accuracy on freshly generated
held-out views (test-split instances, a scene seed the training never used)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.messages import DetectRequest
from services.perception.core import WEIGHTS_DIR, PerceptionCore
from services.perception.datagen import generate

N_VIEWS = 24


@pytest.mark.slow
def test_shipped_mug_weights_detect_held_out_keypoints_to_about_a_centimetre():
    recorded = json.loads((WEIGHTS_DIR / "mug.metrics.json").read_text())["held_out"]["mean_cm"]
    core = PerceptionCore()
    errors = []
    for sample in generate("mug", N_VIEWS, split="test", seed=12345):
        reply = core.detect(DetectRequest("mug", sample.rgb, sample.depth, sample.K, sample.X_WC, sample.mask))
        names = list(reply.keypoints_W)
        p_W = np.stack([reply.keypoints_W[n] for n in names])
        errors.append(np.linalg.norm(p_W - sample.keypoints_W, axis=1))
    mean_cm = float(np.mean(errors)) * 100
    # 24 views x 3 keypoints: the mean has a standard error of ~0.2 cm around the recorded 0.94 cm
    assert 0.0 < mean_cm < recorded + 0.8, f"mean keypoint error {mean_cm:.2f} cm against the recorded {recorded:.2f} cm"
