"""Geometric instance segmentation of the object in front of the camera, from depth and calibration only.

The thesis uses Mask R-CNN (3.3.2, app. A.2); this is the geometric baseline its data pipeline
implies (app. A.1.1: crop what is above the table):
1. back-project the pixels with depth into world points;
2. fit the support plane with RANSAC among planes whose normal is within ``max_tilt_deg`` of world
   up (gravity is known from X_WC; the plane's height is not assumed), refined by least squares on
   its inliers, its normal turned towards the camera;
3. keep the points more than ``min_height`` above it (and below ``max_height``), less those on
   raised support surfaces (a shelf's top: a level patch at least ``min_support_height`` above the
   plane, covering ``min_support_area`` with a filled outline, that runs out of the image: the
   camera is aimed at the object, not at a fixture beside it);
4. cluster them with DBSCAN in 3D;
5. the target is the cluster whose pixel centroid is nearest the image centre (the caller aims the
   camera at the object it wants), among clusters of at least ``min_cluster_pixels``, with the
   clusters within ``merge_distance`` of it (parts of the same object split by missing depth);
6. complete its mask: the sensor returns no depth on the object's silhouette edges, rims and grazing
   sides, and a mug's inside bottom lies within ``min_height`` of the table, so the mask is closed
   over nearby missing-depth pixels and its holes are filled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from common.camera import depth_points_W

UP_W = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class SegmentationParams:
    plane_tol: float = 0.006  # [m] RANSAC inlier distance (depth steps are ~5 mm at 0.65 m and 160 px wide)
    max_tilt_deg: float = 30.0  # [deg] between the support plane's normal and world up
    ransac_iters: int = 200
    ransac_points: int = 3000  # points subsampled for RANSAC
    min_height: float = 0.008  # [m] above the plane for an object point
    max_height: float = 0.4  # [m]
    cluster_eps: float = 0.015  # [m] DBSCAN neighbourhood
    cluster_min_samples: int = 4
    min_cluster_pixels: int = 15
    merge_distance: float = 0.03  # [m] clusters this near the target's are parts of it (a rim broken by missing depth)
    fill_radius_px: int = 2  # missing-depth pixels this close to the cluster may join its mask
    min_support_height: float = 0.04  # [m] a raised support surface is at least this high (a shoe's insole is lower)
    min_support_area: float = 0.01  # [m^2] of surface its points cover (a mug's rim or a ridge along a lying body cover less)
    min_support_fill: float = 0.6  # of the area within its outline (a ring of rim points fills little)
    support_peaks: int = 3  # heights tried, the most populated first
    support_border: float = 0.03  # a support surface reaches this fraction of the image's size from its edge (edges lose depth)
    object_voxel: float = 0.005  # [m] the points above the plane are clustered on voxels this size (each weighted by its points)
    support_voxel: float = 0.005  # [m] a level patch is clustered on voxels this size (a shelf's top: 10k points at 320x240)


@dataclass(frozen=True)
class Plane:
    """Points p with n . p + d = 0; n (3,) unit, towards the camera."""

    n: np.ndarray
    d: float

    def height(self, p_W: np.ndarray) -> np.ndarray:
        """Signed distance [m] of points (N, 3) above the plane."""
        return p_W @ self.n + self.d


@dataclass(frozen=True)
class Segmentation:
    mask: np.ndarray  # (H, W) uint8, 1 = the target; all zero when nothing stands on the plane
    plane: Plane
    n_clusters: int


def fit_support_plane(p_W: np.ndarray, camera_W: np.ndarray, params: SegmentationParams, seed: int = 0) -> Plane:
    """The near-horizontal plane with the most inliers (RANSAC), refined on them by least squares."""
    if len(p_W) < 3:
        raise ValueError(f"{len(p_W)} points with depth: the support plane needs at least 3 (is the camera too near or too far?)")
    rng = np.random.default_rng(seed)
    sample = p_W[rng.choice(len(p_W), min(len(p_W), params.ransac_points), replace=False)]
    triples = sample[rng.integers(0, len(sample), (params.ransac_iters, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    ok = norms > 1e-12
    normals = normals[ok] / norms[ok, None]
    offsets = -np.einsum("ij,ij->i", normals, triples[ok, 0])
    level = np.abs(normals @ UP_W) >= np.cos(np.radians(params.max_tilt_deg))
    if not level.any():
        raise ValueError("no near-horizontal plane in view: point the camera at the table")
    normals, offsets = normals[level], offsets[level]
    distances = sample @ normals.T  # (points, candidates), in place from here on
    distances += offsets
    inliers = np.abs(distances, out=distances) < params.plane_tol
    best = int(np.argmax(inliers.sum(axis=0)))
    on_plane = sample[inliers[:, best]]
    centroid = on_plane.mean(axis=0)
    n = np.linalg.svd(on_plane - centroid, full_matrices=False)[2][2]
    if n @ (camera_W - centroid) < 0.0:
        n = -n
    return Plane(n, float(-n @ centroid))


def segment_target(depth: np.ndarray, K: np.ndarray, X_WC: np.ndarray, params: SegmentationParams = SegmentationParams(),
                   seed: int = 0) -> Segmentation:
    """The mask of the object nearest the image centre, from a depth image [m] (0 = missing), K and X_WC."""
    p_W, pixels = depth_points_W(depth, K, X_WC)
    plane = fit_support_plane(p_W, X_WC[:3, 3], params, seed)
    height = plane.height(p_W)
    above = (height > params.min_height) & (height < params.max_height)
    above[above] = ~raised_supports(p_W[above], pixels[above], depth, K, X_WC[:3, 3], plane, params)
    mask = np.zeros(depth.shape, dtype=np.uint8)
    if above.sum() < params.min_cluster_pixels:
        return Segmentation(mask, plane, 0)
    labels = _voxel_dbscan(p_W[above], params.object_voxel, params.cluster_eps, params.cluster_min_samples)
    pixels, points = pixels[above], p_W[above]
    centre = (np.array(depth.shape) - 1) / 2.0
    sizes = np.bincount(labels[labels >= 0]) if (labels >= 0).any() else np.zeros(0, dtype=int)
    clusters = [labels == c for c in np.flatnonzero(sizes >= params.min_cluster_pixels)]
    if not clusters:
        return Segmentation(mask, plane, 0)
    target = min(clusters, key=lambda c: np.linalg.norm(pixels[c].mean(axis=0) - centre))
    near_target = cKDTree(points[target])
    parts = [c for c in clusters if near_target.query(points[c], k=1, distance_upper_bound=params.merge_distance)[0].min()
             <= params.merge_distance]
    for c in parts:
        mask[pixels[c, 0], pixels[c, 1]] = 1
    mask = complete_mask(mask, depth == 0.0, params.fill_radius_px)
    return Segmentation(mask, plane, len(clusters))


def raised_supports(p_W: np.ndarray, pixels: np.ndarray, depth: np.ndarray, K: np.ndarray, camera_W: np.ndarray,
                    plane: Plane, params: SegmentationParams) -> np.ndarray:
    """(N,) bool: which of the points p_W (at ``pixels`` of ``depth``) lie on raised level surfaces.
    At each of the most populated heights above ``min_support_height`` (bins of plane_tol), the
    points within plane_tol of it are split into DBSCAN components; a component is a support surface
    where it reaches the image's border, the surface its points cover (each pixel's footprint,
    z² / (fx fy) / cos of the incidence) reaches min_support_area, and that fills min_support_fill
    of its outline (convex hull in the plane)."""
    out = np.zeros(len(p_W), dtype=bool)
    height = plane.height(p_W)
    z_C = depth[pixels[:, 0], pixels[:, 1]]
    edge = params.support_border * np.array(depth.shape)  # [px] rows, cols
    at_border = np.any((pixels < edge) | (pixels >= np.array(depth.shape) - edge), axis=1)
    raised = np.flatnonzero(height >= params.min_support_height)
    if len(raised) < params.min_cluster_pixels:
        return out
    bins = np.floor(height[raised] / params.plane_tol).astype(int)
    values, counts = np.unique(bins, return_counts=True)
    rays = (p_W - camera_W) / np.linalg.norm(p_W - camera_W, axis=1, keepdims=True)
    footprint = z_C**2 / (K[0, 0] * K[1, 1]) / np.maximum(np.abs(rays @ plane.n), 0.1)  # [m^2] per pixel
    e1 = np.linalg.svd(plane.n[None])[2][1]  # a basis of the plane
    e2 = np.cross(plane.n, e1)
    for b in values[np.argsort(counts)[::-1][:params.support_peaks]]:
        level = raised[np.abs(height[raised] - (b + 0.5) * params.plane_tol) <= params.plane_tol]
        if (len(level) < params.min_cluster_pixels or not at_border[level].any()
                or footprint[level].sum() < params.min_support_area):
            continue  # no component of it can reach the border or cover the area: no need to cluster
        labels = _voxel_dbscan(p_W[level], params.support_voxel, params.cluster_eps, params.cluster_min_samples)
        for c in np.unique(labels[labels >= 0]):
            part = level[labels == c]
            covered = float(footprint[part].sum())
            if covered < params.min_support_area or not at_border[part].any():
                continue
            uv = np.column_stack([p_W[part] @ e1, p_W[part] @ e2])
            try:
                outline = ConvexHull(uv).volume  # [m^2] a 2-D hull's volume is its area
            except QhullError:  # collinear
                continue
            if covered >= params.min_support_fill * outline:
                out[part] = True
    return out


def _voxel_dbscan(points: np.ndarray, voxel: float, eps: float, min_samples: int) -> np.ndarray:
    """DBSCAN labels (N,) of points (N, 3) clustered by their voxels' centroids, each weighted by its points:
    a dense patch's pairs within eps drop by about (voxel / spacing)^4 (~10x at 5 mm on a 2-3 mm grid)."""
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]  # row-major: sorts as the rows (x, y, z) do
    _, voxel_of, weight = np.unique(key, return_inverse=True, return_counts=True)
    centroids = np.column_stack([np.bincount(voxel_of, points[:, k]) for k in range(3)]) / weight[:, None]
    return dbscan(centroids, eps, min_samples, weight)[voxel_of]


def dbscan(points: np.ndarray, eps: float, min_samples: int, weight: np.ndarray | None = None) -> np.ndarray:
    """DBSCAN labels (N,) of points (N, 3) (-1: noise), the same as scikit-learn's ``DBSCAN(eps,
    min_samples).fit_predict`` (clusters numbered by their first core point; a border point joins the
    first-numbered cluster it neighbours), from one k-d tree pair query. ``weight`` (N,): each point counts
    as this many samples (scikit-learn's ``sample_weight``; default 1)."""
    n = len(points)
    weight = np.ones(n) if weight is None else np.asarray(weight, float)
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray")  # distance <= eps, as scikit-learn's
    mass = weight + np.bincount(pairs[:, 0], weight[pairs[:, 1]], n) + np.bincount(pairs[:, 1], weight[pairs[:, 0]], n)
    core = mass >= min_samples  # a point counts itself
    linked = pairs[core[pairs[:, 0]] & core[pairs[:, 1]]]
    graph = coo_matrix((np.ones(len(linked), dtype=np.int8), (linked[:, 0], linked[:, 1])), shape=(n, n))
    component = connected_components(graph, directed=False)[1]
    core_index = np.flatnonzero(core)
    found, first = np.unique(component[core_index], return_index=True)  # first: each component's lowest core point
    rank = np.empty(component.max() + 1 if n else 0, dtype=int)
    rank[found[np.argsort(first)]] = np.arange(len(found))
    labels = np.full(n, -1)
    labels[core_index] = rank[component[core_index]]
    border = np.full(n, np.iinfo(int).max)
    for a, b in ((0, 1), (1, 0)):  # a core point's non-core neighbours
        edge = pairs[core[pairs[:, a]] & ~core[pairs[:, b]]]
        np.minimum.at(border, edge[:, b], labels[edge[:, a]])
    reached = border < np.iinfo(int).max
    labels[reached] = border[reached]
    return labels


def complete_mask(mask: np.ndarray, missing: np.ndarray, radius_px: int) -> np.ndarray:
    """The mask with the missing-depth pixels within radius_px of it, closed, holes filled.

    Computed on the mask's bounding box grown by 3 radius_px + 1 (clipped to the image): the dilation and the
    closing reach 2 radius_px beyond the mask, so the box's rim stays background unless it is the image's border,
    and the result is the whole image's."""
    out = np.zeros(mask.shape, np.uint8)
    rows, cols = np.nonzero(mask)
    if not len(rows):
        return out
    margin = 3 * radius_px + 1
    box = (slice(max(rows.min() - margin, 0), rows.max() + margin + 1), slice(max(cols.min() - margin, 0), cols.max() + margin + 1))
    disk = _disk(radius_px)
    grown = mask[box].astype(bool) | (missing[box] & ndimage.binary_dilation(mask[box], disk))
    closed = ndimage.binary_closing(grown, disk, border_value=0) | grown
    out[box] = ndimage.binary_fill_holes(closed)
    return out


def _disk(radius_px: int) -> np.ndarray:
    r = np.arange(-radius_px, radius_px + 1)
    return (r[:, None] ** 2 + r[None, :] ** 2) <= radius_px ** 2


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two masks (1 when both are empty)."""
    a, b = a.astype(bool), b.astype(bool)
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
