"""Self-labelled RGB-D data from randomised wrist-camera views: ``kpam data`` (thesis 3.3.2, app. A.1).

The thesis labels keypoints once per reconstructed scene and projects them into ~400 wrist-camera
frames; here the simulator's ground truth plays the annotation. Each scene (from a scene seed):
- the target object: an instance of the split (``common.objects.splits``), a texture, a position
  and yaw on the table, for mugs lying on its side with LYING_PROBABILITY or ``--lying-fraction``
  (dropped, then settled physically for SETTLE_STEPS);
- a distractor mug (another instance of the split) with DISTRACTOR_PROBABILITY;
- the lighting (headlight ambient/diffuse, key light);
- VIEWS_PER_SCENE wrist-camera views: a look-at camera pose around the object, the gripper pose
  that carries it (IK with ``IkSolver``) and the arm set there kinematically (nothing is grasped,
  so data generation may teleport the arm). Views whose arm touches anything, that IK cannot
  reach or that see too little of the target are drawn again.
Images carry the simulator's sensor noise; labels come from the truth (format: docs/data_format.md).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import common  # noqa: F401  (first: it sets MUJOCO_GL before mujoco loads, for `python -m` entry points)
import mujoco
import numpy as np
from tqdm import tqdm

from common.errors import ErrorCode, KpamError
from common.geometry import inv, make_X, rot_axis_angle
from common.messages import (
    ControlMode,
    ObjectSpec,
    RenderRequest,
    ResetRequest,
    SceneSpec,
    SegmentationRequest,
    StepRequest,
)
from common.objects.registry import get_category
from common.objects.splits import SPLITS, draw_instance_seed
from common.robot.model import Q_HOME, TCP_SITE, WRIST_CAMERA
from common.scenes import look_at, object_region, on_its_side, tabletop_fixtures
from common.camera import in_image, project
from services.planner.ik import IkSolver
from services.simulator.core import SimulatorCore
from services.simulator.scene_builder import R_CV_TO_MJ
from services.simulator.world import World

FORMAT_VERSION = 1
SHARD_SIZE = 64  # images per shard file
DEFAULT_SIZE = (160, 120)  # [px] width, height
TARGET, DISTRACTOR = "target", "distractor"  # object names; the target is first (segmentation id 1)
WORLD_ID = "datagen"

VIEWS_PER_SCENE = 4
# The Carmine returns no depth nearer than 0.35 m (sensor_noise.z_range): views from 25-35 cm would
# show the object with no depth at all, so the nearest view keeps the mug's near side at ~0.35 m.
VIEW_DISTANCE = (0.40, 0.65)  # [m] camera to the aim point (the target's keypoint centroid + jitter)
VIEW_ELEVATION_DEG = (30.0, 80.0)  # [deg] of the camera above the aim point's horizontal
VIEW_AZIMUTH_DEG = 100.0  # [deg] either side of the direction from the object towards the robot base
VIEW_ROLL_DEG = 90.0  # [deg] either way about the optical axis
AIM_JITTER = 0.03  # [m] per axis: the target is near, not at, the image centre
MAX_VIEW_TRIES = 40  # camera poses drawn per view before giving up on the scene
MIN_TARGET_FRACTION = 0.01  # [-] of the image the target must cover in a view
IK_RESTARTS = 4

LYING_PROBABILITY = {"mug": 0.35}  # categories not listed are always upright
SETTLE_STEPS = 600  # physics steps (1.2 s) before any view: lying mugs roll to rest
DISTRACTOR_PROBABILITY = 0.5
DISTRACTOR_CATEGORY = "mug"
DISTRACTOR_REGION_X = (0.36, 0.72)  # [m] (the fixtures stay clear: shelf edge y = -0.22, bin x = 0.75)
DISTRACTOR_REGION_Y = (-0.2, 0.2)  # [m]
MIN_SEPARATION = 0.22  # [m] between target and distractor frames: two mugs with handles never touch
OCCLUSION_TOL = 0.01  # [m] a keypoint is occluded when the clean depth at its pixel is nearer by more

HEADLIGHT_AMBIENT = (0.15, 0.5)  # per scene, grey
HEADLIGHT_DIFFUSE = (0.2, 0.6)
KEY_LIGHT_DIFFUSE = (0.3, 1.0)


@dataclass(frozen=True)
class SceneDraw:
    """What one scene seed drew."""

    scene_seed: int
    instance_seed: int  # of the target
    spec: SceneSpec
    lying: bool
    distractor: bool
    headlight: tuple[float, float]  # ambient, diffuse (grey levels)
    key_light: float  # diffuse (grey level)


@dataclass(frozen=True)
class Sample:
    """One labelled view (arrays as in docs/data_format.md) and how it was made."""

    rgb: np.ndarray  # (H, W, 3) uint8, noisy
    depth: np.ndarray  # (H, W) float32 [m], noisy, 0 = missing
    mask: np.ndarray  # (H, W) uint8, 1 = the target
    K: np.ndarray  # (3, 3) [px]
    X_WC: np.ndarray  # (4, 4)
    keypoints_W: np.ndarray  # (k, 3) [m]
    keypoints_uvz: np.ndarray  # (k, 3) [px, px, m]
    in_view: np.ndarray  # (k,) bool
    occluded: np.ndarray  # (k,) bool
    scene: SceneDraw
    q_arm: np.ndarray  # (7,) [rad] the arm's configuration in this view


def lying_probability(category: str, fraction: float | None = None) -> float:
    """The probability a scene's target lies on its side: ``fraction`` (None: the category's
    LYING_PROBABILITY); INVALID_FIELD for an unknown category, outside [0, 1] or above 0 for a category
    that never lies."""
    get_category(category)
    default = LYING_PROBABILITY.get(category, 0.0)
    if fraction is None:
        return default
    if not 0.0 <= fraction <= 1.0:  # also refuses NaN
        raise KpamError(ErrorCode.INVALID_FIELD, f"lying fraction {fraction}: a fraction in [0, 1]")
    if fraction > 0.0 and category not in LYING_PROBABILITY:
        raise KpamError(ErrorCode.INVALID_FIELD, f"lying fraction {fraction}: {category!r} objects are always upright "
                                                 f"(lying starts: {sorted(LYING_PROBABILITY)})")
    return fraction


def draw_scene(category: str, split: str, scene_seed: int, lying_fraction: float | None = None) -> SceneDraw:
    """The scene of ``scene_seed``: target (and maybe distractor) instances of ``split``, pose, lighting;
    the target lying with ``lying_probability(category, lying_fraction)``."""
    p_lying = lying_probability(category, lying_fraction)
    rng = np.random.default_rng([scene_seed, 0])
    region_x, region_y = object_region(category)
    instance_seed = draw_instance_seed(split, rng)
    p_WO = np.array([rng.uniform(*region_x), rng.uniform(*region_y), 0.0])
    X_WO = make_X(rot_axis_angle([0, 0, 1], rng.uniform(-np.pi, np.pi)), p_WO)
    lying = bool(rng.random() < p_lying)
    if lying:  # it falls to rest while settling
        X_WO = on_its_side(X_WO, rng.uniform(-np.pi, np.pi), category)
    objects = [ObjectSpec(TARGET, category, instance_seed, int(rng.integers(0, 2**62)), X_WO)]
    distractor = bool(rng.random() < DISTRACTOR_PROBABILITY)
    if distractor:
        p_WD = _separated_position(rng, p_WO)
        X_WD = make_X(rot_axis_angle([0, 0, 1], rng.uniform(-np.pi, np.pi)), p_WD)
        objects.append(ObjectSpec(DISTRACTOR, DISTRACTOR_CATEGORY, draw_instance_seed(split, rng), int(rng.integers(0, 2**62)), X_WD))
    headlight = (float(rng.uniform(*HEADLIGHT_AMBIENT)), float(rng.uniform(*HEADLIGHT_DIFFUSE)))
    spec = SceneSpec(tabletop_fixtures(), objects, [], q_init=Q_HOME.copy(), gripper_width_init=0.1)
    return SceneDraw(scene_seed, instance_seed, spec, lying, distractor, headlight, float(rng.uniform(*KEY_LIGHT_DIFFUSE)))


def _separated_position(rng: np.random.Generator, p_WO: np.ndarray) -> np.ndarray:
    """A table position in the distractor region at least MIN_SEPARATION from p_WO (rejection sampling)."""
    while True:
        p = np.array([rng.uniform(*DISTRACTOR_REGION_X), rng.uniform(*DISTRACTOR_REGION_Y), 0.0])
        if np.linalg.norm(p[:2] - p_WO[:2]) >= MIN_SEPARATION:
            return p


def set_arm_configuration(world: World, q: np.ndarray) -> None:
    """Teleport the arm to q [rad], at rest, with the servo reference there too, and update poses,
    cameras and contacts (mj_forward). Kinematic: no physics step runs, nothing else moves."""
    world.data.qpos[world.arm.qpos] = q
    world.data.qvel[world.arm.dof] = 0.0
    world.q_ref = np.array(q, dtype=float)
    mujoco.mj_forward(world.model, world.data)


def arm_in_contact(world: World) -> bool:
    """Whether any geom of the robot touches anything (after mj_forward)."""
    m, d = world.model, world.data
    robot = m.body_rootid[m.site_bodyid[m.site(TCP_SITE).id]]
    bodies = m.geom_bodyid[d.contact.geom[:d.ncon]] if d.ncon else np.zeros((0, 2), int)
    return bool(np.any(m.body_rootid[bodies] == robot))


def camera_in_gripper(world: World) -> np.ndarray:
    """X_GC: the wrist camera (CV convention) in the gripper frame, fixed by the robot model."""
    cam, tcp, d = world.model.camera(WRIST_CAMERA).id, world.model.site(TCP_SITE).id, world.data
    X_WG = make_X(d.site_xmat[tcp].reshape(3, 3), d.site_xpos[tcp])
    X_WC = make_X(d.cam_xmat[cam].reshape(3, 3) @ R_CV_TO_MJ, d.cam_xpos[cam])
    return inv(X_WG) @ X_WC


def draw_camera_pose(rng: np.random.Generator, aim_W: np.ndarray) -> np.ndarray:
    """X_WC of a camera looking at ``aim_W`` (+ jitter) from VIEW_DISTANCE, elevation and azimuth ranges, rolled."""
    jitter = rng.uniform(-AIM_JITTER, AIM_JITTER, 3)
    azimuth_deg = rng.uniform(-VIEW_AZIMUTH_DEG, VIEW_AZIMUTH_DEG)
    elevation_deg = rng.uniform(*VIEW_ELEVATION_DEG)
    return camera_pose(aim_W, jitter, rng.uniform(*VIEW_DISTANCE), elevation_deg, azimuth_deg,
                       rng.uniform(-VIEW_ROLL_DEG, VIEW_ROLL_DEG))


def camera_pose(aim_W: np.ndarray, jitter: np.ndarray, distance: float, elevation_deg: float, azimuth_deg: float,
                roll_deg: float) -> np.ndarray:
    """X_WC of a camera ``distance`` [m] from ``aim_W`` + ``jitter`` [m] and looking at it, ``elevation_deg`` above its
    horizontal, ``azimuth_deg`` from the direction towards the robot base, rolled ``roll_deg`` about its optical axis."""
    target = aim_W + jitter
    azimuth = np.arctan2(-aim_W[1], -aim_W[0]) + np.radians(azimuth_deg)
    elevation = np.radians(elevation_deg)
    direction = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    return look_at(target + distance * direction, target) @ make_X(rot_axis_angle([0, 0, 1], np.radians(roll_deg)))


class SceneRenderer:
    """Builds scenes in an in-process simulator and renders labelled wrist-camera views of them."""

    def __init__(self, width: int, height: int):
        self.width, self.height = width, height
        self.core = SimulatorCore()
        self.ik = IkSolver()

    def close(self) -> None:
        self.core.close()

    def samples(self, draw: SceneDraw, n_views: int) -> list[Sample]:
        """``n_views`` labelled views of the scene; KpamError UNREACHABLE if no valid view is found."""
        self.core.reset(ResetRequest(WORLD_ID, draw.spec, draw.scene_seed))
        world = self.core.world(WORLD_ID)
        self._light(world, draw)
        self.core.step(WORLD_ID, StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=SETTLE_STEPS))
        target = self.core.truth(WORLD_ID).objects[TARGET]
        names = get_category(target.category).keypoint_names
        keypoints_W = np.stack([target.keypoints_W[k] for k in names])
        X_GC = camera_in_gripper(world)
        rng = np.random.default_rng([draw.scene_seed, 1])
        q = Q_HOME
        out = []
        for _ in range(n_views):
            q, sample = self._view(world, draw, rng, keypoints_W, target.segmentation_id, X_GC, q)
            out.append(sample)
        return out

    def _view(self, world, draw, rng, keypoints_W, target_id, X_GC, q_seed) -> tuple[np.ndarray, Sample]:
        for _ in range(MAX_VIEW_TRIES):
            X_WG = draw_camera_pose(rng, keypoints_W.mean(axis=0)) @ inv(X_GC)
            try:
                q = self.ik.solve(X_WG, q_seed=q_seed, restarts=IK_RESTARTS, seed=int(rng.integers(2**31))).q
            except KpamError:
                continue
            set_arm_configuration(world, q)
            if arm_in_contact(world):
                continue
            ids = self.core.segmentation(WORLD_ID, SegmentationRequest(WRIST_CAMERA, self.width, self.height)).ids
            mask = (ids == target_id).astype(np.uint8)
            if mask.mean() < MIN_TARGET_FRACTION:
                continue
            return q, self._label(draw, keypoints_W, mask, q)
        raise KpamError(ErrorCode.UNREACHABLE, f"scene {draw.scene_seed}: no valid wrist-camera view in {MAX_VIEW_TRIES} "
                        "tries; widen VIEW_* in services/datagen/views.py")

    def _label(self, draw: SceneDraw, keypoints_W: np.ndarray, mask: np.ndarray, q: np.ndarray) -> Sample:
        frame = self.core.render(WORLD_ID, RenderRequest(WRIST_CAMERA, self.width, self.height))
        clean = self.core.render(WORLD_ID, RenderRequest(WRIST_CAMERA, self.width, self.height, noise=False)).depth
        uvz = project(frame.K, frame.X_WC, keypoints_W)
        in_view = in_image(uvz, self.width, self.height)
        col = np.clip(np.rint(np.nan_to_num(uvz[:, 0])), 0, self.width - 1).astype(int)
        row = np.clip(np.rint(np.nan_to_num(uvz[:, 1])), 0, self.height - 1).astype(int)
        surface = clean[row, col]  # [m] 0: nothing there
        occluded = in_view & (surface > 0.0) & (surface < uvz[:, 2] - OCCLUSION_TOL)
        return Sample(frame.rgb, frame.depth, mask, frame.K, frame.X_WC, keypoints_W, uvz, in_view, occluded, draw, q.copy())

    @staticmethod
    def _light(world: World, draw: SceneDraw) -> None:
        ambient, diffuse = draw.headlight
        world.model.vis.headlight.ambient[:] = ambient
        world.model.vis.headlight.diffuse[:] = diffuse
        world.model.light_diffuse[world.model.light("key_light").id] = draw.key_light


def generate(category: str, n: int, split: str = "train", seed: int = 0, width: int = DEFAULT_SIZE[0],
             height: int = DEFAULT_SIZE[1], lying_fraction: float | None = None) -> Iterator[Sample]:
    """``n`` labelled samples, VIEWS_PER_SCENE per scene; scene seeds come from ``seed``, the lying
    ones drawn as ``draw_scene``'s. A scene without enough valid views is replaced by the next scene seed."""
    lying_probability(category, lying_fraction)  # refused before the renderer starts
    rng = np.random.default_rng(seed)
    renderer = SceneRenderer(width, height)
    try:
        produced = 0
        while produced < n:
            draw = draw_scene(category, split, int(rng.integers(0, 2**62)), lying_fraction)
            try:
                views = renderer.samples(draw, min(VIEWS_PER_SCENE, n - produced))
            except KpamError:
                continue
            produced += len(views)
            yield from views
    finally:
        renderer.close()


SHARD_ARRAYS = ("rgb", "depth", "mask", "K", "X_WC", "keypoints_W", "keypoints_uvz", "in_view", "occluded")


def write_shard(path: Path, samples: list[Sample]) -> None:
    """One shard: every array of docs/data_format.md stacked on a leading batch axis."""
    arrays = {name: np.stack([getattr(s, name) for s in samples]) for name in SHARD_ARRAYS}
    arrays["instance_seed"] = np.array([s.scene.instance_seed for s in samples], dtype=np.int64)
    arrays["scene_seed"] = np.array([s.scene.scene_seed for s in samples], dtype=np.int64)
    np.savez_compressed(path, **arrays)


def write_dataset(out: Path, samples: Iterator[Sample], meta: dict, n: int, progress: bool = True) -> Path:
    """Write ``n`` samples as shards of SHARD_SIZE, then meta.json (its presence marks a complete dataset)."""
    if out.exists() and any(out.iterdir()):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{out} exists and is not empty: choose another --out or remove it")
    out.mkdir(parents=True, exist_ok=True)
    shard, index = [], 0
    for sample in tqdm(samples, total=n, desc=f"kpam data {meta['category']}", unit="img", disable=not progress):
        shard.append(sample)
        if len(shard) == SHARD_SIZE:
            write_shard(out / f"shard_{index:04d}.npz", shard)
            shard, index = [], index + 1
    if shard:
        write_shard(out / f"shard_{index:04d}.npz", shard)
    (out / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
    return out


def make_dataset(out: Path, category: str, n: int, split: str, seed: int, width: int, height: int,
                 command: str, progress: bool = True, lying_fraction: float | None = None) -> Path:
    """Generate and write a dataset (the library form of ``kpam data``)."""
    meta = {
        "format_version": FORMAT_VERSION,
        "category": category,
        "keypoint_names": list(get_category(category).keypoint_names),
        "n": n,
        "width": width,
        "height": height,
        "split": split,
        "seed": seed,
        "command": command,
        "noise": True,
        "lying_fraction": lying_probability(category, lying_fraction),
    }
    return write_dataset(out, generate(category, n, split, seed, width, height, lying_fraction), meta, n, progress)


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size {text!r}: write WIDTHxHEIGHT, e.g. 160x120") from None
    if not (8 <= width <= 4096 and 8 <= height <= 4096):
        raise argparse.ArgumentTypeError(f"--size {text!r}: each side must be 8..4096 px")
    return width, height


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kpam data", description=(
        "Render RGB-D frames (sensor noise on) from random wrist-camera views of random scenes and write them "
        "with ground-truth keypoint and mask labels (docs/data_format.md)."))
    parser.add_argument("--category", required=True, help="object category (mug, shoe)")
    parser.add_argument("--n", type=int, required=True, help="number of images")
    parser.add_argument("--split", default="train", choices=sorted(SPLITS), help="instance split (default train)")
    parser.add_argument("--seed", type=int, default=0, help="dataset seed: the same seed gives the same data (default 0)")
    parser.add_argument("--out", type=Path, help="output folder, new or empty (default runs/data/CATEGORY-SPLIT-seedSEED)")
    parser.add_argument("--size", type=_size, default=DEFAULT_SIZE, metavar="WxH", help="image size (default 160x120)")
    parser.add_argument("--lying-fraction", type=float, metavar="F",
                        help=f"probability a scene's target lies on its side (default: mug {LYING_PROBABILITY['mug']}, "
                             "other categories 0, the only value they take)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    if args.n < 1:
        build_parser().error("--n must be at least 1")
    out = args.out or Path("runs") / "data" / f"{args.category}-{args.split}-seed{args.seed}"
    command = shlex.join(["kpam", "data", *argv])
    try:
        make_dataset(out, args.category, args.n, args.split, args.seed, *args.size, command, progress=not args.no_progress,
                     lying_fraction=args.lying_fraction)
    except KpamError as exc:
        print(f"kpam data: {exc.message}")
        return 2
    print(f"kpam data: wrote {args.n} images to {out}")
    return 0
