"""The procedural `shoe` category: parameters, keypoints, MjSpec geometry, visual meshes and a trimesh surface.

Shoe frame S: origin at `sole_center`, the middle of the sole's length on the ground plane; +x towards
the toe along the shoe's centre line, +z up (the sole's bottom is the z = 0 plane), +y to the left.
The geometry is built in the heel frame H (S shifted back by length / 2: x_H = 0 at the heel), in
which every x below (`insole_z`, `collar_z`, `sole_outline`, ...) is measured.

Keypoints (the six of the thesis's fig. 3-7 (a); §3.5.1 puts p1 = toe and p4 = heel bottom and
presses p2..p4 onto the rack's surface, so three of them lie on the sole plane here):
- `toe` (p1): front tip of the sole, on the ground (x_S = length / 2).
- `sole_center`: middle of the sole's length, on the ground: the origin of S.
- `heel_bottom` (p4): back of the sole, on the ground (x_S = -length / 2).
- `heel_top`: top of the heel counter (the back of the collar), mid-wall; a heel grasp straddles it.
- `opening_center`: centre of the collar opening, on the collar's top line.
- `toe_top`: top of the toe box where the toe starts to round off.

Collision geometry (primitives, group 3, hidden from rendering): three sole boxes (the arch box
raised ARCH_LIFT, so only heel and forefoot touch a support: few contacts), a thin heel counter
(a flat back box HEEL_FLAT_HALF wide each side of the centre line, so both gripper pads find a flat
face, plus two boxes round each heel corner), one quarter wall per side up to the throat, and two
boxes filling the vamp. The walls are raised WALL_LIFT above the ground. The collar opening between
the heel counter and the throat is real: fingers reach the insole through it. The smooth visual
meshes (sole and upper, group 2, contype = conaffinity = 0) follow the same outline.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np
import trimesh

from common.objects.contact import OBJECT_SOLREF
from common.objects.textures import TextureKind, TextureSpec, add_material

COLLISION_GROUP = 3
VISUAL_GROUP = 2
HEEL_FLAT_HALF = 0.015  # [m] half width of the flat back of the heel (> half a 22 mm gripper pad)
WALL_LIFT = 0.002  # [m] upper's walls above the ground: only the sole touches a support
ARCH_LIFT = 0.001  # [m] arch pieces above the ground
WAIST_AT, BALL_AT = 0.45, 0.7  # [-] x / length of the narrowest waist and of the ball's full width
SOLE_SPLIT = (0.3, 0.62)  # [-] x / length where the heel, arch and forefoot sole pieces meet
VAMP_INSET = 0.85  # [-] vamp boxes' half width / outline half width (the dome is lower at its sides)
SOLE_RGB = (0.12, 0.12, 0.13)

# Sampling ranges (low, high).
LENGTH = (0.22, 0.32)  # [m] heel to toe
WIDTH = (0.08, 0.11)  # [m] at the ball
HEEL_WIDTH_RATIO = (0.65, 0.8)  # [-] heel width / ball width
WAIST_RATIO = (0.75, 0.92)  # [-] waist width / ball width
TOE_LENGTH_RATIO = (0.12, 0.25)  # [-] length of the toe's rounding / length
TOE_EXPONENT = (1.6, 4.0)  # [-] superellipse exponent of the toe: 1.6 pointed, 4 square
HEEL_EXPONENT = (2.0, 4.0)  # [-] of the heel corners: 2 round, 4 boxy
SOLE_THICKNESS = (0.012, 0.022)  # [m] under the forefoot
HEEL_DROP = (0.0, 0.025)  # [m] extra sole thickness under the heel
COLLAR_HEIGHT = (0.045, 0.14)  # [m] heel counter above the heel's insole: low shoe to boot
THROAT_RATIO = (0.7, 1.0)  # [-] throat height / collar height
OPENING_RATIO = (0.3, 0.45)  # [-] clear opening length (heel counter to throat) / length
TOE_HEIGHT = (0.025, 0.045)  # [m] toe box above the insole
WALL = (0.004, 0.008)  # [m] heel counter and quarter thickness
MASS = (0.2, 0.5)  # [kg]
FRICTION = (0.6, 1.0)  # [-]


@dataclass(frozen=True)
class ShoeParams:
    length: float  # [m] heel to toe
    width: float  # [m] at the ball
    heel_width: float  # [m]
    waist_width: float  # [m]
    toe_length: float  # [m] length of the toe's rounding
    toe_exponent: float  # [-] superellipse exponent: low pointed, high square
    heel_exponent: float  # [-] of the heel corners: 2 round, higher boxy
    sole_thickness: float  # [m] under the forefoot
    heel_drop: float  # [m] extra sole under the heel
    collar_height: float  # [m] top of the heel counter above the heel's insole
    throat_height: float  # [m] top of the opening's front edge above the insole there
    opening_length: float  # [m] clear length from the heel counter's inner face to the throat
    toe_height: float  # [m] toe box above the insole
    wall_thickness: float  # [m] heel counter and quarters
    mass: float  # [kg]
    friction: float  # [-] sliding friction coefficient

    @property
    def throat_x(self) -> float:
        """[m] x of the opening's front edge (the throat)."""
        return self.wall_thickness + self.opening_length

    @property
    def toe_start_x(self) -> float:
        """[m] x where the toe's rounding starts."""
        return self.length - self.toe_length

    def insole_z(self, x: float | np.ndarray) -> float | np.ndarray:
        """Top of the sole [m] at x [m]: heel drop held to SOLE_SPLIT[0], tapering out by SOLE_SPLIT[1]."""
        x0, x1 = SOLE_SPLIT[0] * self.length, SOLE_SPLIT[1] * self.length
        return self.sole_thickness + self.heel_drop * np.clip((x1 - np.asarray(x)) / (x1 - x0), 0.0, 1.0)

    def collar_z(self, x: float | np.ndarray) -> float | np.ndarray:
        """Height [m] of the collar's top line at x [m], straight from the heel counter to the throat."""
        z_back = self.insole_z(0.0) + self.collar_height
        z_throat = self.insole_z(self.throat_x) + self.throat_height
        return z_back + (z_throat - z_back) * np.asarray(x) / self.throat_x

    def vamp_height(self, x: float | np.ndarray) -> float | np.ndarray:
        """Height [m] of the vamp above the insole on the centre line, from the throat to the toe tip."""
        x = np.asarray(x)
        s = np.clip((x - self.throat_x) / (self.toe_start_x - self.throat_x), 0.0, 1.0)
        straight = self.throat_height + s * (self.toe_height - self.throat_height)
        t = np.clip((x - self.toe_start_x) / self.toe_length, 0.0, 1.0)
        return straight * np.sqrt(1.0 - t**2)


def sample_shoe_params(rng: np.random.Generator) -> ShoeParams:
    """A random realistic shoe, from a low trainer to a boot-ish upper."""

    def u(low_high: tuple[float, float]) -> float:
        return float(rng.uniform(*low_high))

    length, width, collar = u(LENGTH), u(WIDTH), u(COLLAR_HEIGHT)
    return ShoeParams(
        length=length,
        width=width,
        heel_width=width * u(HEEL_WIDTH_RATIO),
        waist_width=width * u(WAIST_RATIO),
        toe_length=length * u(TOE_LENGTH_RATIO),
        toe_exponent=u(TOE_EXPONENT),
        heel_exponent=u(HEEL_EXPONENT),
        sole_thickness=u(SOLE_THICKNESS),
        heel_drop=u(HEEL_DROP),
        collar_height=collar,
        throat_height=collar * u(THROAT_RATIO),
        opening_length=length * u(OPENING_RATIO),
        toe_height=u(TOE_HEIGHT),
        wall_thickness=u(WALL),
        mass=u(MASS),
        friction=u(FRICTION),
    )


def shoe_keypoints(params: ShoeParams) -> dict[str, np.ndarray]:
    """Semantic keypoints in the shoe frame S [m] (see the module docstring)."""
    p, t = params, params.wall_thickness
    x_open = 0.5 * (t + p.throat_x)
    p_H = {
        "toe": [p.length, 0.0, 0.0],
        "sole_center": [p.length / 2.0, 0.0, 0.0],
        "heel_bottom": [0.0, 0.0, 0.0],
        "heel_top": [t / 2.0, 0.0, float(p.collar_z(t / 2.0))],
        "opening_center": [x_open, 0.0, float(p.collar_z(x_open))],
        "toe_top": [p.toe_start_x, 0.0, float(p.insole_z(p.toe_start_x) + p.toe_height)],
    }
    return {name: np.asarray(v) - p_SH(p) for name, v in p_H.items()}


def p_SH(params: ShoeParams) -> np.ndarray:
    """[m] origin of the heel frame H in S."""
    return np.array([params.length / 2.0, 0.0, 0.0])


@lru_cache(maxsize=64)
def sole_outline(params: ShoeParams, n_end: int = 16, n_mid: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """(x, half width) [m] of the sole's outline, x increasing from 0 to length (symmetric in y).

    Heel: a flat back HEEL_FLAT_HALF each side, then superellipse corners out to heel_width / 2 at
    x = heel_width / 2. Middle: straight to the waist and on to the ball. Toe: a superellipse
    quarter from the ball's half width down to 0 at x = length.
    """
    p = params
    w_heel, w_waist, w_ball = p.heel_width / 2.0, p.waist_width / 2.0, p.width / 2.0
    rx, ry = w_heel, w_heel - HEEL_FLAT_HALF
    a = np.linspace(0.0, np.pi / 2.0, n_end)
    e_h, e_t = 2.0 / p.heel_exponent, 2.0 / p.toe_exponent
    x_heel, y_heel = rx * (1.0 - np.cos(a) ** e_h), HEEL_FLAT_HALF + ry * np.sin(a) ** e_h
    x_mid = np.linspace(rx, p.toe_start_x, n_mid)[1:-1]
    y_mid = np.interp(x_mid, [rx, WAIST_AT * p.length, BALL_AT * p.length], [w_heel, w_waist, w_ball])
    x_toe, y_toe = p.toe_start_x + p.toe_length * np.sin(a) ** e_t, w_ball * np.cos(a) ** e_t
    return np.concatenate([x_heel, x_mid, x_toe]), np.concatenate([y_heel, y_mid, y_toe])


def half_width(params: ShoeParams, x: float | np.ndarray) -> float | np.ndarray:
    """Half width [m] of the sole's outline at x [m]."""
    xs, ys = sole_outline(params)
    return np.interp(x, xs, ys)


# ---- collision geometry

def _box_on_segment(a: np.ndarray, b: np.ndarray, inward: float, z0: float, z1: float):
    """(half sizes, pos, quat) of a vertical wall box whose outer face spans the xy segment a-b,
    |inward| [m] thick towards the left of a -> b (the right if inward < 0), from z0 to z1 [m]."""
    along = (b - a) / np.linalg.norm(b - a)
    left = np.array([-along[1], along[0]])
    centre = 0.5 * (a + b) + 0.5 * inward * left
    yaw = np.arctan2(along[1], along[0])
    half = [0.5 * np.linalg.norm(b - a), 0.5 * abs(inward), 0.5 * (z1 - z0)]
    return half, [centre[0], centre[1], 0.5 * (z0 + z1)], [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]


def sole_pieces(params: ShoeParams) -> dict[str, np.ndarray]:
    """Named (n, 3) vertices [m] in H of the sole's collision pieces: the outline between the SOLE_SPLIT cuts (the
    arch's also cut at the waist, where the outline turns inward), extruded flat from the ground (the arch ARCH_LIFT
    above it) to the insole at the heel's higher end (an arch piece's lower one; the forefoot's back end). MuJoCo
    collides each as its convex hull, which follows the outline (a box of the mean width stood 6-15 mm out of the
    rounded heel and toe, beyond the surface the cameras see)."""
    p = params
    xs, _ = sole_outline(p)
    cuts = [0.0, SOLE_SPLIT[0] * p.length, WAIST_AT * p.length, SOLE_SPLIT[1] * p.length, p.length]
    names = ("sole_heel", "sole_arch_back", "sole_arch_front", "sole_fore")
    pieces = {}
    for name, x0, x1 in zip(names, cuts[:-1], cuts[1:]):
        arch = name.startswith("sole_arch")
        x = np.unique(np.concatenate([[x0, x1], xs[(xs > x0) & (xs < x1)]]))
        y = half_width(p, x)
        lift, z1 = (ARCH_LIFT, float(p.insole_z(x1))) if arch else (0.0, float(p.insole_z(x0)))
        outline = np.concatenate([np.column_stack([x, y]), np.column_stack([x, -y])])
        pieces[name] = np.concatenate([np.column_stack([outline, np.full(len(outline), z)]) for z in (lift, z1)])
    return pieces


def collision_boxes(params: ShoeParams) -> dict[str, tuple[list, list, list]]:
    """Named (half sizes, pos, quat) of every collision box of the upper, in H."""
    p, t = params, params.wall_thickness
    boxes = {}
    top_back = float(p.collar_z(0.0))
    boxes["heel_back"] = _box_on_segment(np.array([0.0, -HEEL_FLAT_HALF]), np.array([0.0, HEEL_FLAT_HALF]),
                                         -t, WALL_LIFT, top_back)  # inward is +x: right of -y -> +y
    w_heel = p.heel_width / 2.0
    corner = [np.array([0.0, HEEL_FLAT_HALF]), None, np.array([w_heel, w_heel])]
    a = np.pi / 4.0
    e = 2.0 / p.heel_exponent
    corner[1] = np.array([w_heel * (1.0 - np.cos(a) ** e), HEEL_FLAT_HALF + (w_heel - HEEL_FLAT_HALF) * np.sin(a) ** e])
    corner[2] = np.array([w_heel, half_width(p, w_heel)])
    throat = np.array([p.throat_x, half_width(p, p.throat_x)])
    for side, sign in (("left", 1.0), ("right", -1.0)):
        mirror = np.array([1.0, sign])
        pts = [c * mirror for c in corner] + [throat * mirror]
        for k, (pa, pb) in enumerate(zip(pts[:-1], pts[1:])):
            name = f"quarter_{side}" if k == 2 else f"heel_corner_{side}_{k}"
            top = float(min(p.collar_z(pa[0]), p.collar_z(pb[0])))
            boxes[name] = _box_on_segment(pa, pb, -sign * t, WALL_LIFT, top)  # inward: towards y = 0

    x_mid = 0.5 * (p.throat_x + p.toe_start_x)
    for name, x0, x1 in (("vamp_instep", p.throat_x, x_mid), ("vamp_toe", x_mid, p.toe_start_x + 0.5 * p.toe_length)):
        xs = np.linspace(x0, x1, 16)
        z0, z1 = WALL_LIFT, float(p.insole_z(x1) + 0.75 * p.vamp_height(x1))
        boxes[name] = ([0.5 * (x1 - x0), VAMP_INSET * float(np.mean(half_width(p, xs))), 0.5 * (z1 - z0)],
                       [0.5 * (x0 + x1), 0.0, 0.5 * (z0 + z1)], [1.0, 0.0, 0.0, 0.0])
    return boxes


# ---- visual meshes

def _grid_faces(rows: int, cols: int, offset: int = 0, closed_cols: bool = False) -> np.ndarray:
    """Triangles of a rows x cols vertex grid (row-major), quads split in two; optionally wrap columns."""
    c_end = cols if closed_cols else cols - 1
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(c_end), indexing="ij")
    a, b = i * cols + j, i * cols + (j + 1) % cols
    c, d = a + cols, b + cols
    return offset + np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])


def _sole_mesh(params: ShoeParams) -> tuple[np.ndarray, np.ndarray]:
    """Closed sole slab over the outline, from z = 0 to the insole: (vertices, faces)."""
    xs, ys = sole_outline(params)
    ring_xy = np.concatenate([np.stack([xs, -ys], 1), np.stack([xs[::-1], ys[::-1]], 1)])  # counter-clockwise
    n = len(ring_xy)
    z_top = params.insole_z(ring_xy[:, 0])
    side = np.concatenate([np.column_stack([ring_xy, np.zeros(n)]), np.column_stack([ring_xy, z_top])])
    faces = [_grid_faces(2, n, closed_cols=True)]
    # Caps: strips between the right (y < 0) and left samples at the same x.
    m = len(xs)
    right, left = np.arange(m - 1), n - 1 - np.arange(m - 1)
    for base, flip in ((0, True), (n, False)):
        r0, r1, l0, l1 = base + right, base + right + 1, base + left, base + left - 1
        tri = np.concatenate([np.stack([r0, r1, l1], 1), np.stack([r0, l1, l0], 1)])
        faces.append(tri[:, ::-1] if flip else tri)
    return side, np.concatenate(faces)


def _upper_mesh(params: ShoeParams) -> tuple[np.ndarray, np.ndarray]:
    """Heel counter and quarters (a closed band of wall) plus the vamp (a closed dome): (vertices, faces)."""
    p = params
    xs, ys = sole_outline(p)
    keep = xs < p.throat_x
    xw = np.append(xs[keep], p.throat_x)
    yw = np.append(ys[keep], half_width(p, p.throat_x))
    outer = np.concatenate([np.stack([xw[::-1], -yw[::-1]], 1), np.stack([xw, yw], 1)])  # right front -> back -> left front
    tangent = np.gradient(outer, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    inward = np.stack([tangent[:, 1], -tangent[:, 0]], 1)  # right of travel, inside the clockwise-around-the-heel path
    inner = outer + p.wall_thickness * inward
    n = len(outer)
    z0 = p.insole_z(outer[:, 0])  # on the sole: no coplanar overlap with its sides
    z1 = p.collar_z(outer[:, 0])
    loop = [np.column_stack([outer, z0]), np.column_stack([outer, z1]),
            np.column_stack([inner, z1]), np.column_stack([inner, z0])]
    band = np.stack(loop, 1).reshape(-1, 3)  # each wall point's cross-section, 4 corners
    cap = np.array([[0, 1, 2], [0, 2, 3]])
    band_faces = np.concatenate([_grid_faces(n, 4, closed_cols=True), cap[:, ::-1], (n - 1) * 4 + cap])

    xv = np.append(p.throat_x, xs[xs > p.throat_x])
    v = np.linspace(-1.0, 1.0, 17)
    X, V = np.meshgrid(xv, v, indexing="ij")
    hw = half_width(p, X)
    Z = p.insole_z(X)
    dome = np.stack([X, V * hw, Z + p.vamp_height(X) * (1.0 - np.abs(V) ** 3) ** (1.0 / 3.0)], -1).reshape(-1, 3)
    base = np.stack([X, V * hw, Z], -1).reshape(-1, 3)
    rows, cols = X.shape
    dome_faces = np.concatenate([_grid_faces(rows, cols)[:, ::-1], _grid_faces(rows, cols, rows * cols)])
    # Back face at the throat (the tongue): a strip between the first row of the dome and of the base.
    k = np.arange(cols - 1)
    back = np.concatenate([np.stack([k, k + 1, rows * cols + k + 1], 1), np.stack([k, rows * cols + k + 1, rows * cols + k], 1)])
    vertices = np.concatenate([band, dome, base])
    faces = np.concatenate([band_faces, dome_faces + len(band), back + len(band)])
    return vertices, faces


def _planar_uv(vertices: np.ndarray, params: ShoeParams) -> np.ndarray:
    """Texture coordinates from a side projection: u along the shoe, v up (and around) it."""
    return np.stack([vertices[:, 0] / params.length, (vertices[:, 2] + 0.5 * vertices[:, 1]) / params.length], 1)


def shoe_visual_meshes(params: ShoeParams) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{"sole", "upper"}: (vertices, faces) of the visual meshes in H, wound outwards."""
    return {"sole": _sole_mesh(params), "upper": _upper_mesh(params)}


def shoe_trimesh(params: ShoeParams) -> trimesh.Trimesh:
    """Surface of the shoe in S: the sole and upper visual meshes (two closed shells, not unioned)."""
    meshes = [trimesh.Trimesh(v - p_SH(params), f, process=True) for v, f in shoe_visual_meshes(params).values()]
    return trimesh.util.concatenate(meshes)


def _inertia(params: ShoeParams) -> tuple[np.ndarray, np.ndarray]:
    """CoM [m, in S] and diagonal inertia [kg m^2] of a solid box of the shoe's mean size (an approximation)."""
    p = params
    h = 0.5 * (p.insole_z(0.0) + p.collar_z(0.0))  # [m] mean height
    size = np.array([p.length, 0.8 * p.width, h])
    com = np.array([-0.05 * p.length, 0.0, 0.4 * h])
    return com, p.mass / 12.0 * (size[[1, 0, 0]] ** 2 + size[[2, 2, 1]] ** 2)


def add_shoe(
    spec: mujoco.MjSpec,
    parent: mujoco.MjsBody,
    name: str,
    params: ShoeParams,
    texture: TextureSpec,
    pos: np.ndarray,
    quat: np.ndarray | tuple[float, ...] = (1.0, 0.0, 0.0, 0.0),
) -> mujoco.MjsBody:
    """Add shoe `name` (a free body at X_PS = (pos [m], quat w-x-y-z)) under `parent` of `spec`.

    Collision geoms are `<name>_<piece>` for the convex meshes of `sole_pieces` and `<name>_<box>` for the boxes
    of `collision_boxes`; visual geoms
    `<name>_sole_visual` (dark rubber) and `<name>_visual` (the upper in `texture`); keypoints are
    sites `<name>_<keypoint>` (group 5).
    """
    body = parent.add_body(name=name, pos=list(pos), quat=list(quat))
    body.add_freejoint(name=f"{name}_free")
    body.explicitinertial = True
    body.mass = params.mass
    body.ipos, body.inertia = (list(v) for v in _inertia(params))

    shift = -p_SH(params)  # H to S
    contact = dict(group=COLLISION_GROUP, friction=[params.friction, 0.005, 0.0001], solref=list(OBJECT_SOLREF))
    for piece, vertices in sole_pieces(params).items():
        spec.add_mesh(name=f"{name}_{piece}_mesh", uservert=(vertices + shift).ravel().tolist())
        body.add_geom(name=f"{name}_{piece}", type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{name}_{piece}_mesh", **contact)
    for box, (half, pos_box, quat_box) in collision_boxes(params).items():
        body.add_geom(name=f"{name}_{box}", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos_box + shift),
                      quat=list(quat_box), **contact)

    materials = {"sole": TextureSpec(TextureKind.SOLID, SOLE_RGB), "upper": texture}
    for part, (vertices, faces) in shoe_visual_meshes(params).items():
        geom_name = f"{name}_visual" if part == "upper" else f"{name}_{part}_visual"
        spec.add_mesh(name=f"{geom_name}_mesh", uservert=(vertices + shift).ravel().tolist(), userface=faces.ravel().tolist(),
                      usertexcoord=_planar_uv(vertices, params).ravel().tolist())
        add_material(spec, f"{geom_name}_material", materials[part])
        body.add_geom(name=geom_name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"{geom_name}_mesh",
                      material=f"{geom_name}_material", group=VISUAL_GROUP, contype=0, conaffinity=0)

    for keypoint, p_SK in shoe_keypoints(params).items():
        body.add_site(name=f"{name}_{keypoint}", pos=list(p_SK), size=[0.004, 0.0, 0.0], group=5)
    return body
