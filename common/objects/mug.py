"""The procedural `mug` category: parameters, keypoints, MjSpec geometry and a trimesh surface.

Mug frame M: origin at the bottom centre, +z up the mug axis, handle along +x.

Collision geometry is made of primitives so that the handle opening is real: a bottom cylinder, a
ring of wall boxes (raised WALL_LIFT above the bottom, so that only the bottom touches a support)
and a chain of handle capsules. Collision geoms are in COLLISION_GROUP (3, which MuJoCo's default
mjvOption does not render); the smooth visual mesh is in VISUAL_GROUP (2) with contype =
conaffinity = 0. Every geom belongs to the mug's own body.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import trimesh

from common.objects.contact import OBJECT_SOLREF
from common.objects.textures import TextureSpec, add_material

COLLISION_GROUP = 3
VISUAL_GROUP = 2
N_WALL_BOXES = 20
N_HANDLE_CAPSULES = 12
WALL_LIFT = 0.001  # [m] gap between the bottom of the wall boxes and the bottom of the mug
SMALL_OPENING = 0.02  # [m] a handle opening narrower or lower than this makes a "small" mug

# Sampling ranges (low, high). The opening is at least 1.5 cm, above the 1.2 cm diameter of the
# default rack peg (fixtures.PEG_RADIUS = 6 mm).
RADIUS = (0.035, 0.05)  # [m] outer radius at the bottom
TAPER = (0.85, 1.15)  # [-] top outer radius / bottom outer radius
HEIGHT = (0.07, 0.12)  # [m]
WALL = (0.003, 0.006)  # [m]
BOTTOM = (0.005, 0.01)  # [m]
OPENING = (0.015, 0.04)  # [m] clear height and width of the handle opening
HANDLE_THICKNESS = (0.006, 0.012)  # [m] capsule diameter
HANDLE_EXPONENT = (2.0, 6.0)  # [-] superellipse exponent: 2 round, 6 square-ish
MASS = (0.15, 0.4)  # [kg]
FRICTION = (0.6, 1.0)  # [-]
P_SMALL = 0.3  # probability of sampling a small-handle mug
_RIM_MARGIN = 0.006  # [m] handle clearance from the rim and from the bottom


@dataclass(frozen=True)
class MugParams:
    radius: float  # [m] outer radius at the bottom
    taper: float  # [-] top outer radius / bottom outer radius
    height: float  # [m]
    wall_thickness: float  # [m]
    bottom_thickness: float  # [m]
    handle_height: float  # [m] clear height of the opening
    handle_width: float  # [m] clear width of the opening, from the outer wall
    handle_thickness: float  # [m] diameter of the handle's capsules
    handle_exponent: float  # [-] superellipse exponent of the handle curve
    handle_z: float  # [m] height of the opening's centre above the bottom
    mass: float  # [kg]
    friction: float  # [-] sliding friction coefficient

    def outer_radius(self, z: float | np.ndarray) -> float | np.ndarray:
        """Outer radius [m] of the wall at height z [m]."""
        return self.radius * (1.0 + (self.taper - 1.0) * np.asarray(z) / self.height)


def sample_mug_params(rng: np.random.Generator) -> MugParams:
    """A random realistic mug; about P_SMALL of them have a small handle opening."""

    def u(low_high: tuple[float, float]) -> float:
        return float(rng.uniform(*low_high))

    height, thickness = u(HEIGHT), u(HANDLE_THICKNESS)
    if rng.random() < P_SMALL:  # one side of the opening below SMALL_OPENING
        opening = [u((OPENING[0], SMALL_OPENING)), u(OPENING)]
    else:
        opening = [u((SMALL_OPENING, OPENING[1])), u((SMALL_OPENING, OPENING[1]))]
    handle_height, handle_width = rng.permutation(opening)
    handle_height = min(float(handle_height), height - 2.0 * (thickness + _RIM_MARGIN))
    half_extent = handle_height / 2.0 + thickness  # [m] opening centre to the handle's top
    z_low = _RIM_MARGIN + half_extent
    z_high = max(z_low, height - _RIM_MARGIN - half_extent)  # equal, up to rounding, when the handle fills the height
    return MugParams(
        radius=u(RADIUS),
        taper=u(TAPER),
        height=height,
        wall_thickness=u(WALL),
        bottom_thickness=u(BOTTOM),
        handle_height=handle_height,
        handle_width=float(handle_width),
        handle_thickness=thickness,
        handle_exponent=u(HANDLE_EXPONENT),
        handle_z=u((z_low, z_high)),
        mass=u(MASS),
        friction=u(FRICTION),
    )


def is_small(params: MugParams) -> bool:
    """Whether the handle opening is lower or narrower than SMALL_OPENING."""
    return min(params.handle_height, params.handle_width) < SMALL_OPENING


def mug_keypoints(params: MugParams) -> dict[str, np.ndarray]:
    """Semantic keypoints in the mug frame M [m]."""
    z = params.handle_z
    return {
        "bottom_center": np.zeros(3),
        "top_center": np.array([0.0, 0.0, params.height]),
        "handle_center": np.array([params.outer_radius(z) + params.handle_width / 2.0, 0.0, z]),
    }


def handle_centreline(params: MugParams, n_points: int) -> np.ndarray:
    """(n_points, 3) points [m] along the handle's axis, equally spaced in arc length.

    A half superellipse in the xz-plane around the opening centre, offset outwards by the capsule
    radius so that the clear opening is handle_width x handle_height; both ends touch the outer wall.
    """
    r_capsule = params.handle_thickness / 2.0
    centre = mug_keypoints(params)["handle_center"]
    a, b = params.handle_width / 2.0 + r_capsule, params.handle_height / 2.0 + r_capsule
    e = 2.0 / params.handle_exponent
    theta_end = np.pi - np.arccos((params.handle_width / 2.0 / a) ** (1.0 / e))
    theta = np.linspace(-theta_end, theta_end, 2000)
    x = centre[0] + a * np.sign(np.cos(theta)) * np.abs(np.cos(theta)) ** e
    z = centre[2] + b * np.sign(np.sin(theta)) * np.abs(np.sin(theta)) ** e
    dense = np.stack([x, np.zeros_like(x), z], axis=1)
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))]
    return np.stack([np.interp(np.linspace(0, s[-1], n_points), s, dense[:, i]) for i in range(3)], 1)


def _wall_box_frames(params: MugParams) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(half sizes, pos, quat) of the wall boxes: x radial, y tangential, z up the tilted wall."""
    z0, z1 = WALL_LIFT, params.height
    r0, r1 = params.outer_radius(z0), params.outer_radius(z1)
    tilt = np.arctan2(r1 - r0, z1 - z0)  # [rad] wall angle from vertical
    half = np.array([params.wall_thickness / 2.0,
                     max(r0, r1) * np.tan(np.pi / N_WALL_BOXES),
                     0.5 * np.hypot(z1 - z0, r1 - r0)])
    r_mid = 0.5 * (r0 + r1) - half[0] * np.cos(tilt)
    frames = []
    for alpha in 2.0 * np.pi * np.arange(N_WALL_BOXES) / N_WALL_BOXES:
        radial = np.array([np.cos(alpha), np.sin(alpha), 0.0])
        tangent = np.array([-np.sin(alpha), np.cos(alpha), 0.0])
        up = np.sin(tilt) * radial + np.array([0.0, 0.0, np.cos(tilt)])
        normal = np.cross(tangent, up)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.stack([normal, tangent, up], axis=1).ravel())
        pos = r_mid * radial + np.array([0.0, 0.0, 0.5 * (z0 + z1) - half[0] * np.sin(tilt)])
        frames.append((half, pos, quat))
    return frames


def _revolved_shell(params: MugParams, sections: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cup body surface, wound outwards: (vertices, faces, uv). Each profile segment gets its own vertices, so
    normals stay crisp at the rim and the bottom edge; the seam column is duplicated for uv."""
    h, t, bt = params.height, params.wall_thickness, params.bottom_thickness
    r_b, r_t = params.outer_radius(0.0), params.outer_radius(h)
    # Closed (r, z) profile from the outer bottom pole to the inner bottom pole.
    profile = [(0.0, 0.0), (r_b, 0.0), (r_t, h), (r_t - t, h),
               (params.outer_radius(bt) - t, bt), (0.0, bt)]
    alpha = np.linspace(0.0, 2.0 * np.pi, sections + 1)
    vertices, faces, uv = [], [], []
    for (ra, za), (rb, zb) in zip(profile[:-1], profile[1:]):
        base = sum(len(v) for v in vertices)
        ring = lambda r, z: np.stack(  # noqa: E731
            [r * np.cos(alpha), r * np.sin(alpha), np.full_like(alpha, z)], axis=1)
        vertices += [ring(ra, za), ring(rb, zb)]
        uv += [np.stack([alpha / (2 * np.pi), np.full_like(alpha, z / h)], 1) for z in (za, zb)]
        k = np.arange(sections)
        a0, a1, b0, b1 = base + k, base + k + 1, base + sections + 1 + k, base + sections + 2 + k
        if ra > 0.0:  # at a pole one triangle of each quad collapses
            faces.append(np.stack([a0, a1, b1], 1))
        if rb > 0.0:
            faces.append(np.stack([a0, b1, b0], 1))
    return np.concatenate(vertices), np.concatenate(faces), np.concatenate(uv)


def _handle_tube(params: MugParams, sections: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed tube around the handle centreline, capped at both ends: (vertices, faces), wound
    outwards."""
    path = handle_centreline(params, 48)
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    side = np.array([0.0, 1.0, 0.0])  # the centreline lies in the xz-plane
    normal = np.cross(side, tangent)
    phi = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    r = params.handle_thickness / 2.0
    rings = (path[:, None, :] + r * (np.cos(phi)[None, :, None] * normal[:, None, :]
                                     + np.sin(phi)[None, :, None] * side[None, None, :]))
    n = len(path)
    vertices = np.concatenate([rings.reshape(-1, 3), path[[0, -1]]])
    i, k = np.meshgrid(np.arange(n - 1), np.arange(sections), indexing="ij")
    a0, a1 = i * sections + k, i * sections + (k + 1) % sections
    b0, b1 = a0 + sections, a1 + sections
    faces = [np.stack([a0, a1, b1], -1).reshape(-1, 3), np.stack([a0, b1, b0], -1).reshape(-1, 3)]
    k = np.arange(sections)
    start, end = n * sections, n * sections + 1
    faces.append(np.stack([np.full(sections, start), (k + 1) % sections, k], 1))
    last = (n - 1) * sections
    faces.append(np.stack([np.full(sections, end), last + k, last + (k + 1) % sections], 1))
    return vertices, np.concatenate(faces)


def _visual_mesh(params: MugParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body shell plus handle tube for rendering: (vertices, faces, uv), uv cylindrical on M's z."""
    v_body, f_body, uv_body = _revolved_shell(params, 64)
    v_handle, f_handle = _handle_tube(params, 16)
    uv_handle = np.stack([np.arctan2(v_handle[:, 1], v_handle[:, 0]) / (2 * np.pi) % 1.0,
                          v_handle[:, 2] / params.height], 1)
    vertices = np.concatenate([v_body, v_handle])
    faces = np.concatenate([f_body, f_handle + len(v_body)])
    return vertices, faces, np.concatenate([uv_body, uv_handle])


def mug_trimesh(params: MugParams) -> trimesh.Trimesh:
    """Watertight surface of the mug in M: two closed shells (cup and handle) that overlap where
    the handle meets the wall (no boolean union: trimesh has no backend for one here)."""
    vertices, faces, _ = _visual_mesh(params)
    return trimesh.Trimesh(vertices, faces, process=True)


def _inertia(params: MugParams) -> tuple[np.ndarray, np.ndarray]:
    """CoM [m] and diagonal inertia [kg m^2] of a thin cylindrical shell of the mug's size."""
    r, h, m = params.outer_radius(params.height / 2.0), params.height, params.mass
    return np.array([0.0, 0.0, 0.45 * h]), m * np.array(
        [r**2 / 2 + h**2 / 12, r**2 / 2 + h**2 / 12, r**2])


def _add_collision_geom(body: mujoco.MjsBody, params: MugParams, **kwargs) -> mujoco.MjsGeom:
    return body.add_geom(group=COLLISION_GROUP, friction=[params.friction, 0.005, 0.0001],
                         solref=list(OBJECT_SOLREF), **kwargs)


def add_mug(
    spec: mujoco.MjSpec,
    parent: mujoco.MjsBody,
    name: str,
    params: MugParams,
    texture: TextureSpec,
    pos: np.ndarray,
    quat: np.ndarray | tuple[float, ...] = (1.0, 0.0, 0.0, 0.0),
) -> mujoco.MjsBody:
    """Add mug `name` (a free body at X_PM = (pos [m], quat w-x-y-z)) under `parent` of `spec`.

    `spec` is needed for the mesh, texture and material assets (an MjsBody does not expose its
    spec). Geoms are named `<name>_bottom`, `<name>_wall_<k>`, `<name>_handle_<k>`,
    `<name>_visual`; keypoints are sites `<name>_<keypoint>` (group 5).
    """
    body = parent.add_body(name=name, pos=list(pos), quat=list(quat))
    body.add_freejoint(name=f"{name}_free")
    body.explicitinertial = True
    body.mass = params.mass
    body.ipos, body.inertia = (list(v) for v in _inertia(params))

    _add_collision_geom(body, params, name=f"{name}_bottom", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                        size=[params.outer_radius(0.0), params.bottom_thickness / 2.0, 0.0],
                        pos=[0.0, 0.0, params.bottom_thickness / 2.0])
    for k, (half, pos_box, quat_box) in enumerate(_wall_box_frames(params)):
        _add_collision_geom(body, params, name=f"{name}_wall_{k}", type=mujoco.mjtGeom.mjGEOM_BOX,
                            size=list(half), pos=list(pos_box), quat=list(quat_box))
    points = handle_centreline(params, N_HANDLE_CAPSULES + 1)
    for k, (a, b) in enumerate(zip(points[:-1], points[1:])):
        _add_collision_geom(body, params, name=f"{name}_handle_{k}",
                            type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=[*a, *b],
                            size=[params.handle_thickness / 2.0, 0.0, 0.0])

    vertices, faces, uv = _visual_mesh(params)
    spec.add_mesh(name=f"{name}_mesh", uservert=vertices.ravel().tolist(),
                  userface=faces.ravel().tolist(), usertexcoord=uv.ravel().tolist())
    add_material(spec, f"{name}_material", texture)
    body.add_geom(name=f"{name}_visual", type=mujoco.mjtGeom.mjGEOM_MESH,
                  meshname=f"{name}_mesh", material=f"{name}_material", group=VISUAL_GROUP,
                  contype=0, conaffinity=0)

    for keypoint, p_MK in mug_keypoints(params).items():
        body.add_site(name=f"{name}_{keypoint}", pos=list(p_MK), size=[0.004, 0.0, 0.0], group=5)
    return body
