"""The ``[episode]`` table of a task file: what a pick-and-place episode of the task is and how it is scored.

The kPAM terms of the same file (``services.planner.kpam.spec``) say where the keypoints must go;
this table says what the executor needs besides (the category, the approach) and what counts as
success, checked on the ground truth after release:

    [episode]
    category = "mug"
    approach_frame = "rack_peg_tip"
    approach_offset = [0.10, 0.0, 0.0]  # [m] approach pose = place pose shifted by this, in the frame's axes
    precise_keypoint = "handle_center"  # optional: the keypoint placed most precisely (grasps keep it near the pads)
    support_frame = "shelf_surface"     # optional: the surface the object is set on (its +z up); at the place
                                        # pose the gripper must stay clear above it

    [episode.insertion]            # optional: the place line is a guarded insertion
    force = 1.0                    # [N] a change of the wrist force along the line beyond this stops it (a contact)
    search = [0.0, 0.02, 0.016]    # [m] then it is tried again at offsets on a grid within this ellipsoid
    step = 0.004                   # [m] (semi-axes in the approach frame's axes), nearest first
    probe = [0.0, 0.0, -0.015]     # [m] in the approach frame: a line that arrives is probed by a guarded move
                                   # by this; only a contact on the way (the object engaged) ends the search

    [episode.yaw_search]           # optional: where no grasp reaches the place at kPAM's yaw, turn the place
    keypoint = "bottom_center"     # about the vertical (the frame's z) through where T_action puts this keypoint
    frame = "shelf_surface"        # (it must be a point target in this frame, and every other constraint
    angles_deg = [45, -45, 90]     # invariant under the turn: only the costs change)

    [[episode.success]]
    kind = "in_box"                # the keypoint lies in the box [lo, hi] of the frame
    keypoint = "handle_center"
    frame = "rack_peg_tip"
    lo = [-0.09, -0.02, -0.03]     # [m]
    hi = [0.0, 0.02, 0.01]         # [m]

    [[episode.success]]
    kind = "axis_within"           # the axis from -> to within max_angle_deg of axis, in the frame
    from = "bottom_center"
    to = "top_center"
    frame = "shelf_surface"
    axis = [0.0, 0.0, 1.0]
    max_angle_deg = 15.0

Placement errors (thesis fig. 3-8) are the final distances of the keypoints of the spec's
``point_target`` and ``keypoint_l2`` terms to their targets.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from common.errors import ErrorCode, KpamError
from common.geometry import apply, inv, make_X, rot_axis_angle
from common.objects.registry import get_category
from services.planner.kpam.spec import (
    WORLD,
    AxisAlignmentSpec,
    KeypointL2Spec,
    PlaneSpec,
    PointTargetSpec,
    TaskSpec,
    TomlTable,
    load_task,
    task_path,
)


def _frame(X_WF: dict[str, np.ndarray], frame: str) -> np.ndarray:
    if frame == WORLD:
        return np.eye(4)
    if frame not in X_WF:
        raise KpamError(ErrorCode.INVALID_FIELD, f"frame {frame!r} is not a fixture site of this scene: {sorted(X_WF)}")
    return X_WF[frame]


@dataclass(frozen=True)
class InBox:
    name: str
    keypoint: str
    frame: str
    lo_F: np.ndarray  # [m]
    hi_F: np.ndarray  # [m]

    def holds(self, keypoints_W: dict[str, np.ndarray], X_WF: dict[str, np.ndarray]) -> bool:
        p_F = apply(inv(_frame(X_WF, self.frame)), keypoints_W[self.keypoint])
        return bool(np.all(p_F >= self.lo_F) and np.all(p_F <= self.hi_F))


@dataclass(frozen=True)
class AxisWithin:
    name: str
    keypoint_from: str
    keypoint_to: str
    frame: str
    axis_F: np.ndarray  # unit
    max_angle: float  # [rad]

    def holds(self, keypoints_W: dict[str, np.ndarray], X_WF: dict[str, np.ndarray]) -> bool:
        v_W = keypoints_W[self.keypoint_to] - keypoints_W[self.keypoint_from]
        v_F = _frame(X_WF, self.frame)[:3, :3].T @ v_W
        cos = v_F @ self.axis_F / max(np.linalg.norm(v_F), 1e-12)
        return bool(np.arccos(np.clip(cos, -1.0, 1.0)) <= self.max_angle)


MAX_SEARCH_OFFSETS = 100  # an insertion search's grid is at most this many offsets


@dataclass(frozen=True)
class InsertionSpec:
    force: float  # [N]
    search_F: np.ndarray  # [m] semi-axes, in the approach frame (0: no search along that axis)
    step: float  # [m]
    probe_F: np.ndarray  # [m] the engagement probe, in the approach frame

    def grid_half_counts(self) -> np.ndarray:
        """Grid steps either side of zero along each axis."""
        return np.floor(self.search_F / self.step + 1e-9).astype(int)

    def offsets_F(self) -> list[np.ndarray]:
        """[m] the grid points within the search ellipsoid, zero first, by ellipsoidal distance."""
        n = self.grid_half_counts()
        grid = np.stack(np.meshgrid(*[np.arange(-k, k + 1) * self.step for k in n], indexing="ij"), axis=-1).reshape(-1, 3)
        scaled = np.divide(grid, self.search_F, out=np.zeros_like(grid), where=self.search_F > 0)
        norm = np.sum(scaled**2, axis=1)
        keep = np.flatnonzero(norm <= 1.0 + 1e-9)
        return [grid[i] for i in keep[np.argsort(norm[keep], kind="stable")]]


@dataclass(frozen=True)
class YawSearchSpec:
    """Turns of the place about the vertical z of ``frame`` through where T_action puts ``keypoint``."""

    keypoint: str
    frame: str
    angles: tuple[float, ...]  # [rad], tried in turn

    def turned(self, T_action: np.ndarray, keypoint_W: np.ndarray, X_WF: dict[str, np.ndarray]) -> list[np.ndarray]:
        """T_action turned by each of the angles, about the vertical through T_action's image of keypoint_W."""
        z_W = _frame(X_WF, self.frame)[:3, :3] @ [0.0, 0.0, 1.0]
        pivot_W = apply(T_action, keypoint_W)
        return [make_X(p=pivot_W) @ make_X(rot_axis_angle(z_W, a)) @ make_X(p=-pivot_W) @ T_action for a in self.angles]


@dataclass(frozen=True)
class EpisodeSpec:
    task: str
    category: str
    approach_frame: str
    approach_offset_F: np.ndarray  # [m]
    success: tuple[InBox | AxisWithin, ...]
    kpam: TaskSpec
    precise_keypoint: str = ""  # the keypoint the task places most precisely ("" for none)
    insertion: InsertionSpec | None = None  # the place line is a guarded insertion (None: a plain line)
    yaw_search: YawSearchSpec | None = None  # other yaws of the place, where none of the grasps reaches kPAM's
    support_frame: str = ""  # the frame whose z = 0 plane (+z up) the object is set on ("" for none)

    def height_over_support(self, X_WF: dict[str, np.ndarray], p_W: np.ndarray) -> float:
        """[m] the lowest of points ``p_W`` (N, 3) above the support plane (inf without one)."""
        if not self.support_frame:
            return float("inf")
        return float(apply(inv(_frame(X_WF, self.support_frame)), p_W)[:, 2].min())

    def approach_shift_W(self, X_WF: dict[str, np.ndarray]) -> np.ndarray:
        """[m] in W from the place pose to the approach pose."""
        return _frame(X_WF, self.approach_frame)[:3, :3] @ self.approach_offset_F

    def insertion_offsets_W(self, X_WF: dict[str, np.ndarray]) -> list[np.ndarray]:
        """[m] in W: where a blocked insertion is tried, in turn (the first is zero)."""
        R_WF = _frame(X_WF, self.approach_frame)[:3, :3]
        return [R_WF @ p_F for p_F in self.insertion.offsets_F()]

    def insertion_probe_W(self, X_WF: dict[str, np.ndarray]) -> np.ndarray:
        """[m] in W: the engagement probe of an insertion that arrived."""
        return _frame(X_WF, self.approach_frame)[:3, :3] @ self.insertion.probe_F

    def failed_checks(self, keypoints_W: dict[str, np.ndarray], X_WF: dict[str, np.ndarray]) -> list[str]:
        """Names of the success checks that do not hold for these (true, final) keypoints."""
        return [c.name for c in self.success if not c.holds(keypoints_W, X_WF)]

    def placement_errors(self, keypoints_W: dict[str, np.ndarray], X_WF: dict[str, np.ndarray]) -> dict[str, float]:
        """[m] per keypoint of the spec's point and L2 targets: distance to its target."""
        out = {}
        for term in self.kpam.terms:
            if isinstance(term, PointTargetSpec):
                pairs = [(term.keypoint, term.target_F)]
            elif isinstance(term, KeypointL2Spec):
                pairs = list(zip(term.keypoint_names, term.targets_F))
            else:
                continue
            X = _frame(X_WF, term.frame)
            for k, target_F in pairs:
                out[k] = float(np.linalg.norm(keypoints_W[k] - apply(X, target_F)))
        return out


def _check(t: TomlTable, i: int, keypoints: tuple[str, ...]) -> InBox | AxisWithin:
    kind = t.text("kind")
    name = t.text("name", f"{kind}[{i}]")
    if kind == "in_box":
        check = InBox(name, t.text("keypoint"), t.text("frame", WORLD), t.vectors("lo", (3,)), t.vectors("hi", (3,)))
        used = (check.keypoint,)
        if np.any(check.lo_F > check.hi_F):
            raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}: lo {check.lo_F} exceeds hi {check.hi_F}")
    elif kind == "axis_within":
        axis = t.vectors("axis", (3,), nonzero=True)
        check = AxisWithin(name, t.text("from"), t.text("to"), t.text("frame", WORLD), axis / np.linalg.norm(axis),
                           np.radians(t.number("max_angle_deg")))
        used = (check.keypoint_from, check.keypoint_to)
    else:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}.kind: unknown {kind!r}; one of ['in_box', 'axis_within']")
    unknown = [k for k in used if k not in keypoints]
    if unknown:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}: unknown keypoints {unknown}; the task's are {list(keypoints)}")
    t.done()
    return check


def _insertion(t: TomlTable, approach_offset_F: np.ndarray) -> InsertionSpec:
    if not np.any(approach_offset_F):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}: an insertion needs a nonzero approach_offset")
    search = t.vectors("search", (3,))
    if np.any(search < 0.0):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}.search: semi-axes >= 0, got {search.tolist()}")
    spec = InsertionSpec(t.number("force"), search, t.number("step"), t.vectors("probe", (3,), nonzero=True))
    if spec.force <= 0.0 or spec.step <= 0.0:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}: force and step must be > 0")
    box = int(np.prod(2 * spec.grid_half_counts() + 1))  # grid points in the ellipsoid's box, checked before building it
    if box > 100 * MAX_SEARCH_OFFSETS:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}: a search grid of {box:,} points; a coarser step or a smaller search")
    n = len(spec.offsets_F())
    if n > MAX_SEARCH_OFFSETS:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}: the search grid has {n} offsets, more than {MAX_SEARCH_OFFSETS}; "
                                                 "a coarser step or a smaller search")
    t.done()
    return spec


def _yaw_search(t: TomlTable, kpam: TaskSpec, checks: tuple[InBox | AxisWithin, ...]) -> YawSearchSpec:
    """The yaw search, checked against the task's terms and success checks: a turn about the frame's z
    through the keypoint's point target must leave every constraint and check as it is (point targets
    and boxes only on that keypoint; axis alignments, planes and axis checks along that z, in that
    frame); L2 costs are what it trades."""
    spec = YawSearchSpec(t.text("keypoint"), t.text("frame"), tuple(np.radians(_angles(t))))
    t.done()
    pivots = [term for term in kpam.terms if isinstance(term, PointTargetSpec)]
    if not any(term.keypoint == spec.keypoint and term.frame == spec.frame for term in pivots):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}: the task has no point_target on {spec.keypoint!r} in "
                                                 f"{spec.frame!r} to turn about")
    for term in kpam.terms:
        if isinstance(term, KeypointL2Spec):
            continue
        if isinstance(term, PointTargetSpec):
            kept = term.keypoint == spec.keypoint and term.frame == spec.frame
        elif isinstance(term, (AxisAlignmentSpec, PlaneSpec)):
            kept = term.frame == spec.frame and _vertical(term.axis_F if isinstance(term, AxisAlignmentSpec) else term.normal_F)
        else:
            kept = False
        if not kept:
            raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}: turning about {spec.frame!r}'s z would change the "
                                                     f"{term.kind.value} term {term.name!r}")
    for check in checks:
        if isinstance(check, InBox):
            kept = check.keypoint == spec.keypoint
        else:
            kept = check.frame == spec.frame and _vertical(check.axis_F)
        if not kept:
            raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}: turning about {spec.frame!r}'s z would change the "
                                                     f"success check {check.name!r}")
    return spec


def _vertical(axis_F: np.ndarray) -> bool:
    """Whether a unit axis is along ±z of its frame."""
    return abs(abs(axis_F[2]) - 1.0) < 1e-9


def _angles(t: TomlTable) -> list[float]:
    value = t.get("angles_deg")
    if (not isinstance(value, list) or not value
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and np.isfinite(a) for a in value)):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}.angles_deg: expected a non-empty list of finite numbers, got {value!r}")
    turns = [round(float(a) % 360.0, 9) for a in value]
    if 0.0 in turns or 360.0 in turns or len(set(turns)) < len(turns):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{t.path}.angles_deg: {value!r} repeats a turn or has none (0 deg "
                                                 "is kPAM's own, tried first)")
    return [float(a) for a in value]


@lru_cache(maxsize=32)
def load_episode(task: str) -> EpisodeSpec:
    """The episode of ``common/tasks/<task>.toml``; INVALID_FIELD naming what is wrong."""
    kpam = load_task(task)
    table = TomlTable(tomllib.loads(task_path(task).read_text()).get("episode"), f"{task}.episode")
    category = table.text("category")
    missing = [k for k in kpam.keypoints if k not in get_category(category).keypoint_names]
    if missing:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{task}: keypoints {missing} are not {category} keypoints")
    raw = table.get("success")
    if not isinstance(raw, list) or not raw:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{task}.episode.success: expected at least one [[episode.success]] table")
    checks = tuple(_check(TomlTable(c, f"{task}.episode.success[{i}]"), i, kpam.keypoints) for i, c in enumerate(raw))
    precise = table.text("precise_keypoint") if "precise_keypoint" in table.data else ""
    if precise and precise not in kpam.keypoints:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{task}.episode.precise_keypoint: {precise!r} is not one of the task's "
                                                 f"keypoints {list(kpam.keypoints)}")
    approach_offset_F = table.vectors("approach_offset", (3,))
    insertion = _insertion(TomlTable(table.get("insertion"), f"{task}.episode.insertion"), approach_offset_F) \
        if "insertion" in table.data else None
    yaw_search = _yaw_search(TomlTable(table.get("yaw_search"), f"{task}.episode.yaw_search"), kpam, checks) \
        if "yaw_search" in table.data else None
    support = table.text("support_frame") if "support_frame" in table.data else ""
    spec = EpisodeSpec(task, category, table.text("approach_frame"), approach_offset_F, checks, kpam, precise, insertion,
                       yaw_search, support)
    table.done()
    return spec
