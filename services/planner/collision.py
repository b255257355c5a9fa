"""FCL collision models of the robot, the workcell's fixtures, meshes in the world and the held object.

The robot and the fixtures are the very primitives the simulator collides (the robot MJCF plus
``common.objects.fixtures``, compiled by MuJoCo), posed by MuJoCo's kinematics at a configuration;
meshes are FCL BVH models, so a mug's handle is not collided as its convex hull (MuJoCo would).
Every primitive is padded by PADDING: between two primitives a path keeps 2 PADDING, between a
mesh and a primitive PADDING; a perceived object's mesh, held or in the way, is grown by MESH_PADDING more
(the completion's error; held, also the load's droop and its turn in the pads on the carry); a held mesh that may
turn further (``CollisionScene.held_swing``) is checked at SWING_STEPS turns either way about the pads' axis. The
robot against itself is checked unpadded: the simulator does not collide its links with each other,
so a joint move that is not collision-checked (to a camera view, say) may end with two links a few
mm apart, and a padded self check would refuse every path from there.
"""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import mujoco
import numpy as np
import trimesh

from common.geometry import apply, make_X, rot_axis_angle
from common.messages import CollisionScene, TriangleMesh
from common.objects.fixtures import add_fixture
from common.robot.model import ARM_JOINTS, FINGER_JOINTS, MJCF_PATH, TCP_SITE

PADDING = 0.005  # [m] added to every primitive's extent
MESH_PADDING = 0.005  # [m] the held mesh and the obstacle meshes are grown by along their vertex normals
SWING_STEPS = 2  # turns of a swinging held mesh checked either way (at 10 deg, 5 deg apart: between two, a point
# 10 cm from the pads' axis lies within 4.4 mm of one of them, inside MESH_PADDING)
GRIPPER_LINK = 8  # the chain index of the hand and its fingers (iiwa_link_0..7 are 0..7)
SELF_GAP = 3  # links closer in the chain may touch (their joint housings overlap: link 6 and the hand, 5 and 7)
HELD = "held object"
OBSTACLE = "obstacle"


@dataclass(frozen=True)
class Contact:
    """A colliding pair, by name: a robot geom, a fixture geom, HELD or ``obstacle <i>``."""

    a: str
    b: str

    def __str__(self) -> str:
        return f"{self.a} <-> {self.b}"


class CollisionWorld:
    """The scene's collision models; ``contact(q)`` poses the robot (and what it holds) at q and returns
    the first colliding pair, or None. Only pairs whose axis-aligned boxes overlap reach FCL, and only
    their robot parts are posed there. Not thread-safe (one MjData)."""

    def __init__(self, scene: CollisionScene, padded: bool = True):
        self.scene, self.padded = scene, padded
        pad, mesh_pad = (PADDING, MESH_PADDING) if padded else (0.0, 0.0)
        spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
        for f in scene.fixtures:
            add_fixture(spec.worldbody, f)
        m = self.model = spec.compile()
        self.data = mujoco.MjData(m)
        self._q_adr = np.array([m.joint(j).qposadr[0] for j in ARM_JOINTS])
        self.data.qpos[[m.joint(j).qposadr[0] for j in FINGER_JOINTS]] = scene.gripper_width / 2.0
        mujoco.mj_kinematics(m, self.data)
        self._tcp = m.site(TCP_SITE).id
        is_robot = m.body_rootid[m.geom_bodyid] == m.body("iiwa_link_0").id
        self._robot_geoms = np.flatnonzero(is_robot)
        self._robot = [fcl.CollisionObject(_primitive(m, g, pad)) for g in self._robot_geoms]
        self._robot_exact = [fcl.CollisionObject(_primitive(m, g, 0.0)) for g in self._robot_geoms]  # for self checks
        self._robot_names = [m.geom(g).name for g in self._robot_geoms]
        self._robot_half = np.array([_local_half(m, g, pad) for g in self._robot_geoms])
        chain = np.array([_chain_index(m.body(m.geom_bodyid[g]).name) for g in self._robot_geoms])
        i, j = np.triu_indices(len(chain), 1)
        far = np.abs(chain[i] - chain[j]) >= SELF_GAP
        self._self_pairs = i[far], j[far]
        self._arm_links = np.flatnonzero(chain < GRIPPER_LINK - 1)  # what a held object may not touch
        statics = []  # (name, object, AABB centre [m] in W, AABB half extents [m])
        for g in np.flatnonzero(~is_robot):
            R, p = self.data.geom_xmat[g].reshape(3, 3), self.data.geom_xpos[g].copy()
            statics.append((m.geom(g).name, fcl.CollisionObject(_primitive(m, g, pad), fcl.Transform(R, p)), p,
                            np.abs(R) @ _local_half(m, g, pad)))
        for k, mesh in enumerate(scene.obstacles_W):
            mesh = _grown(mesh, mesh_pad)
            statics.append((f"{OBSTACLE} {k}", fcl.CollisionObject(_bvh(mesh)), *_box_of(mesh.vertices)))
        self._static_names = [s[0] for s in statics]
        self._statics = [s[1] for s in statics]
        self._static_centre = np.array([s[2] for s in statics]).reshape(-1, 3)
        self._static_half = np.array([s[3] for s in statics]).reshape(-1, 3)
        self._held: list[tuple[fcl.CollisionObject, np.ndarray]] = []  # the held mesh at each turn, its pose in G
        if scene.held_G is not None:
            held_G = _grown(scene.held_G, mesh_pad)
            swing = scene.held_swing if padded else 0.0  # a swing is the hold's uncertainty, as padding is
            turns = [make_X(rot_axis_angle([0.0, 1.0, 0.0], a)) for a in np.linspace(-swing, swing, 2 * SWING_STEPS + 1)] \
                if swing > 0 else [np.eye(4)]
            self._held = [(fcl.CollisionObject(_bvh(held_G)), X_GH) for X_GH in turns]
            swept_G = np.vstack([apply(X_GH, held_G.vertices) for X_GH in turns])
            self._held_centre_G, self._held_half_G = _box_of(swept_G)
        self._request = fcl.CollisionRequest()
        self._posed: set[int] = set()
        self._unpadded: CollisionWorld | None = None

    def unpadded(self) -> CollisionWorld:
        """The same scene with no padding and no growth: the geometry as calibrated and perceived (built once)."""
        if not self.padded:
            return self
        if self._unpadded is None:
            self._unpadded = CollisionWorld(self.scene, padded=False)
        return self._unpadded

    def contact(self, q: np.ndarray) -> Contact | None:
        """The first colliding pair with the arm at q [rad], or None: the robot against the fixtures and
        meshes, the robot against itself (links SELF_GAP or more apart in the chain), the held object
        against the fixtures, the meshes and the arm's links."""
        self._pose(q)
        d = self.data
        R = d.geom_xmat[self._robot_geoms].reshape(-1, 3, 3)
        centre = d.geom_xpos[self._robot_geoms]
        half = np.einsum("nij,nj->ni", np.abs(R), self._robot_half)
        for a, b in zip(*np.nonzero(_overlapping(centre, half, self._static_centre, self._static_half))):
            if self._hit(self._robot_part(a), self._statics[b]):
                return Contact(self._robot_names[a], self._static_names[b])
        i, j = self._self_pairs
        near = np.all(np.abs(centre[i] - centre[j]) < half[i] + half[j], axis=1)
        for a, b in zip(i[near], j[near]):
            if self._hit(self._robot_part(a, exact=True), self._robot_part(b, exact=True)):
                return Contact(self._robot_names[a], self._robot_names[b])
        if not self._held:
            return None
        X_WG = self._X_WG()
        for held, X_GH in self._held:
            X_WH = X_WG @ X_GH
            held.setRotation(X_WH[:3, :3])
            held.setTranslation(X_WH[:3, 3])
        held_centre = (X_WG[:3, :3] @ self._held_centre_G + X_WG[:3, 3])[None]  # the box of every turn
        held_half = (np.abs(X_WG[:3, :3]) @ self._held_half_G)[None]
        for b in np.flatnonzero(_overlapping(held_centre, held_half, self._static_centre, self._static_half)[0]):
            if any(self._hit(held, self._statics[b]) for held, _ in self._held):
                return Contact(HELD, self._static_names[b])
        links = self._arm_links
        for a in links[_overlapping(held_centre, held_half, centre[links], half[links])[0]]:
            if any(self._hit(held, self._robot_part(a)) for held, _ in self._held):
                return Contact(HELD, self._robot_names[a])
        return None

    def X_WG(self, q: np.ndarray) -> np.ndarray:
        """The tcp frame at q (MuJoCo's kinematics of the simulated robot)."""
        self._pose(q)
        return self._X_WG()

    def _X_WG(self) -> np.ndarray:
        return make_X(self.data.site_xmat[self._tcp].reshape(3, 3), self.data.site_xpos[self._tcp])

    def _pose(self, q: np.ndarray) -> None:
        self.data.qpos[self._q_adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        self._posed.clear()

    def _robot_part(self, a: int, exact: bool = False) -> fcl.CollisionObject:
        """Robot geom a's FCL object (padded, or ``exact``), posed at the current configuration."""
        obj = (self._robot_exact if exact else self._robot)[a]
        if (a, exact) not in self._posed:
            g = self._robot_geoms[a]
            obj.setRotation(self.data.geom_xmat[g].reshape(3, 3))
            obj.setTranslation(self.data.geom_xpos[g])
            self._posed.add((a, exact))
        return obj

    def _hit(self, a: fcl.CollisionObject, b: fcl.CollisionObject) -> bool:
        return fcl.collide(a, b, self._request, fcl.CollisionResult()) > 0


def _overlapping(c1: np.ndarray, h1: np.ndarray, c2: np.ndarray, h2: np.ndarray) -> np.ndarray:
    """(n1, n2): whether axis-aligned boxes (centres, half extents) overlap."""
    return np.all(np.abs(c1[:, None] - c2[None]) < h1[:, None] + h2[None], axis=2)


def _chain_index(body: str) -> int:
    """iiwa_link_<i> -> i; the hand and its fingers -> GRIPPER_LINK."""
    return int(body.rsplit("_", 1)[1]) if body.startswith("iiwa_link_") else GRIPPER_LINK


def _primitive(m: mujoco.MjModel, g: int, pad: float) -> fcl.CollisionGeometry:
    """The FCL shape of MuJoCo geom g, padded by ``pad`` [m] (MuJoCo's capsules and cylinders run along local z,
    as FCL's do; its sizes are half-lengths)."""
    size, kind = m.geom_size[g], m.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        return fcl.Box(*(2.0 * (size + pad)))
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return fcl.Capsule(size[0] + pad, 2.0 * size[1])
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return fcl.Cylinder(size[0] + pad, 2.0 * (size[1] + pad))
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return fcl.Sphere(size[0] + pad)
    raise ValueError(f"geom {m.geom(g).name!r}: type {mujoco.mjtGeom(kind).name} has no collision primitive here")


def _local_half(m: mujoco.MjModel, g: int, pad: float) -> np.ndarray:
    """[m] half extents of geom g's primitive padded by ``pad`` [m] along its own axes."""
    size, kind = m.geom_size[g], m.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        return size + pad
    r = size[0] + pad
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return np.array([r, r, size[1] + r])
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return np.array([r, r, size[1] + pad])
    return np.full(3, r)


def _box_of(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre [m], half extents [m]) of the points' axis-aligned box, in their frame."""
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    return (lo + hi) / 2.0, (hi - lo) / 2.0


def _grown(mesh: TriangleMesh, distance: float) -> TriangleMesh:
    """The mesh with each vertex moved ``distance`` [m] out along its normal (the area-weighted mean of its faces')."""
    normals = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).vertex_normals
    return TriangleMesh(mesh.vertices + distance * normals, mesh.faces)


def _bvh(mesh: TriangleMesh) -> fcl.BVHModel:
    model = fcl.BVHModel()
    model.beginModel(len(mesh.vertices), len(mesh.faces))
    model.addSubModel(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int32))
    model.endModel()
    return model
