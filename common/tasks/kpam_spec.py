"""The kPAM terms of a task file, as data: ``[[terms]]`` tables -> a typed ``TaskSpec``.

A task may instead be a ``[turn]`` (``TurnSpec``): T_action turns the object about the vertical and shifts it on
its support, in closed form (height and roll kept: a lying object is set down resting as it lay). Costs and
constraints on keypoints cannot say "keep the height": a lying mug's keypoints' heights depend on the instance.

A spec names the keypoints it needs and lists terms; each term's targets are expressed in a
``frame``: ``world`` or a scene fixture site (``shelf_surface``, ``rack_peg_tip``…) whose X_WF the
request supplies. Every mistake is a ``KpamError(INVALID_FIELD)`` naming the field and the fix. The
planner turns a spec into solver terms (``services.planner.kpam.build``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from common.geometry import make_X
from common.tasks.toml_table import TomlTable, invalid

WORLD = "world"


def fixture_frame(X_WF: dict[str, np.ndarray], frame: str, path: str) -> np.ndarray:
    """X_WF of ``frame`` among a scene's fixture frames, or the identity for ``world``; INVALID_FIELD naming
    ``path`` where the scene has no such site."""
    if frame == WORLD:
        return np.eye(4)
    if frame not in X_WF:
        raise invalid(f"{path}.frame", f"frame {frame!r} missing from the fixture frames {sorted(X_WF)}; pass its X_WF "
                      f"(the site's pose) or use {WORLD!r}")
    return X_WF[frame]


class TermKind(str, enum.Enum):
    POINT_TARGET = "point_target"  # (3.1)
    AXIS_ALIGNMENT = "axis_alignment"  # (3.2, 3.3; 5.5 with a tolerance)
    KEYPOINT_L2 = "keypoint_l2"  # (3.5)
    HALF_SPACE = "half_space"  # (3.6)
    POINT_TO_PLANE = "point_to_plane"  # (3.7)
    ORIENTED_TARGET = "oriented_target"  # (5.4-5.6)
    GEOMETRY_HALF_SPACE = "geometry_half_space"  # (4.3) <n, T p> <= b for every point of the object's convex hull


@dataclass(frozen=True)
class TermSpec:
    """Common to every term: its name, kind, the frame its targets are in, and where it was read."""

    name: str
    kind: TermKind
    frame: str
    path: str

    def keypoints(self) -> tuple[str, ...]:
        raise NotImplementedError


@dataclass(frozen=True)
class PointTargetSpec(TermSpec):
    keypoint: str
    target_F: np.ndarray  # [m]
    tolerance: float  # [m]

    def keypoints(self):
        return (self.keypoint,)


@dataclass(frozen=True)
class AxisAlignmentSpec(TermSpec):
    keypoint_from: str
    keypoint_to: str
    axis_F: np.ndarray  # unit
    weight: float
    tolerance: float | None  # [rad]; None: a cost only

    def keypoints(self):
        return (self.keypoint_from, self.keypoint_to)


@dataclass(frozen=True)
class KeypointL2Spec(TermSpec):
    keypoint_names: tuple[str, ...]
    targets_F: np.ndarray  # (k, 3) [m]
    weight: float

    def keypoints(self):
        return self.keypoint_names


@dataclass(frozen=True)
class PlaneSpec(TermSpec):
    """A half-space <n, p_F> <= offset (``tolerance`` [m]) or a plane <n, p_F> = offset as a cost (``weight``),
    on listed keypoints or (GEOMETRY_HALF_SPACE, no keypoints) on the object's geometry."""

    keypoint_names: tuple[str, ...]
    normal_F: np.ndarray  # unit
    offset: float  # [m]
    tolerance_or_weight: float

    def keypoints(self):
        return self.keypoint_names


@dataclass(frozen=True)
class OrientedTargetSpec(TermSpec):
    keypoint: str  # an oriented keypoint
    X_FT: np.ndarray  # target frame in F
    tolerance: float  # [m]
    rot_tolerance: float  # [rad]

    def keypoints(self):
        return (self.keypoint,)


def _term(t: TomlTable, name: str, kind: TermKind, frame: str) -> TermSpec:
    common = dict(name=name, kind=kind, frame=frame, path=t.path)
    if kind is TermKind.POINT_TARGET:
        return PointTargetSpec(**common, keypoint=t.text("keypoint"), target_F=t.vectors("target", (3,)),
                               tolerance=t.number("tolerance", 1e-4))
    if kind is TermKind.AXIS_ALIGNMENT:
        axis = t.vectors("target_axis", (3,), nonzero=True)
        tolerance = t.get("tolerance", None)
        spec = AxisAlignmentSpec(**common, keypoint_from=t.text("from"), keypoint_to=t.text("to"),
                                 axis_F=axis / np.linalg.norm(axis), weight=t.number("weight", 1.0),
                                 tolerance=None if tolerance is None else t.number("tolerance"))
        if spec.keypoint_from == spec.keypoint_to:
            raise invalid(f"{t.path}.to", f"the axis needs two different keypoints, got {spec.keypoint_to!r} twice")
        return spec
    if kind in (TermKind.HALF_SPACE, TermKind.POINT_TO_PLANE, TermKind.GEOMETRY_HALF_SPACE):
        normal = t.vectors("normal", (3,), nonzero=True)
        size = np.linalg.norm(normal)
        last = t.number("weight", 1.0) if kind is TermKind.POINT_TO_PLANE else t.number("tolerance", 1e-6)
        names = () if kind is TermKind.GEOMETRY_HALF_SPACE else t.names("keypoints")
        return PlaneSpec(**common, keypoint_names=names, normal_F=normal / size,
                         offset=t.number("offset", 0.0, lo=-np.inf) / size, tolerance_or_weight=last)
    if kind is TermKind.KEYPOINT_L2:
        names = t.names("keypoints")
        return KeypointL2Spec(**common, keypoint_names=names, targets_F=t.vectors("targets", (len(names), 3)),
                              weight=t.number("weight", 1.0))
    rotation = Rotation.from_rotvec(t.vectors("rotvec", (3,), [0.0, 0.0, 0.0])).as_matrix()
    X_FT = make_X(rotation, t.vectors("position", (3,)))
    return OrientedTargetSpec(**common, keypoint=t.text("keypoint"), X_FT=X_FT, tolerance=t.number("tolerance", 1e-4),
                              rot_tolerance=t.number("rot_tolerance", 1e-3))


@dataclass(frozen=True)
class TurnSpec:
    """T_action as a turn about the vertical (+z of ``frame``) and a shift in its xy plane: ``keypoint_from`` to
    ``keypoint_to``, projected on that plane, turned onto ``axis_F`` (unit, in the plane), then ``keypoint_from``
    moved to ``target_F`` (x, y); the height and every tilt unchanged."""

    frame: str
    keypoint_from: str
    keypoint_to: str
    axis_F: np.ndarray  # (3,) unit, z = 0
    target_F: np.ndarray  # (2,) [m]
    path: str

    def keypoints(self):
        return (self.keypoint_from, self.keypoint_to)


def _turn(t: TomlTable) -> TurnSpec:
    axis = t.vectors("axis", (2,), nonzero=True)
    spec = TurnSpec(t.text("frame", WORLD), t.text("from"), t.text("to"), np.append(axis / np.linalg.norm(axis), 0.0),
                    t.vectors("target", (2,)), t.path)
    if spec.keypoint_from == spec.keypoint_to:
        raise invalid(f"{t.path}.to", f"the axis needs two different keypoints, got {spec.keypoint_to!r} twice")
    t.done()
    return spec


@dataclass(frozen=True)
class TaskSpec:
    """A task's kPAM part: the keypoints (and oriented keypoints) it reads and its terms, or its turn."""

    name: str
    description: str
    keypoints: tuple[str, ...]
    oriented_keypoints: tuple[str, ...]
    terms: tuple[TermSpec, ...]
    turn: TurnSpec | None = None  # T_action in closed form instead of terms


def parse_kpam(top: TomlTable) -> TaskSpec:
    """The kPAM part of a task file's top table (``name``, ``keypoints``, ``[[terms]]``…); the caller
    reads the rest of ``top`` and calls ``top.done()``."""
    source = top.path
    name = top.text("name")
    keypoints = top.names("keypoints")
    oriented = top.names("oriented_keypoints", [])
    both = set(keypoints) & set(oriented)
    if both:
        raise invalid(f"{source}.oriented_keypoints", f"{sorted(both)} also listed in keypoints; list each once")
    raw_terms, raw_turn = top.get("terms", None), top.get("turn", None)
    if raw_turn is not None:
        if raw_terms is not None:
            raise invalid(f"{source}.turn", "a task is either [[terms]] or a [turn], not both")
        turn = _turn(TomlTable(raw_turn, f"{source}.turn"))
        unknown = [k for k in turn.keypoints() if k not in keypoints]
        if unknown:
            raise invalid(turn.path, f"unknown keypoints {unknown}; the task's keypoints are {list(keypoints)}")
        return TaskSpec(name, str(top.get("description", "")), keypoints, oriented, (), turn)
    if not isinstance(raw_terms, list) or not raw_terms:
        raise invalid(f"{source}.terms", "expected at least one [[terms]] table (or a [turn])")
    terms, names = [], set()
    for i, raw in enumerate(raw_terms):
        t = TomlTable(raw, f"{source}.terms[{i}]")
        term_name = t.text("name")
        if term_name in names:
            raise invalid(f"{t.path}.name", f"{term_name!r} repeats; term names must be unique")
        kind_text = t.text("kind")
        try:
            kind = TermKind(kind_text)
        except ValueError:
            raise invalid(f"{t.path}.kind", f"unknown kind {kind_text!r}; one of {[k.value for k in TermKind]}") from None
        term = _term(t, term_name, kind, t.text("frame", WORLD))
        t.done()
        allowed = oriented if kind is TermKind.ORIENTED_TARGET else keypoints
        unknown = [k for k in term.keypoints() if k not in allowed]
        if unknown:
            listed = "oriented_keypoints" if kind is TermKind.ORIENTED_TARGET else "keypoints"
            raise invalid(t.path, f"unknown keypoints {unknown}; the task's {listed} are {list(allowed)}")
        names.add(term_name)
        terms.append(term)
    description = top.get("description", "")
    return TaskSpec(name, str(description), keypoints, oriented, tuple(terms))
