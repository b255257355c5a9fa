"""The ``[episode]`` table of a task file, as data: what a pick-and-place episode of the task is and how
it is scored.

The kPAM terms of the same file (``common.tasks.kpam_spec``) say where the keypoints must go; this
table says what the executor needs besides (the category, the approach) and what counts as success:

    [episode]
    category = "mug"
    approach_frame = "rack_peg_tip"
    approach_offset = [0.10, 0.0, 0.0]  # [m] approach pose = place pose shifted by this, in the frame's axes
    precise_keypoint = "handle_center"  # optional: the keypoint placed most precisely (grasps keep it near the pads)
    lying_grasp = "rim"                 # optional: which grasps of a lying mug rank first, "body" (the default: held
                                        # lying), "rim" (held so that it can be stood up) or "body_or_handle" (held
                                        # lying, also by a handle that points up: to turn it where it lies)
    support_frame = "shelf_surface"     # optional: the surface the object is set on (its +z up); at the place
                                        # pose the gripper must stay clear above it
    place_contacts = ["shelf_board"]    # optional: fixture parts (geoms) the object may touch on the place line
                                        # (it is set down there); any other contact there is a collision (scoring)
    geometry = "completed"              # optional: what the planner knows of the object unless the caller says
                                        # (TASK_GEOMETRIES; the default "none": hand-set carry poses, thesis ch. 3)

    [episode.insertion]            # optional: the place line is a guarded insertion
    force = 1.0                    # [N] a change of the wrist force along the line beyond this stops it (a contact)
    search = [0.0, 0.02, 0.016]    # [m] then it is tried again at offsets on a grid within this ellipsoid
    step = 0.004                   # [m] (semi-axes in the approach frame's axes), nearest first
    probe = [0.0, 0.0, -0.015]     # [m] in the approach frame: a line that arrives is probed by a guarded move
                                   # by this; only a contact on the way (the object engaged) ends the search

    [episode.yaw_search]           # optional: where no grasp reaches the place at kPAM's yaw, turn the place
    keypoint = "bottom_center"     # about the vertical (the frame's z) through where T_action puts this keypoint
    frame = "shelf_surface"        # (it must be a point target in this frame, and every other constraint
    angles_deg = [45, -45, 90]     # invariant under the turn: only the costs change; of a [turn], its from
                                   # keypoint in its frame: the turn's axis changes)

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

The runner binds a spec to a scene's fixture frames (``services.episodes.task``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.messages import LYING_GRASPS
from common.objects.registry import get_category
from common.tasks.kpam_spec import WORLD, AxisAlignmentSpec, KeypointL2Spec, PlaneSpec, PointTargetSpec, TaskSpec
from common.tasks.toml_table import TomlTable, invalid

MAX_SEARCH_OFFSETS = 200  # an insertion search's grids are at most this many offsets

GEOMETRIES = ("none", "keypoints", "completed", "template")  # what an episode's planner knows of the object: "none", no
# collision-aware planning (hand-set carry heights and straight lines, thesis ch. 3); "keypoints", collision-aware
# around the fixtures, the object unknown; "completed", kPAM-SC: perception's completed mesh (thesis ch. 4);
# "template", the pose baseline's fitted template mesh
TASK_GEOMETRIES = GEOMETRIES[:3]  # a task's default (the template is the pose baseline's alone)


@dataclass(frozen=True)
class InBox:
    name: str
    keypoint: str
    frame: str
    lo_F: np.ndarray  # [m]
    hi_F: np.ndarray  # [m]


@dataclass(frozen=True)
class AxisWithin:
    name: str
    keypoint_from: str
    keypoint_to: str
    frame: str
    axis_F: np.ndarray  # unit
    max_angle: float  # [rad]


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
        """[m] the grid points within the search ellipsoid, zero first, by ellipsoidal distance; then those of the
        grid shifted by half a step along every searched axis, the same way (a handle opening a few mm wider than
        the peg can let it through only between the first grid's points)."""
        half_F = np.where(self.search_F > 0, self.step / 2.0, 0.0)
        return self._within(np.zeros(3)) + self._within(half_F)

    def _within(self, shift_F: np.ndarray) -> list[np.ndarray]:
        """[m] the points of the grid moved by ``shift_F`` within the search ellipsoid, by ellipsoidal distance."""
        n = self.grid_half_counts() + (shift_F != 0)
        axes = [np.arange(-k, k + 1) * self.step + d for k, d in zip(n, shift_F)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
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


@dataclass(frozen=True)
class EpisodeSpec:
    category: str
    approach_frame: str
    approach_offset_F: np.ndarray  # [m]
    success: tuple[InBox | AxisWithin, ...]
    precise_keypoint: str = ""  # the keypoint the task places most precisely ("" for none)
    insertion: InsertionSpec | None = None  # the place line is a guarded insertion (None: a plain line)
    yaw_search: YawSearchSpec | None = None  # other yaws of the place, where none of the grasps reaches kPAM's
    support_frame: str = ""  # the frame whose z = 0 plane (+z up) the object is set on ("" for none)
    place_contacts: tuple[str, ...] = ()  # fixture geoms the object may touch on the place line (where it is set down)
    lying_grasp: str = "body"  # which grasps of a lying mug rank first (common.messages.LYING_GRASPS)
    geometry: str = "none"  # what the planner knows of the object by default (TASK_GEOMETRIES)


def _check(t: TomlTable, i: int, keypoints: tuple[str, ...]) -> InBox | AxisWithin:
    kind = t.text("kind")
    name = t.text("name", f"{kind}[{i}]")
    if kind == "in_box":
        check = InBox(name, t.text("keypoint"), t.text("frame", WORLD), t.vectors("lo", (3,)), t.vectors("hi", (3,)))
        used = (check.keypoint,)
        if np.any(check.lo_F > check.hi_F):
            raise invalid(t.path, f"lo {check.lo_F} exceeds hi {check.hi_F}")
    elif kind == "axis_within":
        axis = t.vectors("axis", (3,), nonzero=True)
        check = AxisWithin(name, t.text("from"), t.text("to"), t.text("frame", WORLD), axis / np.linalg.norm(axis),
                           np.radians(t.number("max_angle_deg")))
        used = (check.keypoint_from, check.keypoint_to)
    else:
        raise invalid(f"{t.path}.kind", f"unknown {kind!r}; one of ['in_box', 'axis_within']")
    unknown = [k for k in used if k not in keypoints]
    if unknown:
        raise invalid(t.path, f"unknown keypoints {unknown}; the task's are {list(keypoints)}")
    t.done()
    return check


def _insertion(t: TomlTable, approach_offset_F: np.ndarray) -> InsertionSpec:
    if not np.any(approach_offset_F):
        raise invalid(t.path, "an insertion needs a nonzero approach_offset")
    search = t.vectors("search", (3,))
    if np.any(search < 0.0):
        raise invalid(f"{t.path}.search", f"semi-axes >= 0, got {search.tolist()}")
    spec = InsertionSpec(t.number("force"), search, t.number("step"), t.vectors("probe", (3,), nonzero=True))
    if spec.force <= 0.0 or spec.step <= 0.0:
        raise invalid(t.path, "force and step must be > 0")
    box = int(np.prod(2 * spec.grid_half_counts() + 1))  # grid points in the ellipsoid's box, checked before building it
    if box > 100 * MAX_SEARCH_OFFSETS:
        raise invalid(t.path, f"a search grid of {box:,} points; a coarser step or a smaller search")
    n = len(spec.offsets_F())
    if n > MAX_SEARCH_OFFSETS:
        raise invalid(t.path, f"the search grid has {n} offsets, more than {MAX_SEARCH_OFFSETS}; a coarser step or a "
                              "smaller search")
    t.done()
    return spec


def _yaw_search(t: TomlTable, kpam: TaskSpec, checks: tuple[InBox | AxisWithin, ...]) -> YawSearchSpec:
    """The yaw search, checked against the task's terms and success checks: a turn about the frame's z
    through the keypoint's point target must leave every constraint and check as it is (point targets
    and boxes only on that keypoint; axis alignments, planes and axis checks along that z, in that
    frame); L2 costs are what it trades. A ``[turn]`` task's search turns about its ``from`` keypoint's target: it
    trades the turn's axis."""
    spec = YawSearchSpec(t.text("keypoint"), t.text("frame"), tuple(np.radians(_angles(t))))
    t.done()
    if kpam.turn is not None:
        if (kpam.turn.keypoint_from, kpam.turn.frame) != (spec.keypoint, spec.frame):
            raise invalid(t.path, f"the turn sets {kpam.turn.keypoint_from!r} in {kpam.turn.frame!r}: only a search "
                                  "about there keeps it (and turns its axis)")
    elif not any(isinstance(term, PointTargetSpec) and term.keypoint == spec.keypoint and term.frame == spec.frame
                 for term in kpam.terms):
        raise invalid(t.path, f"the task has no point_target on {spec.keypoint!r} in {spec.frame!r} to turn about")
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
            raise invalid(t.path, f"turning about {spec.frame!r}'s z would change the {term.kind.value} term {term.name!r}")
    for check in checks:
        if isinstance(check, InBox):
            kept = check.keypoint == spec.keypoint
        else:
            kept = check.frame == spec.frame and _vertical(check.axis_F)
        if not kept:
            raise invalid(t.path, f"turning about {spec.frame!r}'s z would change the success check {check.name!r}")
    return spec


def _vertical(axis_F: np.ndarray) -> bool:
    """Whether a unit axis is along ±z of its frame."""
    return abs(abs(axis_F[2]) - 1.0) < 1e-9


def _angles(t: TomlTable) -> list[float]:
    value = t.get("angles_deg")
    if (not isinstance(value, list) or not value
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and np.isfinite(a) for a in value)):
        raise invalid(f"{t.path}.angles_deg", f"expected a non-empty list of finite numbers, got {value!r}")
    turns = [round(float(a) % 360.0, 9) for a in value]
    if 0.0 in turns or 360.0 in turns or len(set(turns)) < len(turns):
        raise invalid(f"{t.path}.angles_deg", f"{value!r} repeats a turn or has none (0 deg is kPAM's own, tried first)")
    return [float(a) for a in value]


def parse_episode(table: TomlTable, kpam: TaskSpec) -> EpisodeSpec:
    """The ``[episode]`` table, checked against the task's kPAM part; INVALID_FIELD naming what is wrong."""
    source = table.path
    category = table.text("category")
    missing = [k for k in kpam.keypoints if k not in get_category(category).keypoint_names]
    if missing:
        raise invalid(source, f"keypoints {missing} are not {category} keypoints")
    raw = table.get("success")
    if not isinstance(raw, list) or not raw:
        raise invalid(f"{source}.success", "expected at least one [[episode.success]] table")
    checks = tuple(_check(TomlTable(c, f"{source}.success[{i}]"), i, kpam.keypoints) for i, c in enumerate(raw))
    precise = table.text("precise_keypoint") if "precise_keypoint" in table.data else ""
    if precise and precise not in kpam.keypoints:
        raise invalid(f"{source}.precise_keypoint", f"{precise!r} is not one of the task's keypoints {list(kpam.keypoints)}")
    approach_offset_F = table.vectors("approach_offset", (3,))
    insertion = _insertion(TomlTable(table.get("insertion"), f"{source}.insertion"), approach_offset_F) \
        if "insertion" in table.data else None
    yaw_search = _yaw_search(TomlTable(table.get("yaw_search"), f"{source}.yaw_search"), kpam, checks) \
        if "yaw_search" in table.data else None
    support = table.text("support_frame") if "support_frame" in table.data else ""
    place_contacts = table.names("place_contacts") if "place_contacts" in table.data else ()
    lying_grasp = table.text("lying_grasp") if "lying_grasp" in table.data else "body"
    if lying_grasp not in LYING_GRASPS:
        raise invalid(f"{source}.lying_grasp", f"{lying_grasp!r} is not one of {list(LYING_GRASPS)}")
    geometry = table.text("geometry") if "geometry" in table.data else "none"
    if geometry not in TASK_GEOMETRIES:
        raise invalid(f"{source}.geometry", f"{geometry!r} is not one of {list(TASK_GEOMETRIES)}")
    spec = EpisodeSpec(category, table.text("approach_frame"), approach_offset_F, checks, precise, insertion, yaw_search,
                       support, place_contacts, lying_grasp, geometry)
    table.done()
    return spec
