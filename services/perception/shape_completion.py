"""Shape completion (kPAM-SC, thesis sec. 4.2): an object's partial cloud, in the frame its keypoints
define, to a dense occupancy grid of the whole object, and that to a closed triangle mesh in W.

- The keypoint frame K (``keypoint_frame``): for a mug, origin at ``bottom_center``, +z towards
  ``top_center``, +x towards ``handle_center`` (perpendicular to z); for a shoe, at ``heel_bottom``, +z towards
  ``heel_top``, +x towards ``toe``.
  Completion is category-level: in K, every instance sits the same way up whatever its pose.
- The grid (``GRIDS``): cubic voxels (``Grid.pitch`` [m]) over a box in K that holds every instance of the category.
- The network (``ShapeNet``): a small 3D U-Net, partial occupancy in, occupancy logits out (the
  thesis's ShapeHD predicts voxels from depth too; with the keypoints fixing the frame, a voxel input
  keeps the network small enough for these CPUs).
- The mesh: marching cubes (scikit-image) of the predicted occupancy at 0.5, Taubin-smoothed and simplified for
  collision to at most ``COLLISION_FACES`` faces (trimesh's quadric decimation), closed because the grid is padded
  with empty voxels, moved to W.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.ndimage
from scipy.spatial import cKDTree
import torch
import trimesh
from skimage.measure import marching_cubes
from torch import nn

from common.geometry import apply, inv, make_X
from common.messages import TriangleMesh
from common.objects.mug import mug_trimesh
from common.objects.shoe import shoe_trimesh
from common.objects.registry import get_category

WEIGHTS_DIR = Path(__file__).parent / "weights"
SMOOTHING_ITERATIONS = 5  # Taubin passes over the marching-cubes mesh (removes the voxel steps, keeps the volume)
COLLISION_FACES = 3000  # the completed mesh's most faces (a mug's marching cubes give 4.6k-8.7k, a shoe's 3.4k-5.9k)
DECIMATION_AGGRESSION = 3  # fast-simplification's 0-10 (default 7, which opened 2 of 6 completed val mugs at 3000 faces)
SURFACE_SAMPLES = 80_000  # random points on a true mesh that mark its shell's voxels (a target; 40 ms a mug)
CHAMFER_SAMPLES = 10_000  # surface points per mesh for the Chamfer distance


@dataclass(frozen=True)
class Grid:
    """A box of voxels in K: the corner of voxel (0, 0, 0), the voxel counts along x, y, z and the voxels' side."""

    lo: tuple[float, float, float]  # [m]
    shape: tuple[int, int, int]
    pitch: float = 0.005  # [m]

    def index(self, points_K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The voxel index (N, 3) of each point, and which points fall inside the box."""
        ijk = np.floor((points_K - np.array(self.lo)) / self.pitch).astype(int)
        inside = np.all((ijk >= 0) & (ijk < np.array(self.shape)), axis=1)
        return ijk, inside

    def occupancy(self, points_K: np.ndarray) -> np.ndarray:
        """(X, Y, Z) float32: 1 where a voxel holds a point."""
        ijk, inside = self.index(points_K)
        grid = np.zeros(self.shape, np.float32)
        grid[tuple(ijk[inside].T)] = 1.0
        return grid


# per category, a box that holds every instance in K with a voxel to spare (sides divisible by 4: the network's levels)
# (mugs: outer radius <= 5.75 cm, handle out to 11 cm, height <= 12 cm; shoes: up to 32 cm long, 11 cm wide and
# 18.4 cm from the sole to the collar, in 8 mm voxels: 25k voxels, a mug's 37k)
GRIDS = {"mug": Grid((-0.075, -0.07, -0.015), (44, 28, 30)), "shoe": Grid((-0.016, -0.08, -0.016), (44, 20, 28), 0.008)}
# how K is made from the keypoints: (origin, the keypoint +z points to, the keypoint +x points towards)
FRAME_KEYPOINTS = {"mug": ("bottom_center", "top_center", "handle_center"), "shoe": ("heel_bottom", "heel_top", "toe")}


TRUE_MESHES = {"mug": mug_trimesh, "shoe": shoe_trimesh}  # category -> its parameters -> the instance's mesh in O (the
# labels): a mug's is closed (its occupancy filled), a shoe's open at the collar (its occupancy the shell and the sole)


def instance_mesh_O(category: str, instance_seed: int) -> trimesh.Trimesh:
    """An instance's true mesh in its object frame O."""
    return TRUE_MESHES[category](get_category(category).sample_params(np.random.default_rng(instance_seed)))


def instance_mesh_K(category: str, instance_seed: int) -> trimesh.Trimesh:
    """An instance's true mesh in its keypoint frame."""
    cat = get_category(category)
    X_OK = keypoint_frame(category, cat.keypoints(cat.sample_params(np.random.default_rng(instance_seed))))
    return instance_mesh_O(category, instance_seed).apply_transform(inv(X_OK))


def keypoint_frame(category: str, keypoints: dict[str, np.ndarray]) -> np.ndarray:
    """X_?K: the keypoint frame in the frame the keypoints are given in."""
    origin, up, forward = (np.asarray(keypoints[k], float) for k in FRAME_KEYPOINTS[category])
    z = up - origin
    z /= np.linalg.norm(z)
    x = forward - origin
    x -= (x @ z) * z
    x /= np.linalg.norm(x)
    return make_X(np.column_stack([x, np.cross(z, x), z]), origin)


def target_occupancy(category: str, mesh_K: trimesh.Trimesh, seed: int = 0) -> np.ndarray:
    """The true occupancy of a closed mesh given in K: every voxel its surface passes through, and every voxel
    its surface encloses."""
    points, _ = trimesh.sample.sample_surface(mesh_K, SURFACE_SAMPLES, seed=seed)
    shell = GRIDS[category].occupancy(np.asarray(points)) > 0
    return scipy.ndimage.binary_fill_holes(shell).astype(np.float32)


class ShapeNet(nn.Module):
    """A 3D U-Net over a grid: (B, 1, X, Y, Z) partial occupancy -> (B, 1, X, Y, Z) occupancy logits, for any
    grid whose sides divide by 4. Its convolutions run at half and quarter resolution; at full resolution
    one convolution joins the upsampled features with the input (what was seen stays sharp)."""

    def __init__(self, width: int = 8):
        super().__init__()
        w = width

        def block(c_in, c_out, stride=1):
            return nn.Sequential(nn.Conv3d(c_in, c_out, 3, stride, 1), nn.BatchNorm3d(c_out), nn.ReLU(inplace=True))

        self.enc2 = nn.Sequential(block(1, 2 * w, 2), block(2 * w, 2 * w))
        self.enc3 = nn.Sequential(block(2 * w, 4 * w, 2), block(4 * w, 4 * w), block(4 * w, 4 * w))
        self.up2 = nn.ConvTranspose3d(4 * w, 2 * w, 2, 2)
        self.dec2 = block(4 * w, 2 * w)
        self.up1 = nn.ConvTranspose3d(2 * w, w, 2, 2)
        self.dec1 = nn.Sequential(block(w + 1, w), nn.Conv3d(w, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e2 = self.enc2(x)
        e3 = self.enc3(e2)
        d2 = self.dec2(torch.cat([self.up2(e3), e2], 1))
        return self.dec1(torch.cat([self.up1(d2), x], 1))


def padded_shape(grid: Grid) -> tuple[int, int, int]:
    """The grid's sides rounded up to multiples of 4 (the network's two halvings)."""
    return tuple(int(np.ceil(n / 4) * 4) for n in grid.shape)


def network_input(grid: Grid, occupancy: np.ndarray) -> np.ndarray:
    """(X', Y', Z') the partial occupancy zero-padded to ``padded_shape``."""
    out = np.zeros(padded_shape(grid), np.float32)
    out[: grid.shape[0], : grid.shape[1], : grid.shape[2]] = occupancy
    return out


class ShapeCompleter:
    """The trained network of one category: a partial cloud in W and the keypoints to the completed mesh in W."""

    def __init__(self, category: str, weights: Path | None = None):
        self.category, self.grid = category, GRIDS[category]
        state = torch.load(weights or WEIGHTS_DIR / f"{category}_shape.pt", map_location="cpu", weights_only=True)
        self.net = ShapeNet(state["width"])
        self.net.load_state_dict(state["model"])
        self.net.eval()

    def occupancy(self, points_W: np.ndarray, keypoints_W: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """(probability of occupancy per voxel (X, Y, Z), X_WK)."""
        X_WK = keypoint_frame(self.category, keypoints_W)
        x = torch.from_numpy(network_input(self.grid, self.grid.occupancy(apply(inv(X_WK), points_W))))[None, None]
        with torch.no_grad():
            p = torch.sigmoid(self.net(x))[0, 0].numpy()
        nx, ny, nz = self.grid.shape
        return p[:nx, :ny, :nz], X_WK

    def complete(self, points_W: np.ndarray, keypoints_W: dict[str, np.ndarray]) -> TriangleMesh:
        """The completed object as a closed mesh in W."""
        p, X_WK = self.occupancy(points_W, keypoints_W)
        return occupancy_mesh(self.grid, p, X_WK)


def occupancy_mesh(grid: Grid, probability: np.ndarray, X_WK: np.ndarray) -> TriangleMesh:
    """The 0.5 level set of a voxel grid in K as a closed, smoothed, simplified mesh in W (empty voxels pad the grid so that the
    surface closes at its border). A grid with nothing occupied has no mesh: ValueError."""
    if probability.max() < 0.5:
        raise ValueError("no voxel is occupied: nothing to mesh")
    padded = np.pad(probability, 1)
    verts, faces, _, _ = marching_cubes(padded, 0.5, spacing=(grid.pitch,) * 3)
    # voxel i's centre is at lo + (i + 0.5) pitch; padding shifted the indices by one
    mesh = trimesh.Trimesh(verts + np.array(grid.lo) - 0.5 * grid.pitch, faces)
    mesh.invert()  # scikit-image winds its faces inwards
    trimesh.smoothing.filter_taubin(mesh, iterations=SMOOTHING_ITERATIONS)
    mesh = _simplified(mesh).apply_transform(X_WK)
    return TriangleMesh(np.asarray(mesh.vertices), np.asarray(mesh.faces, np.int64))


def _simplified(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """``mesh`` decimated to COLLISION_FACES, or as it is where it is that small already or decimating opens it."""
    if len(mesh.faces) <= COLLISION_FACES:
        return mesh
    fewer = mesh.simplify_quadric_decimation(face_count=COLLISION_FACES, aggression=DECIMATION_AGGRESSION)
    return fewer if fewer.is_watertight else mesh


def chamfer_mm(a: trimesh.Trimesh, b: trimesh.Trimesh, seed: int = 0) -> float:
    """[mm] the symmetric Chamfer distance: the mean of both directions' mean nearest-surface distance."""
    pa, _ = trimesh.sample.sample_surface_even(a, CHAMFER_SAMPLES, seed=seed)
    pb, _ = trimesh.sample.sample_surface_even(b, CHAMFER_SAMPLES, seed=seed + 1)
    return 500.0 * (cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean())


def iou(pred: np.ndarray, truth: np.ndarray) -> float:
    return float((pred & truth).sum() / max((pred | truth).sum(), 1))


def cloud_to_surface_mm(points: np.ndarray, mesh: trimesh.Trimesh) -> tuple[float, float]:
    """[mm] a cloud's accuracy (its points' mean distance to the mesh's surface) and completeness (the surface's mean
    distance to the cloud), on CHAMFER_SAMPLES even surface samples."""
    surface, _ = trimesh.sample.sample_surface_even(mesh, CHAMFER_SAMPLES, seed=0)
    return 1e3 * float(cKDTree(surface).query(points)[0].mean()), 1e3 * float(cKDTree(points).query(surface)[0].mean())
