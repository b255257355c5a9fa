"""One typed message class per Zenoh key (see ``common.keys`` and docs/keys.md).

Units are SI: [m], [rad], [s], [N], [N m]. Transforms are 4x4 homogeneous, named by frame.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from common.errors import ErrorCode, KpamError
from common.geometry import check_rigid
from common.robot.model import GRIPPER_FORCE_MAX, GRIPPER_WIDTH_MAX, Q_MAX, Q_MIN
from common.message import ArraySpec, Message, array, array_map, key_chunk, number, text

N_ARM = 7  # arm joints
MAX_CHUNK = 10_000  # [targets] per step request
MAX_STEPS_PER_REQUEST = 100_000  # physics steps per step request (about 4 s of wall time)
MAX_IMAGE_SIDE = 1024  # [px]
MIN_ABORT_FORCE = 0.05  # [N] a guarded move's least force change (below the filtered F/T's noise it would stop at once)
MAX_MESH_VERTICES = 20_000  # per TriangleMesh
MAX_MESH_FACES = 40_000
MAX_HELD_SWING = np.pi / 4  # [rad] CollisionScene.held_swing
MAX_OBSTACLES = 16  # meshes per CollisionScene
MAX_CONTACT_SPANS = 4096  # contacts a world logs for its truth
ROBOT_BODY_PREFIX = "robot/"  # a robot link's name in a ContactSpan
LYING_GRASPS = ("body", "rim", "body_or_handle")  # which grasps of a lying mug a GraspRequest ranks first (the
# last: body grasps, then grasps of a handle that points up)
MAX_GEOMETRY_POINTS = 1024  # an object's convex-hull vertices in a KpamRequest
MAX_REQUEST_POINTS = 100_000  # cloud points per grasp or template-fit request
MAX_MESSAGE_TEXT = 16_384  # [characters] an error or status message
MAX_CODE_TEXT = 64  # [characters] a code commit
MAX_TASK_TOML = 65_536  # [characters] a task file sent inline
MAX_DETAIL_TEXT = 4_096  # [characters] one evaluation's details
JOINT_LIMITS = (Q_MIN, Q_MAX)  # [rad] what a commanded configuration must respect
MEASURED_JOINT_SLACK = 0.02  # [rad] a measured configuration (a seed, a start) may pass a limit by the servo's deflection
MEASURED_JOINT_LIMITS = (Q_MIN - MEASURED_JOINT_SLACK, Q_MAX + MEASURED_JOINT_SLACK)  # [rad]


def _rigid(X, name):
    check_rigid(X, name)


def _category_keypoints(category: str) -> tuple[str, ...]:
    """The keypoint names of a registered category; INVALID_FIELD naming the known ones otherwise (imported
    here: the registry loads MuJoCo, which the messages module otherwise keeps out)."""
    from common.objects.registry import get_category

    return get_category(category).keypoint_names


def _check_cloud(points: np.ndarray, name: str) -> None:
    if not 0 < len(points) <= MAX_REQUEST_POINTS:
        raise _field_error(f"{name}: {len(points)} points; give 1 to {MAX_REQUEST_POINTS}")


# ---------------------------------------------------------------- generic


@dataclass(eq=False)
class ErrorReply(Message):
    """The typed error reply to any request: a code and what was wrong."""

    code: ErrorCode
    message: str = text(MAX_MESSAGE_TEXT)

    @classmethod
    def of(cls, exc: BaseException) -> ErrorReply:
        """Any exception as a reply: a ``KpamError`` with its code, anything else (``BaseException``
        included: zenoh's ``PanicException`` is one) as ``internal``; long messages cut."""
        if isinstance(exc, KpamError):
            return cls(exc.code, exc.message[:MAX_MESSAGE_TEXT])
        return cls(ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}"[:MAX_MESSAGE_TEXT])


@dataclass(eq=False)
class HealthRequest(Message):
    """Asks a service instance whether it is up and what it holds."""


@dataclass(eq=False)
class HealthReply(Message):
    service: str = key_chunk()
    instance: str = key_chunk()
    version: str
    uptime_s: float = number(0.0)
    detail: dict[str, str] = text(MAX_MESSAGE_TEXT, default_factory=dict)


# ---------------------------------------------------------------- scene spec


class FixtureKind(str, enum.Enum):
    TABLE = "table"
    SHELF = "shelf"
    MUG_RACK = "mug_rack"
    CONTAINER = "container"


@dataclass(eq=False)
class FixtureSpec(Message):
    """A static fixture at pose X_WF; ``size`` overrides its default dimensions [m]."""

    kind: FixtureKind
    name: str
    X_WF: np.ndarray = array((4, 4))
    size: dict[str, float] = field(default_factory=dict)

    def __post_init__(self):
        super().__post_init__()
        _rigid(self.X_WF, f"fixture {self.name}.X_WF")


@dataclass(eq=False)
class ObjectSpec(Message):
    """A free object of a procedural category; its shape comes from ``instance_seed``."""

    name: str
    category: str
    instance_seed: int = number(0, 2**63 - 1)
    texture_seed: int = number(0, 2**63 - 1)
    X_WO: np.ndarray = array((4, 4))

    def __post_init__(self):
        super().__post_init__()
        _rigid(self.X_WO, f"object {self.name}.X_WO")


@dataclass(eq=False)
class CameraSpec(Message):
    """A static external camera at X_WC (z forward, MuJoCo/OpenGL convention converted to CV by the renderer)."""

    name: str
    X_WC: np.ndarray = array((4, 4))
    fovy_deg: float = number(1.0, 170.0, default=45.0)

    def __post_init__(self):
        super().__post_init__()
        _rigid(self.X_WC, f"camera {self.name}.X_WC")


@dataclass(eq=False)
class LightingSpec(Message):
    """The scene's light: a directional key light from above and the camera's headlight (grey levels in [0, 1])."""

    key_dir_W: np.ndarray = array((3,), default=np.array([0.2, 0.0, -1.0]))  # where the key light shines (-z: down)
    key_diffuse: float = number(0.0, 1.0, default=0.7)
    headlight_ambient: float = number(0.0, 1.0, default=0.35)
    headlight_diffuse: float = number(0.0, 1.0, default=0.4)

    def __post_init__(self):
        super().__post_init__()
        if not self.key_dir_W[2] < -1e-3 * np.linalg.norm(self.key_dir_W):
            raise _field_error(f"LightingSpec.key_dir_W: {self.key_dir_W.tolist()} must point down (z < 0)")


@dataclass(eq=False)
class SceneSpec(Message):
    """Everything a world is built from: fixtures, objects, cameras, lighting and the robot's initial state."""

    fixtures: list[FixtureSpec]
    objects: list[ObjectSpec]
    cameras: list[CameraSpec] = field(default_factory=list)
    q_init: np.ndarray = array((N_ARM,), default=np.zeros(N_ARM), bounds=JOINT_LIMITS)  # [rad]
    gripper_width_init: float = number(0.0, GRIPPER_WIDTH_MAX, default=0.1)  # [m]
    lighting: LightingSpec = field(default_factory=LightingSpec)


# ---------------------------------------------------------------- simulator


class ControlMode(str, enum.Enum):
    POSITION = "position"  # targets are q [rad]; dq_ff optional [rad/s]
    VELOCITY = "velocity"  # targets are dq [rad/s]
    TORQUE = "torque"  # targets are tau [N m], added on top of gravity compensation


class StepStatus(str, enum.Enum):
    OK = "ok"
    UNSTABLE = "unstable"  # MuJoCo diverged (warning or non-finite state): reset the world
    TRACKING = "tracking"  # stopped early: |q - target| exceeded abort_tracking_err
    CONTACT = "contact"  # stopped early: the wrist force changed by more than abort_force
    STILL = "still"  # stopped early: the arm was at rest on its target (still_from, still_dq)


@dataclass(eq=False)
class ResetRequest(Message):
    """Build (or rebuild) world ``world_id`` from a scene; ``seed`` drives every random thing in it."""

    world_id: str = key_chunk()
    scene: SceneSpec
    seed: int = number(0, 2**63 - 1)


@dataclass(eq=False)
class RobotState(Message):
    """Proprioception: what the robot's own sensors report."""

    time: float  # [s] simulated
    q: np.ndarray = array((N_ARM,))  # [rad]
    dq: np.ndarray = array((N_ARM,))  # [rad/s]
    q_cmd: np.ndarray = array((N_ARM,))  # [rad] the joint servo's current reference (as the iiwa reports it)
    tau_ext: np.ndarray = array((N_ARM,))  # [N m] external joint torques (contacts on the arm and what it holds)
    wrench_S: np.ndarray = array((6,))  # [N, N m] wrist force/torque sensor, in the sensor frame S (low-passed: world.WRENCH_FILTER_S)
    gripper_width: float = 0.0  # [m] between the pads
    X_WG: np.ndarray = array((4, 4), default=np.eye(4))  # gripper (tcp) pose from forward kinematics


@dataclass(eq=False)
class ResetReply(Message):
    world_id: str = key_chunk()
    state: RobotState
    objects: list[str]
    cameras: list[str]
    timestep: float  # [s] physics step
    fixture_frames: dict[str, np.ndarray] = array_map((4, 4))  # X_WF of every fixture site (the workcell's calibration)


@dataclass(eq=False)
class StepRequest(Message):
    """Advance in lockstep: hold each of K targets for ``n_steps`` physics steps.

    ``targets`` are interpreted by ``mode``. Targets outside the limits are clamped
    (``clamp=True``, reported in the reply) or refused with OUT_OF_LIMITS.
    """

    mode: ControlMode
    targets: np.ndarray = array((None, N_ARM))
    dq_ff: np.ndarray | None = array((None, N_ARM), default=None)  # [rad/s] position mode only
    gripper_width: np.ndarray | None = array((None,), default=None)  # [m] per target; None keeps the last
    gripper_force: float | None = number(0.0, GRIPPER_FORCE_MAX, default=None)  # [N] per finger; None keeps the last
    n_steps: int = number(1, 10_000, default=1)
    clamp: bool = False
    record: bool = False  # return the state after every target
    expect_q_cmd: np.ndarray | None = array((N_ARM,), default=None)  # [rad] refuse (CONFLICT) unless the servo reference is here
    abort_tracking_err: float | None = number(0.0, default=None)  # [rad] position mode: stop after the first target beyond it
    # A guarded step: stop after the first target where the wrist force has changed from force_ref_S
    # (None: its value at the start) by more than abort_force, along the unit force_axis_S of the
    # sensor frame (None: in any direction).
    abort_force: float | None = number(MIN_ABORT_FORCE, default=None)  # [N]
    force_ref_S: np.ndarray | None = array((3,), default=None)  # [N]
    force_axis_S: np.ndarray | None = array((3,), default=None)
    # Position mode: stop after the first target, from index still_from on, where every joint is within
    # still_err of it and slower than still_dq (a settle hold that ends once the arm is at rest).
    still_from: int | None = number(0, default=None)
    still_dq: float = number(1e-6, default=0.01)  # [rad/s]
    still_err: float = number(0.0, default=0.005)  # [rad]

    def __post_init__(self):
        super().__post_init__()
        k = len(self.targets)
        if not 1 <= k <= MAX_CHUNK:
            raise _field_error(f"StepRequest.targets: 1..{MAX_CHUNK} rows, got {k}")
        if k * self.n_steps > MAX_STEPS_PER_REQUEST:
            raise KpamError(ErrorCode.OUT_OF_LIMITS, f"StepRequest: {k} targets x {self.n_steps} steps exceeds {MAX_STEPS_PER_REQUEST:,} "
                            "physics steps per request; split it (a request holds the world's lock)")
        for name in ("dq_ff", "gripper_width"):
            v = getattr(self, name)
            if v is not None and len(v) != k:
                raise _field_error(f"StepRequest.{name}: {len(v)} rows, targets has {k}")
        _check_guard("StepRequest", self.abort_force, self.force_axis_S, self.force_ref_S)
        if self.still_from is not None and (self.mode is not ControlMode.POSITION or self.still_from >= k):
            raise _field_error(f"StepRequest.still_from: {self.still_from} needs position mode and fewer than the {k} targets")


def _check_guard(name: str, abort_force: float | None, axis: np.ndarray | None, ref: np.ndarray | None = None) -> None:
    """A guard's axis is a unit vector, and its axis and reference come with an abort_force."""
    if abort_force is None and (axis is not None or ref is not None):
        raise _field_error(f"{name}: a force axis or reference without abort_force")
    if axis is not None and abs(np.linalg.norm(axis) - 1.0) > 1e-6:
        raise _field_error(f"{name}.force_axis_S: a unit vector, got norm {np.linalg.norm(axis):.6g}")


@dataclass(eq=False)
class StepReply(Message):
    status: StepStatus
    state: RobotState
    clamped: bool = False
    tracking_err: float = 0.0  # [rad] position mode: max |q - target| after each target's physics steps
    q_trace: np.ndarray | None = array((None, N_ARM), default=None)  # [rad] after each target, if recorded
    time_trace: np.ndarray | None = array((None,), default=None)  # [s]
    width_trace: np.ndarray | None = array((None,), default=None)  # [m] gripper width after each target
    message: str = text(MAX_MESSAGE_TEXT, default="")
    n_done: int = number(0, default=0)  # targets held (fewer than sent when it stopped early)


@dataclass(eq=False)
class RenderRequest(Message):
    camera: str
    width: int = number(8, MAX_IMAGE_SIDE, default=320)
    height: int = number(8, MAX_IMAGE_SIDE, default=240)
    depth: bool = True
    noise: bool = True  # Carmine-like sensor noise (services/simulator/sensor_noise.py); False: the exact render


@dataclass(eq=False)
class RenderReply(Message):
    """An RGB-D frame with calibration: K is the pinhole intrinsic matrix, X_WC the camera in world
    (computer-vision convention: +z forward, +x right, +y down)."""

    camera: str
    time: float
    rgb: np.ndarray = array((None, None, 3), kind="u")
    depth: np.ndarray | None = array((None, None), default=None)  # [m], 0 where nothing was hit
    K: np.ndarray = array((3, 3), default=np.eye(3))
    X_WC: np.ndarray = array((4, 4), default=np.eye(4))


@dataclass(eq=False)
class DeleteWorldRequest(Message):
    """Removes the world of the key: its physics, renderers and recording (idle worlds also expire)."""


@dataclass(eq=False)
class DeleteWorldReply(Message):
    world_id: str = key_chunk()
    worlds_left: int = number(0)


@dataclass(eq=False)
class RecordRequest(Message):
    """Start, change or stop (``fps`` = 0) recording frames while the world steps; every request
    returns the frames recorded since the previous one (for rollout videos)."""

    cameras: list[str] = field(default_factory=list)
    fps: float = number(0.0, 60.0, default=15.0)  # [frames/s] of simulated time
    width: int = number(8, MAX_IMAGE_SIDE, default=320)
    height: int = number(8, MAX_IMAGE_SIDE, default=240)


@dataclass(eq=False)
class RecordReply(Message):
    times: np.ndarray = array((None,))  # [s]
    frames: dict[str, np.ndarray] = field(default_factory=dict, metadata={"spec": ArraySpec((None, None, None, 3), kind="u")})


# ---------------------------------------------------------------- ground truth (scoring and labels only)


@dataclass(eq=False)
class TruthRequest(Message):
    """Asks for the ground truth of a world; never used by perception."""


@dataclass(eq=False)
class ObjectTruth(Message):
    category: str
    X_WO: np.ndarray = array((4, 4))
    keypoints_W: dict[str, np.ndarray] = array_map((3,))  # [m]
    params: dict[str, float] = field(default_factory=dict)
    segmentation_id: int = 0


@dataclass(eq=False)
class ContactSpan(Message):
    """A contact that lasted from t_start to t_end [s] (sim time, checked after every control target): bodies
    ``a`` and ``b``, a robot link named ``robot/<body>``, an object or fixture by its name, "world" for the floor."""

    a: str
    b: str
    t_start: float  # [s]
    t_end: float  # [s]
    depth_max: float = number(0.0, default=0.0)  # [m] deepest penetration seen


@dataclass(eq=False)
class WorldTruth(Message):
    """The world's truth: objects, and every contact of a robot link or an object since the reset (robot self
    contacts aside), the first MAX_CONTACT_SPANS of them (``contacts_dropped`` counts the rest)."""

    VERSION = 2
    world_id: str = key_chunk()
    time: float
    objects: dict[str, ObjectTruth]
    contacts: list[ContactSpan] = field(default_factory=list)
    contacts_dropped: int = number(0, default=0)

    def __post_init__(self):
        super().__post_init__()
        if len(self.contacts) > MAX_CONTACT_SPANS:
            raise KpamError(ErrorCode.OVERSIZE, f"WorldTruth.contacts: {len(self.contacts)} spans exceed {MAX_CONTACT_SPANS}")


@dataclass(eq=False)
class SegmentationRequest(Message):
    camera: str
    width: int = number(8, MAX_IMAGE_SIDE, default=320)
    height: int = number(8, MAX_IMAGE_SIDE, default=240)


@dataclass(eq=False)
class SegmentationReply(Message):
    """Per-pixel object ids (0 = background or robot/fixture) and id → object name."""

    camera: str
    ids: np.ndarray = array((None, None), kind="i")
    names: dict[str, str] = field(default_factory=dict)  # str(id) -> object name


# ---------------------------------------------------------------- planner


@dataclass(eq=False)
class IkRequest(Message):
    """Joint configuration that puts the gripper (tcp) at X_WG."""

    X_WG: np.ndarray = array((4, 4))
    q_seed: np.ndarray | None = array((N_ARM,), default=None, bounds=MEASURED_JOINT_LIMITS)  # [rad]
    restarts: int = number(1, 64, default=8)
    seed: int = number(0, 2**63 - 1, default=0)
    pos_tol: float = number(1e-6, 0.1, default=5e-4)  # [m]
    rot_tol: float = number(1e-6, 0.5, default=2e-3)  # [rad]

    def __post_init__(self):
        super().__post_init__()
        _rigid(self.X_WG, "IkRequest.X_WG")


@dataclass(eq=False)
class IkReply(Message):
    q: np.ndarray = array((N_ARM,))
    pos_err: float = 0.0  # [m]
    rot_err: float = 0.0  # [rad]
    restarts_used: int = 0


class PathKind(str, enum.Enum):
    JOINT = "joint"  # straight line in joint space
    CARTESIAN = "cartesian"  # straight line of the gripper in task space
    FREE = "free"  # a joint-space path around what PlanRequest.collision names (OMPL RRTConnect, simplified)


@dataclass(eq=False)
class TriangleMesh(Message):
    """A triangle mesh: vertices [m] in the frame that the field holding it names, faces as indices into them."""

    vertices: np.ndarray = array((None, 3), max_elements=3 * MAX_MESH_VERTICES)  # [m]
    faces: np.ndarray = array((None, 3), kind="i", max_elements=3 * MAX_MESH_FACES)

    def __post_init__(self):
        super().__post_init__()
        if len(self.vertices) < 4 or len(self.faces) < 4:
            raise _field_error(f"TriangleMesh: {len(self.vertices)} vertices and {len(self.faces)} faces; a solid needs at least 4 of each")
        if self.faces.min() < 0 or self.faces.max() >= len(self.vertices):
            raise _field_error(f"TriangleMesh.faces: indices span [{self.faces.min()}, {self.faces.max()}], "
                               f"outside the {len(self.vertices)} vertices")


@dataclass(eq=False)
class CollisionScene(Message):
    """What a path must keep clear of: the workcell's fixtures (its calibration), meshes in W (the object
    about to be grasped, say), and the object held in the gripper (a mesh in G) at the fingers' width, which
    may turn up to ``held_swing`` either way about the pads' axis (G's y through the tcp)."""

    fixtures: list[FixtureSpec]
    obstacles_W: list[TriangleMesh] = field(default_factory=list)
    held_G: TriangleMesh | None = None
    gripper_width: float = number(0.0, GRIPPER_WIDTH_MAX, default=GRIPPER_WIDTH_MAX)  # [m] between the pads
    held_swing: float = number(0.0, MAX_HELD_SWING, default=0.0)  # [rad]

    def __post_init__(self):
        super().__post_init__()
        if len(self.obstacles_W) > MAX_OBSTACLES:
            raise KpamError(ErrorCode.OVERSIZE, f"CollisionScene.obstacles_W: {len(self.obstacles_W)} meshes exceed {MAX_OBSTACLES}")


@dataclass(eq=False)
class PlanRequest(Message):
    """A joint path from q_start to the gripper pose X_WG_goal. With ``collision``, the path is checked densely
    against it (as the controller will execute it) and a colliding one is UNREACHABLE naming the contact
    pair; a FREE path needs it and plans around it."""

    VERSION = 3  # 3: CollisionScene.held_swing
    q_start: np.ndarray = array((N_ARM,), bounds=MEASURED_JOINT_LIMITS)  # [rad]
    X_WG_goal: np.ndarray = array((4, 4))
    kind: PathKind = PathKind.JOINT
    seed: int = number(0, 2**63 - 1, default=0)
    max_step: float = number(1e-3, 0.5, default=0.01)  # [m] cartesian waypoint spacing
    collision: CollisionScene | None = None
    q_seed_goal: np.ndarray | None = array((N_ARM,), default=None, bounds=MEASURED_JOINT_LIMITS)  # [rad] FREE: the goal's
    # first IK seed (a configuration known to reach it), before q_start and random restarts

    def __post_init__(self):
        super().__post_init__()
        _rigid(self.X_WG_goal, "PlanRequest.X_WG_goal")
        if self.kind is PathKind.FREE and self.collision is None:
            raise _field_error("PlanRequest.collision: a FREE path plans around a CollisionScene; none given")


@dataclass(eq=False)
class PlanReply(Message):
    path: np.ndarray = array((None, N_ARM))  # [rad] waypoints within the joint limits, first = q_start (clipped to them)
    pos_err: float = 0.0  # [m] at the goal
    rot_err: float = 0.0  # [rad] at the goal


@dataclass(eq=False)
class GraspRequest(Message):
    """Keypoint-guided antipodal grasps of one instance of ``category`` (mug: rim; shoe: heel)."""

    category: str
    points_W: np.ndarray = array((None, 3))  # [m] the instance's local cloud
    keypoints_W: dict[str, np.ndarray] = array_map((3,))  # [m] detected
    q_seed: np.ndarray | None = array((N_ARM,), default=None, bounds=MEASURED_JOINT_LIMITS)  # [rad] IK seed, e.g. the current q
    table_z: float = number(-1.0, 2.0, default=0.0)  # [m] support plane height in W
    max_candidates: int = number(1, 64, default=8)
    seed: int = number(0, 2**63 - 1, default=0)
    precise_keypoint: str = ""  # the keypoint the task places most precisely: grasps that keep it near the pads' axis first
    lying_grasp: str = "body"  # which grasps of a lying mug rank first (LYING_GRASPS): "body", "rim" or "body_or_handle"

    def __post_init__(self):
        super().__post_init__()
        _check_cloud(self.points_W, "GraspRequest.points_W")
        if self.lying_grasp not in LYING_GRASPS:
            raise KpamError(ErrorCode.INVALID_FIELD, f"GraspRequest.lying_grasp: {self.lying_grasp!r} is not one of "
                                                     f"{list(LYING_GRASPS)}")


@dataclass(eq=False)
class GraspReply(Message):
    """Candidates best first, each with IK solutions of its grasp pose, its opening (the widest whose fingers miss the
    cloud, and the narrowest: ``width_narrow``), and how the object is expected to turn in the
    pads once lifted (``settle_G``: the object's pose in G once lifted is settle_G times its pose in G at the close;
    the identity where the pads close flat on what they hold)."""

    VERSION = 3  # 2: settle_G; 3: width_narrow
    X_WG: np.ndarray = array((None, 4, 4))  # grasp poses
    X_WG_pre: np.ndarray = array((None, 4, 4))  # pre-grasp poses, back along the approach
    width_open: np.ndarray = array((None,))  # [m] opening for the approach
    score: np.ndarray = array((None,))  # [-] higher is better
    q: np.ndarray = array((None, N_ARM))  # [rad] IK of X_WG
    settle_G: np.ndarray = array((None, 4, 4))  # rigid, in G: the pads' turn of the object on the lift
    width_narrow: np.ndarray = array((None,))  # [m] the narrowest opening whose fingers also miss the cloud (<= width_open)

    def __post_init__(self):
        super().__post_init__()
        n = len(self.X_WG)
        for name in ("X_WG_pre", "width_open", "score", "q", "settle_G", "width_narrow"):
            if len(getattr(self, name)) != n:
                raise _field_error(f"GraspReply.{name}: {len(getattr(self, name))} rows, X_WG has {n}")
        if np.any(self.width_open <= 0.0) or np.any(self.width_narrow <= 0.0):
            raise _field_error("GraspReply.width_open, width_narrow: openings must be positive")
        if np.any(self.width_narrow > self.width_open):
            raise _field_error("GraspReply.width_narrow: wider than width_open")
        for i, X in enumerate(self.settle_G):
            _rigid(X, f"GraspReply.settle_G[{i}]")


# ---------------------------------------------------------------- controller


@dataclass(eq=False)
class ExecuteRequest(Message):
    """Follow joint waypoints with time-optimal ruckig segments, streamed to a world in lockstep."""

    sim: str = key_chunk()
    world_id: str = key_chunk()
    path: np.ndarray = array((None, N_ARM), bounds=JOINT_LIMITS)  # [rad], at least one waypoint
    speed: float = number(0.01, 1.0, default=0.5)  # fraction of the velocity/acceleration/jerk limits
    settle_s: float = number(0.0, 10.0, default=0.2)  # [s] hold at the end, at most: unguarded, it ends once the arm rests on the goal
    # A guarded move: stop where the wrist force has changed since the start by more than abort_force
    # (a contact; the settle hold is guarded too), along the unit force_axis_S (None: in any direction).
    abort_force: float | None = number(MIN_ABORT_FORCE, default=None)  # [N]
    force_axis_S: np.ndarray | None = array((3,), default=None)

    def __post_init__(self):
        super().__post_init__()
        if len(self.path) < 1:
            raise _field_error("ExecuteRequest.path: at least one waypoint")
        _check_guard("ExecuteRequest", self.abort_force, self.force_axis_S)


class ExecStatus(str, enum.Enum):
    DONE = "done"
    UNSTABLE = "unstable"
    TRACKING = "tracking"  # tracking error exceeded its bound
    CONTACT = "contact"  # a guarded move stopped: the wrist force changed by more than abort_force


@dataclass(eq=False)
class ExecuteReply(Message):
    status: ExecStatus
    state: RobotState
    duration: float  # [s] simulated
    max_tracking_err: float  # [rad]
    message: str = text(MAX_MESSAGE_TEXT, default="")


@dataclass(eq=False)
class GripperRequest(Message):
    """Move the fingers to ``width`` with at most ``force`` (closing on an object stalls); the arm holds."""

    sim: str = key_chunk()
    world_id: str = key_chunk()
    width: float = number(0.0, GRIPPER_WIDTH_MAX)  # [m]
    force: float = number(1.0, GRIPPER_FORCE_MAX, default=40.0)  # [N] per finger
    timeout: float = number(0.1, 10.0, default=2.0)  # [s] simulated


@dataclass(eq=False)
class GripperReply(Message):
    state: RobotState
    stalled: bool  # True when it stopped short of the width: something is between the fingers


@dataclass(eq=False)
class HoldRequest(Message):
    """Let a world run for ``duration`` holding the arm (at ``q``, or at the servo's reference): objects settle."""

    sim: str = key_chunk()
    world_id: str = key_chunk()
    duration: float = number(0.0, 10.0)  # [s] simulated
    q: np.ndarray | None = array((N_ARM,), default=None, bounds=JOINT_LIMITS)  # [rad] None: the servo's reference


@dataclass(eq=False)
class HoldReply(Message):
    state: RobotState


@dataclass(eq=False)
class StatusRequest(Message):
    """Asks a controller for its ControllerStatus."""


class ControllerMode(str, enum.Enum):
    IDLE = "idle"
    EXECUTING = "executing"
    SERVO = "servo"
    HELD = "held"  # the watchdog holds the arm: servo commands stopped


@dataclass(eq=False)
class ControllerStatus(Message):
    instance: str = key_chunk()
    mode: ControllerMode
    sim: str = key_chunk(default="")
    world_id: str = key_chunk(default="")
    progress: float = number(0.0, 1.0, default=0.0)
    last_error: str = text(MAX_MESSAGE_TEXT, default="")


@dataclass(eq=False)
class ServoCommand(Message):
    """A streamed joint setpoint (real-time use). If they stop, the watchdog holds the arm."""

    sim: str = key_chunk()
    world_id: str = key_chunk()
    q: np.ndarray = array((N_ARM,), bounds=JOINT_LIMITS)  # [rad]


def _field_error(msg: str) -> KpamError:
    return KpamError(ErrorCode.INVALID_FIELD, msg)


# ---------------------------------------------------------------- risk campaigns


@dataclass(eq=False)
class EvaluateRequest(Message):
    """Risks of a batch of campaign evaluations: (x, y, seed) per index, under a named scenario."""

    campaign_id: str = key_chunk()
    scenario: str
    indices: np.ndarray = array((None,), kind="i")
    seeds: np.ndarray = array((None,), kind="i")  # per-evaluation rollout seeds, in [0, 2**63)
    xs: np.ndarray = array((None, None))
    ys: np.ndarray = array((None,), kind="i")

    def __post_init__(self):
        super().__post_init__()
        n = len(self.indices)
        if not (len(self.seeds) == len(self.xs) == len(self.ys) == n):
            raise KpamError(ErrorCode.INVALID_FIELD, f"EvaluateRequest: indices, seeds, xs and ys need equal lengths, got "
                            f"{n}, {len(self.seeds)}, {len(self.xs)}, {len(self.ys)}")


@dataclass(eq=False)
class EvaluateReply(Message):
    """The risks, in request order. NaN marks an evaluation that failed (see the NaN policy)."""

    VERSION = 2  # 2: the worker's code commit

    worker: str = key_chunk()
    indices: np.ndarray = array((None,), kind="i")
    risks: np.ndarray = array((None,), finite=False)
    elapsed_s: float = number(0.0, default=0.0)  # [s] wall time on the worker
    details: list[str] = text(MAX_DETAIL_TEXT, default_factory=list)  # per evaluation, JSON (a rollout's outcome), or none
    code: str = text(MAX_CODE_TEXT, default="")  # the worker's checkout: commit, +dirty (common.provenance.code_commit)

    def __post_init__(self):
        super().__post_init__()
        if self.details and len(self.details) != len(self.risks):
            raise _field_error(f"EvaluateReply: {len(self.details)} details for {len(self.risks)} risks")


@dataclass(eq=False)
class CampaignProgress(Message):
    campaign_id: str = key_chunk()
    status: str  # running | done | failed
    n_evaluations: int
    n_nan_evaluations: int = 0
    stage: str = ""  # e.g. "level 3 (threshold 2.71)"
    estimate: float | None = None
    message: str = text(MAX_MESSAGE_TEXT, default="")


# ---------------------------------------------------------------- kPAM optimisation


@dataclass(eq=False)
class KpamRequest(Message):
    """T_action for a task on detected keypoints. ``task`` names ``common/tasks/<task>.toml``, or
    ``spec_toml`` carries a spec; fixture frames X_WF are the sites the spec's targets are in."""

    VERSION = 2
    task: str = key_chunk(default="")  # a file name in common/tasks, without .toml
    keypoints_W: dict[str, np.ndarray] = array_map((3,))  # [m]
    fixture_frames: dict[str, np.ndarray] = array_map((4, 4))  # X_WF per site name
    oriented_keypoints_W: dict[str, np.ndarray] = array_map((4, 4))  # X_WK per oriented keypoint
    spec_toml: str = text(MAX_TASK_TOML, default="")
    allow_infeasible: bool = False  # reply with the violated flags instead of failing `unreachable`
    geometry_W: np.ndarray | None = array((None, 3), default=None, max_elements=3 * MAX_GEOMETRY_POINTS)  # [m] the
    # object's convex hull's vertices (its completed mesh's): what the task's geometry_half_space terms constrain

    def __post_init__(self):
        super().__post_init__()
        if bool(self.task) == bool(self.spec_toml):
            raise _field_error("KpamRequest: give exactly one of task (a name in common/tasks) and spec_toml")
        for field_name in ("fixture_frames", "oriented_keypoints_W"):
            for name, X in getattr(self, field_name).items():
                _rigid(X, f"KpamRequest.{field_name}[{name!r}]")


@dataclass(eq=False)
class KpamReply(Message):
    """The optimal T_action (in W: X_WO_goal = T_action X_WO), each term's residual [m or rad;
    an oriented target adds ``<name>.rotation``], each constraint's satisfied flag, the total cost."""

    T_action: np.ndarray = array((4, 4))
    residuals: dict[str, float] = field(default_factory=dict)
    satisfied: dict[str, bool] = field(default_factory=dict)
    cost: float = number(0.0, default=0.0)
    iterations: int = number(0, default=0)
    solve_time_s: float = number(0.0, default=0.0)  # [s] wall time of the solve


# ---------------------------------------------------------------- perception


@dataclass(eq=False)
class DetectRequest(Message):
    """Keypoints of one instance of ``category`` in an RGB-D frame with its calibration (as in ``RenderReply``).
    ``mask`` (1 = the instance) selects it; None asks perception's own segmentation. ``keypoints=False``
    asks only for the instance's cloud (no keypoint network: the reply's keypoints are empty)."""

    category: str
    rgb: np.ndarray = array((None, None, 3), kind="u")
    depth: np.ndarray = array((None, None))  # [m], 0 = missing
    K: np.ndarray = array((3, 3))
    X_WC: np.ndarray = array((4, 4))  # camera in W, CV convention (+z forward, +y down)
    mask: np.ndarray | None = array((None, None), kind="u", default=None)
    keypoints: bool = True

    def __post_init__(self):
        super().__post_init__()
        _rigid(self.X_WC, "DetectRequest.X_WC")
        h, w = self.rgb.shape[:2]
        if max(h, w) > MAX_IMAGE_SIDE:
            raise _field_error(f"DetectRequest.rgb: {w}x{h} exceeds {MAX_IMAGE_SIDE} px a side")
        for name in ("depth", "mask"):
            value = getattr(self, name)
            if value is not None and value.shape != (h, w):
                raise _field_error(f"DetectRequest.{name}: shape {value.shape}, rgb is ({h}, {w})")


@dataclass(eq=False)
class DetectReply(Message):
    """Detected keypoints by name: in W [m], and as pixel (u, v) with camera depth z [m]."""

    keypoints_W: dict[str, np.ndarray] = array_map((3,))  # [m]
    keypoints_uvz: dict[str, np.ndarray] = array_map((3,))  # [px, px, m]
    latency_s: float = number(0.0, default=0.0)  # [s] wall time of the detection
    mask_area: int = number(0, default=0)  # [px] of the instance mask used
    points_W: np.ndarray = array((None, 3), default=np.zeros((0, 3)))  # [m] the instance's depth points (subsampled)


@dataclass(eq=False)
class FuseRequest(Message):
    """Several views' detections of one instance, fused into one set of keypoints: per keypoint an (n_views, 3)
    array of the views' positions in W, and the views' clouds together."""

    category: str
    keypoints_W: dict[str, np.ndarray] = array_map((None, 3))  # [m] per keypoint, one row per view
    points_W: np.ndarray = array((None, 3), default=np.zeros((0, 3)))  # [m] the instance's depth points of every view

    def __post_init__(self):
        super().__post_init__()
        _check_cloud(self.points_W, "FuseRequest.points_W")
        names = _category_keypoints(self.category)
        if sorted(self.keypoints_W) != sorted(names):
            raise _field_error(f"FuseRequest.keypoints_W: the {self.category} keypoints are {sorted(names)}, got "
                               f"{sorted(self.keypoints_W)}")
        views = {len(v) for v in self.keypoints_W.values()}
        if not self.keypoints_W or len(views) != 1 or 0 in views:
            raise _field_error(f"FuseRequest.keypoints_W: every keypoint needs the same number (>= 1) of views, got "
                               f"{ {k: len(v) for k, v in self.keypoints_W.items()} }")


@dataclass(eq=False)
class FuseReply(Message):
    """The fused keypoints in W: the per-axis median over the views, a lying object's ends refit to the cloud."""

    keypoints_W: dict[str, np.ndarray] = array_map((3,))  # [m]
    ends_refit: bool = False  # the end keypoints were refit to the cloud (services/perception/lying_axis.py)


@dataclass(eq=False)
class CompleteRequest(Message):
    """Shape completion of one instance: its cloud (every view's, fused) and its keypoints, both in W."""

    category: str
    instance: str = key_chunk()  # the caller's name for the instance, carried into the reply
    points_W: np.ndarray = array((None, 3))  # [m]
    keypoints_W: dict[str, np.ndarray] = array_map((3,))  # [m] detected (or fused)

    def __post_init__(self):
        super().__post_init__()
        _check_cloud(self.points_W, "CompleteRequest.points_W")
        names = _category_keypoints(self.category)
        if sorted(self.keypoints_W) != sorted(names):
            raise _field_error(f"CompleteRequest.keypoints_W: the {self.category} keypoints are {sorted(names)}, got {sorted(self.keypoints_W)}")


@dataclass(eq=False)
class ObjectModel(Message):
    """The hybrid object representation of kPAM-SC (thesis 4.2): an instance's keypoints and its completed
    geometry, a closed mesh in W."""

    category: str
    instance: str = key_chunk()
    mesh_W: TriangleMesh  # closed, in W [m]
    keypoints_W: dict[str, np.ndarray] = array_map((3,))  # [m]
    latency_s: float = number(0.0, default=0.0)  # [s] wall time of the completion


@dataclass(eq=False)
class FitTemplateRequest(Message):
    """The 6-DoF pose baseline (thesis 3.4): fit the category's template to a cloud, initialised by keypoints."""

    category: str
    points_W: np.ndarray = array((None, 3))  # [m] the instance's cloud
    keypoints_W: dict[str, np.ndarray] = array_map((3,))  # [m] detected, for the initial alignment
    seed: int = number(0, 2**63 - 1, default=0)

    def __post_init__(self):
        super().__post_init__()
        _check_cloud(self.points_W, "FitTemplateRequest.points_W")


@dataclass(eq=False)
class FitTemplateReply(Message):
    """The template's pose X_WT, its keypoints and its mesh there (what the baseline plans on)."""

    VERSION = 2
    X_WT: np.ndarray = array((4, 4))
    keypoints_W: dict[str, np.ndarray] = array_map((3,))  # [m]
    rmse: float = number(0.0, default=0.0)  # [m] over the points kept
    fitness: float = number(0.0, 1.0, default=0.0)  # fraction of the points kept
    mesh_W: TriangleMesh | None = None  # the template's surface at X_WT [m]
