"""Scene specs as data: the standard tabletop, with a random procedural object from a seed."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from common.geometry import make_X, rot_axis_angle
from common.messages import CameraSpec, FixtureKind, FixtureSpec, LightingSpec, ObjectSpec, SceneSpec
from common.objects.splits import draw_instance_seed
from common.robot.model import Q_HOME

OBJECT_REGION_X = (0.45, 0.62)  # [m] where objects start on the table, in front of the robot
OBJECT_REGION_Y = (-0.12, 0.12)  # [m]
# A shoe (up to 32 cm long, its frame at the sole's centre) turned any way must clear the shelf
# (edge at y = -0.22) and the bin (floor from x = 0.75): its centre stays nearer the middle.
SHOE_REGION_X = (0.42, 0.58)  # [m]
SHOE_REGION_Y = (-0.05, 0.05)  # [m]
DROP_HEIGHT = 0.13  # [m] of a lying object's frame above the table when dropped (clears any mug)
# A lying mug rests on its body with its handle at least this far from pointing down: the model's mass is on its axis
# and MuJoCo's contacts have no rolling resistance, so a mug dropped with its handle lower tips over it and rolls on
# without end (of 40 val drops, all 9 with the handle within 51 deg of down rolled 12-53 cm: off the table, to the
# robot's base; all 31 from 62 deg on lay where they fell)
MUG_HANDLE_FROM_DOWN_MIN = np.radians(60.0)  # [rad]


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """X_WC of a camera at ``eye`` looking at ``target`` (CV convention: +z forward, +y down)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    return make_X(np.column_stack([x, np.cross(z, x), z]), eye)


def tabletop_fixtures() -> list[FixtureSpec]:
    """Table (top at z = 0), a shelf on the right, a mug rack on the left, a container behind."""
    return [
        FixtureSpec(FixtureKind.TABLE, "table", np.eye(4)),
        FixtureSpec(FixtureKind.SHELF, "shelf", make_X(p=[0.45, -0.42, 0.10])),
        FixtureSpec(FixtureKind.MUG_RACK, "rack", make_X(rot_axis_angle([0, 0, 1], np.pi / 2), [0.5, 0.38, 0.0])),
        FixtureSpec(FixtureKind.CONTAINER, "bin", make_X(p=[0.85, 0.0, 0.0])),
    ]


EXTERNAL_EYE = (1.35, 0.75, 0.65)  # [m] the external camera, watching the workspace from the front-left (videos)
EXTERNAL_TARGET = (0.5, 0.0, 0.12)  # [m] what it looks at


def external_camera(eye=EXTERNAL_EYE, target=EXTERNAL_TARGET) -> CameraSpec:
    """A camera at ``eye`` looking at ``target`` [m] in W, for videos."""
    return CameraSpec("external", look_at(np.asarray(eye, float), np.asarray(target, float)), fovy_deg=50.0)


def object_region(category: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """(x, y) ranges [m] where an object of ``category`` starts on the table."""
    return (SHOE_REGION_X, SHOE_REGION_Y) if category == "shoe" else (OBJECT_REGION_X, OBJECT_REGION_Y)


def single_object_scene(category: str, seed: int) -> SceneSpec:
    """The tabletop with one object of ``category``, instance, texture, position and yaw drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    instance_seed, texture_seed = (int(s) for s in rng.integers(0, 2**62, size=2))
    region_x, region_y = object_region(category)
    x, y, yaw = rng.uniform(*region_x), rng.uniform(*region_y), rng.uniform(-np.pi, np.pi)
    return scene_spec(SceneSample(category, instance_seed, texture_seed, float(x), float(y), float(yaw)))


@dataclass(frozen=True)
class SceneSample:
    """One sampled scene as plain numbers, the input a runner or a risk scenario draws: the object
    (category, instance seed, texture seed), its pose on the table, the lighting and the external
    camera (the defaults: the standard workcell's). ``scene_spec`` turns it into the SceneSpec the
    simulator builds."""

    category: str
    instance_seed: int
    texture_seed: int
    x: float  # [m] of the object's frame on the table, in W
    y: float  # [m]
    yaw: float  # [rad] about W's z
    lying: bool = False  # dropped on its side from DROP_HEIGHT (it falls to rest: step before looking)
    roll: float = 0.0  # [rad] in [-pi, pi]: a lying object's turn about its own axis (``resting_roll``)
    key_light_dir: tuple[float, float, float] = (0.2, 0.0, -1.0)  # where the key light shines, in W (z < 0)
    key_light: float = 0.7  # [-] its diffuse grey level
    ambient: float = 0.35  # [-] the headlight's ambient grey level
    headlight: float = 0.4  # [-] the headlight's diffuse grey level
    camera_eye: tuple[float, float, float] = EXTERNAL_EYE  # [m] the external camera (videos), in W
    camera_target: tuple[float, float, float] = EXTERNAL_TARGET  # [m]

    def to_dict(self) -> dict:
        return asdict(self)


def on_its_side(X_WO: np.ndarray, roll: float, category: str) -> np.ndarray:
    """An upright object's pose X_WO laid on its side, turned about its own axis by ``roll`` [rad] in [-pi, pi]
    (``resting_roll``), DROP_HEIGHT above the table: step the world and it falls to rest."""
    R = X_WO[:3, :3] @ rot_axis_angle([1, 0, 0], np.pi / 2) @ rot_axis_angle([0, 0, 1], resting_roll(category, roll))
    return make_X(R, [X_WO[0, 3], X_WO[1, 3], DROP_HEIGHT])


def resting_roll(category: str, roll: float) -> float:
    """The turn [rad] about a lying object's own axis that ``roll`` in [-pi, pi] stands for: for a mug, mapped
    linearly onto the turns that keep its handle MUG_HANDLE_FROM_DOWN_MIN or more from pointing down (the handle,
    on O's +x, points down at -pi/2); for other objects, ``roll`` itself."""
    if category != "mug":
        return roll
    return -np.pi / 2 + MUG_HANDLE_FROM_DOWN_MIN + (roll + np.pi) / (2 * np.pi) * (2 * np.pi - 2 * MUG_HANDLE_FROM_DOWN_MIN)


def scene_spec(sample: SceneSample) -> SceneSpec:
    """The standard tabletop with the sample's object (named after its category) where the sample puts it."""
    X_WO = make_X(rot_axis_angle([0, 0, 1], sample.yaw), [sample.x, sample.y, 0.0])
    if sample.lying:
        X_WO = on_its_side(X_WO, sample.roll, sample.category)
    obj = ObjectSpec(sample.category, sample.category, sample.instance_seed, sample.texture_seed, X_WO)
    lighting = LightingSpec(np.asarray(sample.key_light_dir, float), sample.key_light, sample.ambient, sample.headlight)
    return SceneSpec(tabletop_fixtures(), [obj], [external_camera(sample.camera_eye, sample.camera_target)],
                     q_init=Q_HOME.copy(), gripper_width_init=0.1, lighting=lighting)


def draw_scene_sample(category: str, split: str, seed: int, lying: bool = False) -> SceneSample:
    """A scene of one instance of ``split`` (``common.objects.splits``): instance, texture, position in
    ``object_region`` and yaw from ``seed``; ``lying`` lays it on its side, turned about its own axis."""
    rng = np.random.default_rng([seed, 0])
    instance_seed, texture_seed = draw_instance_seed(split, rng), int(rng.integers(0, 2**62))
    region_x, region_y = object_region(category)
    x, y, yaw = rng.uniform(*region_x), rng.uniform(*region_y), rng.uniform(-np.pi, np.pi)
    roll = rng.uniform(-np.pi, np.pi) if lying else 0.0
    return SceneSample(category, instance_seed, texture_seed, float(x), float(y), float(yaw), lying, float(roll))
