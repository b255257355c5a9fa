"""Static fixtures built with MjSpec: table, shelf, mug rack, open container.

Each adds one static body (no joint) named `name` under `parent`, made of primitives in geom group
0 (rendered and colliding), and marks the frames a task needs with sites `<name>_<frame>` in group 5.
The table top is the z = 0 plane of the world; other fixtures take their pose on it.
"""

from __future__ import annotations

import mujoco
import numpy as np

from common.errors import ErrorCode, KpamError
from common.messages import FixtureKind, FixtureSpec
from common.objects.contact import FIXTURE_SOLREF

PEG_RADIUS = 0.006  # [m] below half the smallest mug handle opening (mug.OPENING[0] = 1.5 cm)
_SITE_SIZE = [0.006, 0.0, 0.0]
_WOOD = [0.55, 0.42, 0.3, 1.0]
_GREY = [0.6, 0.6, 0.62, 1.0]


def _box(body: mujoco.MjsBody, name: str, half: list[float], pos: list[float], rgba: list[float]):
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=half, pos=pos, rgba=rgba,
                  solref=list(FIXTURE_SOLREF))


def _yaw_quat(yaw: float) -> list[float]:
    """Quaternion (w, x, y, z) of a rotation by `yaw` [rad] about world z."""
    return [np.cos(yaw / 2.0), 0.0, 0.0, np.sin(yaw / 2.0)]


def add_table(
    parent: mujoco.MjsBody,
    name: str = "table",
    x_min: float = 0.2,  # [m]
    x_max: float = 1.1,  # [m]
    y_min: float = -0.6,  # [m]
    y_max: float = 0.6,  # [m]
    thickness: float = 0.04,  # [m]
) -> mujoco.MjsBody:
    """A table top whose upper surface is z = 0, in front of the robot. Site `<name>_surface`."""
    centre = [0.5 * (x_min + x_max), 0.5 * (y_min + y_max), 0.0]
    body = parent.add_body(name=name, pos=centre)
    half = [0.5 * (x_max - x_min), 0.5 * (y_max - y_min), thickness / 2.0]
    _box(body, f"{name}_top", half, [0.0, 0.0, -thickness / 2.0], _WOOD)
    body.add_site(name=f"{name}_surface", size=_SITE_SIZE, group=5)
    return body


def add_shelf(
    parent: mujoco.MjsBody,
    name: str,
    pos: np.ndarray,  # [m] centre of the board's upper surface, in the parent frame
    yaw: float = 0.0,  # [rad]
    half_size: tuple[float, float] = (0.12, 0.2),  # [m] board half extents in x, y
    thickness: float = 0.02,  # [m]
) -> mujoco.MjsBody:
    """A raised board on two side supports reaching down to z = 0. Site `<name>_surface` at the
    centre of the board's upper surface."""
    body = parent.add_body(name=name, pos=list(pos), quat=_yaw_quat(yaw))
    hx, hy = half_size
    _box(body, f"{name}_board", [hx, hy, thickness / 2.0], [0.0, 0.0, -thickness / 2.0], _WOOD)
    support_half_z = (pos[2] - thickness) / 2.0
    for side, sign in (("left", 1.0), ("right", -1.0)):
        _box(body, f"{name}_support_{side}", [hx, thickness / 2.0, support_half_z],
             [0.0, sign * (hy - thickness / 2.0), -thickness - support_half_z], _WOOD)
    body.add_site(name=f"{name}_surface", size=_SITE_SIZE, group=5)
    return body


def add_mug_rack(
    parent: mujoco.MjsBody,
    name: str,
    pos: np.ndarray,  # [m] centre of the base plate's underside, on the table
    yaw: float = 0.0,  # [rad] the peg points along the rack's +x
    peg_height: float = 0.2,  # [m] height of the peg's root above the table
    peg_length: float = 0.09,  # [m]
    peg_tilt: float = np.radians(15.0),  # [rad] upward tilt of the peg from horizontal
    peg_radius: float = PEG_RADIUS,  # [m]
    post_radius: float = 0.012,  # [m]
) -> mujoco.MjsBody:
    """A vertical post on a base plate with one capsule peg. Sites `<name>_peg_root` (on the post's
    surface) and `<name>_peg_tip` (end of the peg's axis), both with +x along the peg."""
    body = parent.add_body(name=name, pos=list(pos), quat=_yaw_quat(yaw))
    plate = 0.01  # [m] base plate thickness
    _box(body, f"{name}_base", [0.08, 0.08, plate / 2.0], [0.0, 0.0, plate / 2.0], _GREY)
    post_top = peg_height + 0.04
    body.add_geom(name=f"{name}_post", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=[post_radius, (post_top - plate) / 2.0, 0.0],
                  pos=[0.0, 0.0, (post_top + plate) / 2.0], rgba=_GREY, solref=list(FIXTURE_SOLREF))
    axis = np.array([np.cos(peg_tilt), 0.0, np.sin(peg_tilt)])
    root = np.array([post_radius, 0.0, peg_height])
    tip = root + peg_length * axis
    body.add_geom(name=f"{name}_peg", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[peg_radius, 0, 0],
                  fromto=[*(root - post_radius * axis), *tip], rgba=_GREY,
                  solref=list(FIXTURE_SOLREF))
    quat_peg = [np.cos(-peg_tilt / 2.0), 0.0, np.sin(-peg_tilt / 2.0), 0.0]  # x along the peg
    body.add_site(name=f"{name}_peg_root", pos=list(root), quat=quat_peg, size=_SITE_SIZE, group=5)
    body.add_site(name=f"{name}_peg_tip", pos=list(tip), quat=quat_peg, size=_SITE_SIZE, group=5)
    return body


def add_container(
    parent: mujoco.MjsBody,
    name: str,
    pos: np.ndarray,  # [m] centre of the container's underside, on the table
    yaw: float = 0.0,  # [rad]
    inner_half_size: tuple[float, float] = (0.1, 0.14),  # [m] inside half extents in x, y
    height: float = 0.08,  # [m] outer height
    wall: float = 0.008,  # [m] wall and floor thickness
) -> mujoco.MjsBody:
    """An open box of five boxes. Sites `<name>_floor` (centre of the inside floor) and
    `<name>_opening` (centre of the open top)."""
    body = parent.add_body(name=name, pos=list(pos), quat=_yaw_quat(yaw))
    hx, hy = inner_half_size
    _box(body, f"{name}_floor", [hx + wall, hy + wall, wall / 2.0], [0.0, 0.0, wall / 2.0], _GREY)
    half_z, z = (height - wall) / 2.0, (height + wall) / 2.0
    for side, sign in (("px", 1.0), ("nx", -1.0)):
        _box(body, f"{name}_wall_{side}", [wall / 2.0, hy + wall, half_z],
             [sign * (hx + wall / 2.0), 0.0, z], _GREY)
    for side, sign in (("py", 1.0), ("ny", -1.0)):
        _box(body, f"{name}_wall_{side}", [hx, wall / 2.0, half_z],
             [0.0, sign * (hy + wall / 2.0), z], _GREY)
    body.add_site(name=f"{name}_floor", pos=[0.0, 0.0, wall], size=_SITE_SIZE, group=5)
    body.add_site(name=f"{name}_opening", pos=[0.0, 0.0, height], size=_SITE_SIZE, group=5)
    return body


PLACED_FIXTURES = {FixtureKind.SHELF: add_shelf, FixtureKind.MUG_RACK: add_mug_rack, FixtureKind.CONTAINER: add_container}


def add_fixture(world: mujoco.MjsBody, f: FixtureSpec) -> mujoco.MjsBody:
    """The fixture ``f`` under ``world``. Fixtures stand on the table: X_WF may only translate and turn about z
    (the table defines z = 0); a pose or size that breaks this is an INVALID_FIELD error naming the fixture."""
    R = f.X_WF[:3, :3]
    if abs(R[2, 2] - 1.0) > 1e-9:
        raise KpamError(ErrorCode.INVALID_FIELD, f"fixture {f.name!r}: X_WF may only rotate about world z")
    try:
        if f.kind is FixtureKind.TABLE:
            if np.abs(f.X_WF - np.eye(4)).max() > 1e-9:
                raise KpamError(ErrorCode.INVALID_FIELD, f"table {f.name!r}: X_WF must be identity (its top is z = 0); "
                                "size it with x_min, x_max, y_min, y_max, thickness")
            return add_table(world, f.name, **f.size)
        return PLACED_FIXTURES[f.kind](world, f.name, pos=f.X_WF[:3, 3], yaw=float(np.arctan2(R[1, 0], R[0, 0])), **f.size)
    except TypeError as exc:
        raise KpamError(ErrorCode.INVALID_FIELD, f"fixture {f.name!r} size: {exc}") from exc


def near_fixtures(points_W: np.ndarray, fixtures: list[FixtureSpec], margin: float,
                  kinds: frozenset[FixtureKind] = frozenset(FixtureKind) - {FixtureKind.TABLE}) -> np.ndarray:
    """(N,) bool: which of ``points_W`` (N, 3) [m] lie within ``margin`` [m] of a primitive of the ``fixtures`` of
    ``kinds`` (every kind but the table by default), each grown by ``margin``: a box in its frame, a cylinder or
    capsule about its axis."""
    spec = mujoco.MjSpec()
    for f in fixtures:
        if f.kind in kinds:
            add_fixture(spec.worldbody, f)
    m = spec.compile()
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    near = np.zeros(len(points_W), bool)
    for g in range(m.ngeom):
        if m.geom_group[g] != 0:
            continue
        p = (np.asarray(points_W, float) - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)  # in the geom's frame
        size, kind = m.geom_size[g], m.geom_type[g]
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            near |= np.all(np.abs(p) <= size + margin, axis=1)
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            near |= (np.hypot(p[:, 0], p[:, 1]) <= size[0] + margin) & (np.abs(p[:, 2]) <= size[1] + margin)
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            axial = np.clip(p[:, 2], -size[1], size[1])
            near |= np.linalg.norm(p - np.column_stack([np.zeros((len(p), 2)), axial]), axis=1) <= size[0] + margin
        else:
            raise ValueError(f"fixture geom {m.geom(g).name!r}: type {mujoco.mjtGeom(kind).name} is not handled here")
    return near
