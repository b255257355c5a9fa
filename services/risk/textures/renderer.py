"""A renderer made for texture switching (thesis 8.1.2): one mug on the table, compiled once; a view's texture,
pose, scale, camera and lighting are written into the compiled model in place and uploaded to the GL context.

- texture: the image goes into ``model.tex_data`` and ``mjr_uploadTexture`` (thousands per second);
- scale: the mesh's vertices and the geom's offset are scaled in ``model`` and ``mjr_uploadMesh`` re-sends them;
- pose, camera, lighting: ``qpos``, ``cam_pos``/``cam_quat``, the light and headlight fields, then ``mj_kinematics``.

Only what perception uses is drawn: RGB and depth, from one render (``render.render_rgbd``). Every GL call runs on
the simulator's GL thread (``render.on_gl_thread``).
"""

from __future__ import annotations

import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from common.geometry import apply, make_X, quat_wxyz
from common.messages import LightingSpec
from common.objects import fixtures
from common.objects.mug import MugParams, add_mug, mug_keypoints, mug_trimesh
from common.objects.textures import IMAGE_SIZE, TextureKind, TextureSpec
from common.robot.model import MJCF_PATH, WRIST_CAMERA, camera_intrinsics
from common.scenes import tabletop_fixtures
from services.simulator import render
from services.simulator.scene_builder import R_CV_TO_MJ, add_lights

MUG, CAMERA = "mug", "view"


@lru_cache(maxsize=1)
def wrist_fovy_deg() -> float:
    """The wrist camera's vertical field of view [deg], from the robot's MJCF."""
    camera = ElementTree.parse(MJCF_PATH).find(f".//camera[@name='{WRIST_CAMERA}']")
    return float(camera.get("fovy"))


@dataclass(frozen=True)
class View:
    """Everything a render depends on but the texture."""

    X_WO: np.ndarray  # (4, 4) the mug's frame (its bottom centre, axis +z) in W
    scale: float  # [-] of the mug's geometry about O
    X_WC: np.ndarray  # (4, 4) the camera (CV convention: +z forward, +y down)
    lighting: LightingSpec


@dataclass(frozen=True)
class Frame:
    rgb: np.ndarray  # (H, W, 3) uint8, noiseless
    depth: np.ndarray  # (H, W) float32 [m], noiseless, 0 where nothing was hit
    K: np.ndarray  # (3, 3) [px]
    X_WC: np.ndarray  # (4, 4)
    keypoints_W: np.ndarray  # (k, 3) [m] the truth, in keypoint order


class TextureSwitchRenderer:
    """RGB-D frames of one mug instance (``params``) on the table; ``render(view, image)`` draws it with ``image``."""

    def __init__(self, params: MugParams, width: int, height: int):
        self.params, self.width, self.height = params, width, height
        self.keypoint_names = tuple(mug_keypoints(params))
        self.keypoints_O = np.array(list(mug_keypoints(params).values()))
        self.vertices_O = np.asarray(mug_trimesh(params).vertices)
        self.K = camera_intrinsics(width, height, wrist_fovy_deg())
        self.model = self._compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._geom = m.geom(f"{MUG}_visual").id
        self._mesh = int(m.geom_dataid[self._geom])
        self._texture = int(m.mat_texid[m.geom_matid[self._geom], mujoco.mjtTextureRole.mjTEXROLE_RGB])
        self._camera = m.camera(CAMERA).id
        vert = slice(m.mesh_vertadr[self._mesh], m.mesh_vertadr[self._mesh] + m.mesh_vertnum[self._mesh])
        self._vert, self._base_vert = vert, m.mesh_vert[vert].copy()
        self._base_geom = (m.geom_pos[self._geom].copy(), m.geom_rbound[self._geom], m.geom_aabb[self._geom].copy())
        adr, size = m.tex_adr[self._texture], m.tex_height[self._texture] * m.tex_width[self._texture] * m.tex_nchannel[self._texture]
        self._texels = slice(adr, adr + size)
        self._scale = 1.0
        self._renderer = self._open()

    def _compile(self) -> mujoco.MjModel:
        spec = mujoco.MjSpec()
        table = next(f for f in tabletop_fixtures() if f.kind is fixtures.FixtureKind.TABLE)
        fixtures.add_fixture(spec.worldbody, table)
        blank = TextureSpec(TextureKind.IMAGE, (1.0, 1.0, 1.0), image=np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8))
        add_mug(spec, spec.worldbody, MUG, self.params, blank, pos=np.zeros(3))
        add_lights(spec, LightingSpec())
        spec.worldbody.add_camera(name=CAMERA, fovy=wrist_fovy_deg())
        spec.visual.global_.offwidth, spec.visual.global_.offheight = max(self.width, 640), max(self.height, 480)
        model = spec.compile()
        model.vis.quality.offsamples = 0  # no MSAA, no shadow map: software rendering cost (LIBRARIES.md)
        model.vis.quality.shadowsize = 0
        return model

    @render.on_gl_thread
    def _open(self) -> mujoco.Renderer:
        r = mujoco.Renderer(self.model, self.height, self.width)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        return r

    @render.on_gl_thread
    def close(self) -> None:
        self._renderer.close()

    def pose(self, view: View) -> np.ndarray:
        """The truth: the keypoints in W (k, 3) [m] of the mug posed and scaled as in ``view``."""
        return apply(view.X_WO, view.scale * self.keypoints_O)

    def rest_height(self, R_WO: np.ndarray, scale: float) -> float:
        """[m] the height of O above the table that puts the mug's lowest point on it, turned by R_WO."""
        return float(-(scale * self.vertices_O @ R_WO.T)[:, 2].min())

    @render.on_gl_thread
    def render(self, view: View, image: np.ndarray) -> Frame:
        """The frame of ``view`` with texture ``image`` (IMAGE_SIZE², 3) uint8 on the mug."""
        m, d, r = self.model, self.data, self._renderer
        r._gl_context.make_current()  # the uploads below need it current (mujoco.Renderer's private context)
        m.tex_data[self._texels] = np.ascontiguousarray(image, np.uint8).ravel()
        mujoco.mjr_uploadTexture(m, r._mjr_context, self._texture)
        if view.scale != self._scale:
            pos, rbound, aabb = self._base_geom
            m.mesh_vert[self._vert] = view.scale * self._base_vert
            m.geom_pos[self._geom], m.geom_rbound[self._geom], m.geom_aabb[self._geom] = view.scale * pos, view.scale * rbound, view.scale * aabb
            mujoco.mjr_uploadMesh(m, r._mjr_context, self._mesh)
            self._scale = view.scale
        d.qpos[:3], d.qpos[3:7] = view.X_WO[:3, 3], quat_wxyz(view.X_WO[:3, :3])
        m.cam_pos[self._camera], m.cam_quat[self._camera] = view.X_WC[:3, 3], quat_wxyz(view.X_WC[:3, :3] @ R_CV_TO_MJ)
        light = view.lighting
        m.light_dir[0] = light.key_dir_W / np.linalg.norm(light.key_dir_W)
        m.light_diffuse[0] = light.key_diffuse
        m.vis.headlight.ambient[:] = light.headlight_ambient
        m.vis.headlight.diffuse[:] = light.headlight_diffuse
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        r.update_scene(d, camera=self._camera)
        rgb, depth = render.render_rgbd(r)
        return Frame(rgb, depth, self.K, make_X(d.cam_xmat[self._camera].reshape(3, 3) @ R_CV_TO_MJ, d.cam_xpos[self._camera]),
                     self.pose(view))
