"""kPAM task specs: TOML text -> typed ``TaskSpec`` -> terms for one request's keypoints and frames.

A spec names the keypoints it needs and lists terms; each term's targets are expressed in a
``frame``: ``world`` or a scene fixture site (``shelf_surface``, ``rack_peg_tip``…) whose X_WF the
request supplies. Every mistake is a ``KpamError(INVALID_FIELD)`` naming the field and the fix.
"""

from __future__ import annotations

import enum
import tomllib
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ErrorCode, KpamError
from common.geometry import apply, make_X
from services.planner.kpam.pose import exp_so3
from services.planner.kpam.terms import AxisAlignment, HalfSpace, KeypointL2, OrientedTarget, PointTarget, PointToPlane, Term

TASKS_DIR = Path(__file__).resolve().parents[3] / "common" / "tasks"
WORLD = "world"
MIN_NORM = 1e-9  # [-] or [m] shortest axis, normal or keypoint separation accepted


class TermKind(str, enum.Enum):
    POINT_TARGET = "point_target"  # (3.1)
    AXIS_ALIGNMENT = "axis_alignment"  # (3.2, 3.3; 5.5 with a tolerance)
    KEYPOINT_L2 = "keypoint_l2"  # (3.5)
    HALF_SPACE = "half_space"  # (3.6)
    POINT_TO_PLANE = "point_to_plane"  # (3.7)
    ORIENTED_TARGET = "oriented_target"  # (5.4-5.6)


def _invalid(path: str, why: str) -> KpamError:
    return KpamError(ErrorCode.INVALID_FIELD, f"{path}: {why}")


class TomlTable:
    """Reads one TOML table, naming ``path.key`` in every error; ``done()`` refuses unknown keys."""

    def __init__(self, data: Any, path: str):
        if not isinstance(data, dict):
            raise _invalid(path, f"expected a table, got {type(data).__name__}")
        self.data, self.path, self.used = data, path, set()

    def get(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise _invalid(f"{self.path}.{key}", "missing; add it")
            return default
        return self.data[key]

    def text(self, key: str, default: Any = ...) -> str:
        value = self.get(key, default)
        if not isinstance(value, str) or not value:
            raise _invalid(f"{self.path}.{key}", f"expected a non-empty string, got {value!r}")
        return value

    def names(self, key: str, default: Any = ...) -> tuple[str, ...]:
        value = self.get(key, default)
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise _invalid(f"{self.path}.{key}", f"expected a list of names, got {value!r}")
        if len(set(value)) != len(value):
            raise _invalid(f"{self.path}.{key}", f"names repeat in {value}")
        return tuple(value)

    def number(self, key: str, default: Any = ..., lo: float = 0.0) -> float:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < lo:
            raise _invalid(f"{self.path}.{key}", f"expected a finite number >= {lo}, got {value!r}")
        return float(value)

    def vectors(self, key: str, shape: tuple[int, ...], default: Any = ..., nonzero: bool = False) -> np.ndarray:
        value = self.get(key, default)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            arr = np.zeros(0)
        if arr.shape != shape or not np.isfinite(arr).all():
            raise _invalid(f"{self.path}.{key}", f"expected finite numbers of shape {shape}, got {value!r}")
        if nonzero and np.linalg.norm(arr) < MIN_NORM:
            raise _invalid(f"{self.path}.{key}", "zero-length direction; give a nonzero vector")
        return arr

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise _invalid(self.path, f"unknown keys {unknown}")


@dataclass(frozen=True)
class Frames:
    """What a spec's terms resolve against: fixture frames, keypoint stack indices, oriented rotations."""

    X_WF: dict[str, np.ndarray]
    index: dict[str, int]
    R_WK: dict[str, np.ndarray]

    def X(self, frame: str, path: str) -> np.ndarray:
        if frame == WORLD:
            return np.eye(4)
        if frame not in self.X_WF:
            raise _invalid(f"{path}.frame", f"frame {frame!r} missing from the request's fixture frames "
                           f"{sorted(self.X_WF)}; pass its X_WF (the site's pose) or use {WORLD!r}")
        return self.X_WF[frame]


@dataclass(frozen=True)
class TermSpec:
    """Common to every term: its name, kind, the frame its targets are in, and where it was read."""

    name: str
    kind: TermKind
    frame: str
    path: str

    def keypoints(self) -> tuple[str, ...]:
        raise NotImplementedError

    def build(self, frames: Frames) -> Term:
        raise NotImplementedError


@dataclass(frozen=True)
class PointTargetSpec(TermSpec):
    keypoint: str
    target_F: np.ndarray  # [m]
    tolerance: float  # [m]

    def keypoints(self):
        return (self.keypoint,)

    def build(self, frames):
        return PointTarget(self.name, frames.index[self.keypoint], apply(frames.X(self.frame, self.path), self.target_F), self.tolerance)


@dataclass(frozen=True)
class AxisAlignmentSpec(TermSpec):
    keypoint_from: str
    keypoint_to: str
    axis_F: np.ndarray  # unit
    weight: float
    tolerance: float | None  # [rad]; None: a cost only

    def keypoints(self):
        return (self.keypoint_from, self.keypoint_to)

    def build(self, frames):
        return AxisAlignment(self.name, frames.index[self.keypoint_from], frames.index[self.keypoint_to],
                             frames.X(self.frame, self.path)[:3, :3] @ self.axis_F, self.weight, self.tolerance)


@dataclass(frozen=True)
class KeypointL2Spec(TermSpec):
    keypoint_names: tuple[str, ...]
    targets_F: np.ndarray  # (k, 3) [m]
    weight: float

    def keypoints(self):
        return self.keypoint_names

    def build(self, frames):
        return KeypointL2(self.name, np.array([frames.index[k] for k in self.keypoint_names]),
                          apply(frames.X(self.frame, self.path), self.targets_F), self.weight)


@dataclass(frozen=True)
class PlaneSpec(TermSpec):
    """A half-space <n, p_F> <= offset (``tolerance`` [m]) or a plane <n, p_F> = offset as a cost (``weight``)."""

    keypoint_names: tuple[str, ...]
    normal_F: np.ndarray  # unit
    offset: float  # [m]
    tolerance_or_weight: float

    def keypoints(self):
        return self.keypoint_names

    def build(self, frames):
        X_WF = frames.X(self.frame, self.path)
        n_W = X_WF[:3, :3] @ self.normal_F
        indices = np.array([frames.index[k] for k in self.keypoint_names])
        term = HalfSpace if self.kind is TermKind.HALF_SPACE else PointToPlane
        return term(self.name, indices, n_W, self.offset + float(n_W @ X_WF[:3, 3]), self.tolerance_or_weight)


@dataclass(frozen=True)
class OrientedTargetSpec(TermSpec):
    keypoint: str  # an oriented keypoint
    X_FT: np.ndarray  # target frame in F
    tolerance: float  # [m]
    rot_tolerance: float  # [rad]

    def keypoints(self):
        return (self.keypoint,)

    def build(self, frames):
        return OrientedTarget(self.name, frames.index[self.keypoint], frames.R_WK[self.keypoint],
                              frames.X(self.frame, self.path) @ self.X_FT, self.tolerance, self.rot_tolerance)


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
            raise _invalid(f"{t.path}.to", f"the axis needs two different keypoints, got {spec.keypoint_to!r} twice")
        return spec
    if kind in (TermKind.HALF_SPACE, TermKind.POINT_TO_PLANE):
        normal = t.vectors("normal", (3,), nonzero=True)
        size = np.linalg.norm(normal)
        last = t.number("tolerance", 1e-6) if kind is TermKind.HALF_SPACE else t.number("weight", 1.0)
        return PlaneSpec(**common, keypoint_names=t.names("keypoints"), normal_F=normal / size,
                         offset=t.number("offset", 0.0, lo=-np.inf) / size, tolerance_or_weight=last)
    if kind is TermKind.KEYPOINT_L2:
        names = t.names("keypoints")
        return KeypointL2Spec(**common, keypoint_names=names, targets_F=t.vectors("targets", (len(names), 3)),
                              weight=t.number("weight", 1.0))
    X_FT = make_X(exp_so3(t.vectors("rotvec", (3,), [0.0, 0.0, 0.0])), t.vectors("position", (3,)))
    return OrientedTargetSpec(**common, keypoint=t.text("keypoint"), X_FT=X_FT, tolerance=t.number("tolerance", 1e-4),
                              rot_tolerance=t.number("rot_tolerance", 1e-3))


@dataclass(frozen=True)
class TaskSpec:
    """A task: the keypoints (and oriented keypoints) it reads and its terms."""

    name: str
    description: str
    keypoints: tuple[str, ...]
    oriented_keypoints: tuple[str, ...]
    terms: tuple[TermSpec, ...]

    def build(self, keypoints_W: dict[str, np.ndarray], X_WK: dict[str, np.ndarray],
              X_WF: dict[str, np.ndarray]) -> tuple[list[Term], np.ndarray]:
        """The terms for one request and the keypoint stack (N, 3) [m] they index (oriented origins last)."""
        for names, given, field in ((self.keypoints, keypoints_W, "keypoints_W"), (self.oriented_keypoints, X_WK, "oriented_keypoints_W")):
            missing = [k for k in names if k not in given]
            if missing:
                raise _invalid(field, f"task {self.name!r} needs keypoints {missing}, got {sorted(given)}")
        p_W = np.array([keypoints_W[k] for k in self.keypoints] + [X_WK[k][:3, 3] for k in self.oriented_keypoints], dtype=float)
        frames = Frames(X_WF, {k: i for i, k in enumerate(self.keypoints + self.oriented_keypoints)},
                        {k: X_WK[k][:3, :3] for k in self.oriented_keypoints})
        for spec in self.terms:
            if isinstance(spec, AxisAlignmentSpec):
                gap = np.linalg.norm(p_W[frames.index[spec.keypoint_to]] - p_W[frames.index[spec.keypoint_from]])
                if gap < MIN_NORM:
                    raise _invalid("keypoints_W", f"{spec.keypoint_from!r} and {spec.keypoint_to!r} coincide, so the axis of "
                                   f"{spec.name!r} is undefined; check the keypoint detections")
        terms = [spec.build(frames) for spec in self.terms]
        _check_point_targets(terms, self.terms)
        return terms, p_W


def _check_point_targets(terms: list[Term], specs: tuple[TermSpec, ...]) -> None:
    """Two point targets on one keypoint must agree within their tolerances."""
    seen: dict[int, tuple[PointTarget, TermSpec]] = {}
    for term, spec in zip(terms, specs):
        if isinstance(term, PointTarget):
            if term.index in seen:
                other, other_spec = seen[term.index]
                gap = np.linalg.norm(term.target_W - other.target_W)
                if gap > term.tolerance + other.tolerance:
                    raise _invalid(f"{spec.path}.target", f"contradicts {other_spec.path} ({other.name!r}): both put "
                                   f"{spec.keypoints()[0]!r} on targets {gap:.4g} m apart; drop one or make it a keypoint_l2 cost")
            seen[term.index] = (term, spec)


def task_path(name: str) -> Path:
    """``common/tasks/<name>.toml``; INVALID_FIELD listing the known tasks when there is none."""
    path = TASKS_DIR / f"{name}.toml"
    if "/" in name or not path.is_file():
        known = sorted(p.stem for p in TASKS_DIR.glob("*.toml"))
        raise _invalid("task", f"no task {name!r}; known tasks are {known} (or send the spec text)")
    return path


def parse_spec(text: str, source: str = "spec") -> TaskSpec:
    """A TaskSpec from TOML text; ``source`` names it in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _invalid(source, f"not valid TOML: {exc}") from None
    top = TomlTable(data, source)
    name = top.text("name")
    keypoints = top.names("keypoints")
    oriented = top.names("oriented_keypoints", [])
    both = set(keypoints) & set(oriented)
    if both:
        raise _invalid(f"{source}.oriented_keypoints", f"{sorted(both)} also listed in keypoints; list each once")
    raw_terms = top.get("terms")
    if not isinstance(raw_terms, list) or not raw_terms:
        raise _invalid(f"{source}.terms", "expected at least one [[terms]] table")
    terms, names = [], set()
    for i, raw in enumerate(raw_terms):
        t = TomlTable(raw, f"{source}.terms[{i}]")
        term_name = t.text("name")
        if term_name in names:
            raise _invalid(f"{t.path}.name", f"{term_name!r} repeats; term names must be unique")
        kind_text = t.text("kind")
        try:
            kind = TermKind(kind_text)
        except ValueError:
            raise _invalid(f"{t.path}.kind", f"unknown kind {kind_text!r}; one of {[k.value for k in TermKind]}") from None
        term = _term(t, term_name, kind, t.text("frame", WORLD))
        t.done()
        allowed = oriented if kind is TermKind.ORIENTED_TARGET else keypoints
        unknown = [k for k in term.keypoints() if k not in allowed]
        if unknown:
            listed = "oriented_keypoints" if kind is TermKind.ORIENTED_TARGET else "keypoints"
            raise _invalid(t.path, f"unknown keypoints {unknown}; the task's {listed} are {list(allowed)}")
        names.add(term_name)
        terms.append(term)
    description = top.get("description", "")
    top.used.add("episode")  # how the task is executed and scored: services/task_episode.py reads it
    top.done()
    return TaskSpec(name, str(description), keypoints, oriented, tuple(terms))


@lru_cache(maxsize=32)
def load_task(name: str) -> TaskSpec:
    """The spec ``common/tasks/<name>.toml``."""
    return parse_spec(task_path(name).read_text(), name)
