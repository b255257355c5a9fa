"""The 6-DoF pose baseline of thesis 3.4: a category template fitted rigidly to the observed cloud.

The template is the category's nominal instance (every sampled parameter at the middle of its range) in its
own object frame T (M for mugs, S for shoes). ``fit_template`` aligns the template's keypoints to the
detected ones (Kabsch, rigid, no scale), then refines by point-to-point ICP (``trimesh.registration.icp``)
of the observed cloud to the template's surface cloud: a single view sees part of the surface, so the
observed points are matched to the template and not the other way round, and observed points farther
than OUTLIER_DISTANCE from the template are dropped, round after round, until the inliers stop changing.
The fitted template's keypoints stand in for the detected ones in ``--method pose``: kPAM then moves the
template to where the task wants it and the object follows rigidly, which is a pose target.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from common.errors import ErrorCode, KpamError
from common.geometry import apply, inv
from common.objects import mug, shoe
from common.objects.registry import get_category

TEMPLATE_POINTS = 20_000  # surface samples of a template (about 1.8 mm apart on the mug)
TEMPLATE_SEED = 0
MAX_OBSERVED_POINTS = 2_000  # observed points used by the fit, a seeded random subset beyond this
OUTLIER_DISTANCE = 0.015  # [m] observed points farther from the fitted template are outliers
MAX_ROUNDS = 10  # of outlier rejection then ICP
ICP_ITERATIONS = 30  # per round
ICP_COST_TOL = 1e-10  # [m^2] change of the mean squared distance that ends a round's ICP
SURFACES = {"mug": mug.mug_trimesh, "shoe": shoe.shoe_trimesh}  # category -> params -> surface in its frame


class _MidRange:
    """Stands in for ``np.random.Generator`` in a category's ``sample_params``: every draw is the middle of
    its range (``random()`` is 0.5, so a mug gets a regular handle), and permutations keep the order."""

    def uniform(self, low: float, high: float) -> float:
        return 0.5 * (low + high)

    def random(self) -> float:
        return 0.5

    def permutation(self, x):
        return np.asarray(x)


@dataclass(frozen=True)
class Template:
    """A category's nominal instance, in its object frame T."""

    category: str
    params: object  # the category's params dataclass
    keypoints_T: dict[str, np.ndarray]  # [m]
    points_T: np.ndarray  # (TEMPLATE_POINTS, 3) [m] on the surface
    tree_T: cKDTree  # over points_T
    mesh_T: trimesh.Trimesh  # its surface


@dataclass(frozen=True)
class TemplateFit:
    """A template fitted to one observed cloud."""

    X_WT: np.ndarray  # (4, 4) the template in W
    keypoints_W: dict[str, np.ndarray]  # the template's keypoints mapped by X_WT [m]
    rmse: float  # [m] RMS distance of the inlier observed points to the template's surface cloud
    fitness: float  # [-] fraction of the observed points that are inliers
    iterations: int  # rounds of outlier rejection then ICP


@lru_cache(maxsize=None)
def template(category: str) -> Template:
    """The cached template of ``category`` (an unknown one is INVALID_FIELD)."""
    cat = get_category(category)
    params = cat.sample_params(_MidRange())
    mesh_T = SURFACES[category](params)
    points_T, _ = trimesh.sample.sample_surface(mesh_T, TEMPLATE_POINTS, seed=TEMPLATE_SEED)
    return Template(category, params, cat.keypoints(params), points_T, cKDTree(points_T), mesh_T)


def keypoint_pose(tmpl: Template, keypoints_W: dict[str, np.ndarray]) -> np.ndarray:
    """X_WT that best aligns the template's keypoints to ``keypoints_W`` (Kabsch: rigid, no scale)."""
    missing = sorted(set(tmpl.keypoints_T) - set(keypoints_W))
    if missing:
        raise KpamError(ErrorCode.INVALID_FIELD, f"keypoints_W: missing {missing} of the {tmpl.category} template")
    names = list(tmpl.keypoints_T)
    p_T = np.stack([tmpl.keypoints_T[k] for k in names])
    p_W = np.stack([np.asarray(keypoints_W[k], float) for k in names])
    X_WT, _, _ = trimesh.registration.procrustes(p_T, p_W, reflection=False, scale=False)
    return X_WT


def fit_template(category: str, points_W: np.ndarray, keypoints_W: dict[str, np.ndarray], seed: int = 0) -> TemplateFit:
    """The category template fitted to the observed cloud ``points_W`` (N, 3) [m], from ``keypoint_pose``.

    Deterministic given ``seed``, which picks the subset of a cloud over MAX_OBSERVED_POINTS. Fewer than
    3 observed points near the template, at the keypoint pose or later, is UNREACHABLE."""
    tmpl = template(category)
    X_TW = inv(keypoint_pose(tmpl, keypoints_W))
    p_W = np.asarray(points_W, float)
    if len(p_W) > MAX_OBSERVED_POINTS:
        p_W = p_W[np.random.default_rng(seed).choice(len(p_W), MAX_OBSERVED_POINTS, replace=False)]
    d, _ = tmpl.tree_T.query(apply(X_TW, p_W))  # [m]
    for iterations in range(1, MAX_ROUNDS + 1):
        inliers = d < OUTLIER_DISTANCE
        if inliers.sum() < 3:
            raise KpamError(ErrorCode.UNREACHABLE, f"{inliers.sum()} of {len(p_W)} observed points within "
                            f"{OUTLIER_DISTANCE} m of the {category} template")
        X_TW, _, _ = trimesh.registration.icp(p_W[inliers], tmpl.points_T, initial=X_TW, threshold=ICP_COST_TOL,
                                              max_iterations=ICP_ITERATIONS, reflection=False, scale=False)
        d, _ = tmpl.tree_T.query(apply(X_TW, p_W))
        if np.array_equal(d < OUTLIER_DISTANCE, inliers):
            break
    X_WT = inv(X_TW)
    inliers = d < OUTLIER_DISTANCE
    return TemplateFit(X_WT, {k: apply(X_WT, p_T) for k, p_T in tmpl.keypoints_T.items()},
                       float(np.sqrt(np.mean(d[inliers] ** 2))), float(inliers.mean()), iterations)
