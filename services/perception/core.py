"""The perception core: RGB-D, calibration and an instance mask -> the category's keypoints, messages in and out.

Without a mask in the request, the geometric segmentation (``segmentation.segment_target``) picks the
object standing nearest the image centre.

Weights are loaded per category on first use from ``<weights_dir>/<category>.pt`` (``kpam train keypoints``).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np

from common.errors import ErrorCode, KpamError
from common.messages import (
    CompleteRequest, DetectReply, DetectRequest, FitTemplateReply, FitTemplateRequest, FuseReply, FuseRequest, ObjectModel,
    TriangleMesh,
)
from common.camera import depth_points_W
from common.geometry import apply
from common.objects.registry import get_category
from services.perception.keypoint_net import KeypointDetector
from services.perception.lying_axis import refit_lying_ends
from services.perception.pose_baseline import fit_template, template
from services.perception.segmentation import segment_target
from services.perception.shape_completion import GRIDS, ShapeCompleter

WEIGHTS_DIR = Path(__file__).parent / "weights"
MAX_CLOUD_POINTS = 20_000  # in a DetectReply


class PerceptionCore:
    """Thread-safe: detectors are loaded once behind a lock; inference itself holds no state."""

    def __init__(self, weights_dir: Path = WEIGHTS_DIR):
        self.weights_dir = Path(weights_dir)
        self._detectors: dict[str, KeypointDetector] = {}
        self._completers: dict[str, ShapeCompleter] = {}
        self._lock = threading.Lock()

    def loaded(self) -> list[str]:
        """The weights in memory: keypoint networks by category, completion networks as ``<category>_shape``."""
        return sorted([*self._detectors, *(f"{c}_shape" for c in self._completers)])

    def detect(self, req: DetectRequest) -> DetectReply:
        started = time.perf_counter()
        get_category(req.category)  # INVALID_FIELD for an unknown one, also where no network is asked for
        mask = self._mask(req)
        area = int((mask > 0).sum())  # [px]
        if not req.keypoints:
            return DetectReply({}, {}, time.perf_counter() - started, area, self._cloud(req, mask))
        detector = self.detector(req.category)
        found = detector.detect(req.rgb, req.depth, mask, req.K, req.X_WC)
        if found is None:
            raise KpamError(ErrorCode.INVALID_FIELD, f"DetectRequest.depth: none of the mask's {area} px has depth: "
                                                     "is the instance within the sensor's range?")
        uvz, p_W = found
        names = detector.keypoint_names
        return DetectReply({n: p_W[k] for k, n in enumerate(names)}, {n: uvz[k] for k, n in enumerate(names)},
                           time.perf_counter() - started, area, self._cloud(req, mask))

    @staticmethod
    def fuse(req: FuseRequest) -> FuseReply:
        """The per-axis median of each keypoint over the views; a lying object's end keypoints refit to the cloud
        (``refit_lying_ends``: then the median of the views that agree with it)."""
        return FuseReply(*refit_lying_ends(req.category, req.keypoints_W, req.points_W))

    def complete(self, req: CompleteRequest) -> ObjectModel:
        """The instance's keypoints and its completed mesh in W (``kpam train shape`` weights)."""
        started = time.perf_counter()
        completer = self._completer(req.category)
        try:
            mesh_W = completer.complete(req.points_W, req.keypoints_W)
        except ValueError as exc:
            raise KpamError(ErrorCode.INVALID_FIELD, f"CompleteRequest.points_W: {exc}: is the cloud this instance's, "
                                                     "and the keypoints its?") from None
        return ObjectModel(req.category, req.instance, mesh_W, req.keypoints_W, time.perf_counter() - started)

    @staticmethod
    def fit_template(req: FitTemplateRequest) -> FitTemplateReply:
        fit = fit_template(req.category, req.points_W, req.keypoints_W, req.seed)
        mesh_T = template(req.category).mesh_T
        return FitTemplateReply(fit.X_WT, fit.keypoints_W, fit.rmse, fit.fitness,
                                TriangleMesh(apply(fit.X_WT, np.asarray(mesh_T.vertices)), np.asarray(mesh_T.faces, np.int64)))

    @staticmethod
    def _cloud(req: DetectRequest, mask: np.ndarray) -> np.ndarray:
        """The instance's depth points in W, at most MAX_CLOUD_POINTS (a fixed-stride subsample)."""
        points_W, _ = depth_points_W(np.where(mask > 0, req.depth, 0.0), req.K, req.X_WC)
        stride = int(np.ceil(len(points_W) / MAX_CLOUD_POINTS))
        return points_W[::max(stride, 1)]

    @staticmethod
    def _mask(req: DetectRequest) -> np.ndarray:
        """The request's mask, else the geometric segmentation's; INVALID_FIELD when there is none or it is empty."""
        if req.mask is not None:
            if not req.mask.any():
                raise KpamError(ErrorCode.INVALID_FIELD, "DetectRequest.mask: empty: the instance is not in view of this camera")
            return req.mask
        try:
            mask = segment_target(req.depth, req.K, req.X_WC).mask
        except ValueError as exc:  # no support plane in view
            raise KpamError(ErrorCode.INVALID_FIELD, f"DetectRequest.mask: None and the segmentation failed ({exc}); "
                                                     "or pass the instance's mask") from None
        if not mask.any():
            raise KpamError(ErrorCode.INVALID_FIELD, "DetectRequest.mask: None and the segmentation found no object on the "
                                                     "support plane: aim the camera at it, or pass the instance's mask")
        return mask

    def detector(self, category: str) -> KeypointDetector:
        """The category's keypoint network, loaded on first use."""
        with self._lock:
            if category not in self._detectors:
                self._detectors[category] = self._load(category)
            return self._detectors[category]

    def _completer(self, category: str) -> ShapeCompleter:
        with self._lock:
            if category not in self._completers:
                path = self.weights_dir / f"{category}_shape.pt"
                if category not in GRIDS or not path.exists():
                    raise KpamError(ErrorCode.INVALID_FIELD, f"no shape-completion weights for {category!r} at {path} "
                                                             f"(categories with a grid: {sorted(GRIDS)}): `kpam train shape`")
                self._completers[category] = ShapeCompleter(category, path)
            return self._completers[category]

    def _load(self, category: str) -> KeypointDetector:
        keypoint_names = list(get_category(category).keypoint_names)
        path = self.weights_dir / f"{category}.pt"
        if not path.exists():
            raise KpamError(ErrorCode.INVALID_FIELD, f"no keypoint weights for {category!r} at {path}: train them with "
                                                     f"`kpam train keypoints --category {category} --out {path}`")
        detector = KeypointDetector.load(path)
        if detector.category != category or detector.keypoint_names != keypoint_names:
            raise KpamError(ErrorCode.INVALID_FIELD, f"{path} holds {detector.category!r} keypoints {detector.keypoint_names}, "
                                                     f"not {category!r} {keypoint_names}: retrain with `kpam train keypoints --category {category}`")
        return detector
