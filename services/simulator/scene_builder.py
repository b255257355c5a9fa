"""Compile a ``SceneSpec`` into a MuJoCo model: the robot MJCF plus fixtures, objects and cameras."""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from common.errors import ErrorCode, KpamError
from common.geometry import quat_wxyz
from common.messages import LightingSpec, SceneSpec
from common.objects import fixtures
from common.objects.registry import get_category
from common.robot.model import ARM_JOINTS, KD_ARM, KP_ARM, MJCF_PATH, TAU_MAX

# CV camera frame (+z forward, +y down) to MuJoCo's (-z forward, +y up).
R_CV_TO_MJ = np.diag([1.0, -1.0, -1.0])

# [physics steps] of raw wrist force/torque readings MuJoCo keeps (a history-only buffer: no delay) for the
# simulator's low-pass filter of them (world.WRENCH_FILTER_S; older readings weigh less than 1e-15 there).
WRENCH_HISTORY = 512
WRIST_SENSORS = ("wrist_force", "wrist_torque")
ARM_BODY = "iiwa_link_1"  # the first moving link: it and everything below it are gravity-compensated

@dataclass(frozen=True)
class SceneObject:
    """A free object of the compiled world, with its keypoints in its own frame O."""

    name: str
    category: str
    params: object
    keypoints_O: dict[str, np.ndarray]


def build_model(scene: SceneSpec) -> tuple[mujoco.MjModel, list[SceneObject]]:
    """Compile the scene; a spec MuJoCo cannot build is an INVALID_FIELD error naming the part."""
    spec = mujoco.MjSpec.from_file(str(MJCF_PATH))
    add_joint_impedance_servo(spec)
    world = spec.worldbody
    names = [f.name for f in scene.fixtures] + [o.name for o in scene.objects] + [c.name for c in scene.cameras]
    if len(set(names)) != len(names):
        raise KpamError(ErrorCode.INVALID_FIELD, f"SceneSpec: names must be unique, got {names}")
    taken = _robot_names(spec)
    for name in names:
        if not name or name in taken:
            raise KpamError(ErrorCode.INVALID_FIELD, f"SceneSpec: name {name!r} is empty or taken by the robot model")
    for f in scene.fixtures:
        fixtures.add_fixture(world, f)
    objects = []
    for o in scene.objects:
        category = get_category(o.category)
        params = category.sample_params(np.random.default_rng(o.instance_seed))
        texture = category.sample_texture(np.random.default_rng(o.texture_seed))
        category.add_body(spec, world, o.name, params, texture, pos=o.X_WO[:3, 3], quat=quat_wxyz(o.X_WO[:3, :3]))
        objects.append(SceneObject(o.name, o.category, params, category.keypoints(params)))
    add_lights(spec, scene.lighting)
    for c in scene.cameras:
        world.add_camera(name=c.name, pos=c.X_WC[:3, 3], quat=quat_wxyz(c.X_WC[:3, :3] @ R_CV_TO_MJ), fovy=c.fovy_deg)
    try:
        model = spec.compile()
    except ValueError as exc:
        raise KpamError(ErrorCode.INVALID_FIELD, f"SceneSpec does not compile: {exc}") from exc
    model.vis.quality.offsamples = 0  # no MSAA: software rendering cost (LIBRARIES.md)
    model.vis.quality.shadowsize = 0  # no shadow map (the renderers draw no shadows): a renderer is made 145 -> 100 ms
    return model, objects


def add_joint_impedance_servo(spec: mujoco.MjSpec) -> None:
    """The robot's joint controller, run by MuJoCo on the current state inside every physics step (as
    the iiwa's joint-impedance mode): each arm motor of the MJCF becomes ``force = KP ctrl - KP q - KD
    dq``, so that ``ctrl = q_ref + KD / KP dq_ff`` gives ``KP (q_ref - q) + KD (dq_ff - dq)``; gravity on
    everything the arm carries is compensated as actuator force (body gravcomp, joint
    actuatorgravcomp: gravity only, not Coriolis), and the sum is clamped to TAU_MAX (joint
    actuatorfrcrange). The MJCF file keeps the published torque motors, which raw-MuJoCo users drive
    with joint_impedance_torque (tests/raw_grasp.py); placo loads it too.

    The wrist force/torque sensors also keep their last WRENCH_HISTORY raw readings, for the world's filter."""
    for name, kp, kd, tau_max in zip(ARM_JOINTS, KP_ARM, KD_ARM, TAU_MAX):
        act = spec.actuator(name)
        act.gaintype, act.biastype = mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_AFFINE
        act.gainprm = np.r_[kp, np.zeros(len(act.gainprm) - 1)]
        act.biasprm = np.r_[0.0, -kp, -kd, np.zeros(len(act.biasprm) - 3)]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE  # ctrl is a joint position now
        joint = spec.joint(name)
        joint.actgravcomp = True
        joint.actfrclimited = mujoco.mjtLimited.mjLIMITED_TRUE
        joint.actfrcrange = [-tau_max, tau_max]
    carried = [spec.body(ARM_BODY)]
    while carried:
        body = carried.pop()
        body.gravcomp = 1.0
        carried.extend(body.bodies)
    for name in WRIST_SENSORS:
        spec.sensor(name).nsample = WRENCH_HISTORY


def _robot_names(spec: mujoco.MjSpec) -> set[str]:
    """Names of the robot's bodies, geoms, sites and cameras, which a scene may not reuse."""
    return {e.name for kind in (spec.bodies, spec.geoms, spec.sites, spec.cameras) for e in kind if e.name}


def add_lights(spec: mujoco.MjSpec, lighting: LightingSpec) -> None:
    """A key light from above the robot's shoulder and a soft ambient headlight."""
    spec.visual.headlight.ambient = [lighting.headlight_ambient] * 3
    spec.visual.headlight.diffuse = [lighting.headlight_diffuse] * 3
    spec.worldbody.add_light(name="key_light", pos=[0.3, 0.0, 2.0], dir=list(lighting.key_dir_W), diffuse=[lighting.key_diffuse] * 3,
                             castshadow=False)

