"""Offscreen RGB-D and segmentation rendering with calibration (CV camera convention).

Every GL call runs on one thread (``_GL_THREAD``): a GL context is current in one thread at a time
(EGL refuses another with EGL_BAD_ACCESS), and the service answers renders and steps (which
capture video frames) on different threads.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import mujoco
import numpy as np

from common.errors import ErrorCode, KpamError
from common.geometry import make_X
from common.robot.model import camera_intrinsics
from services.simulator.scene_builder import R_CV_TO_MJ

MAX_RENDERERS = 4  # image sizes kept per world (each holds a GL context and buffers)
HIDDEN_GEOM_GROUPS = (3,)  # collision-only geoms (see common/objects): never drawn
_GL_THREAD = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gl")


def _on_gl_thread(method):
    def run(*args, **kw):
        return _GL_THREAD.submit(method, *args, **kw).result()

    run.__doc__ = method.__doc__
    return run


class Cameras:
    """Renderers of one model, one per image size, made on first use."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._option = mujoco.MjvOption()
        for g in HIDDEN_GEOM_GROUPS:
            self._option.geomgroup[g] = 0

    def _renderer(self, width: int, height: int) -> mujoco.Renderer:
        key = (width, height)
        if key in self._renderers:
            self._renderers[key] = self._renderers.pop(key)  # most recently used last
        else:
            if len(self._renderers) >= MAX_RENDERERS:
                self._renderers.pop(next(iter(self._renderers))).close()
            self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, width)
            self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, height)
            r = mujoco.Renderer(self.model, height, width)
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False  # shadows dominate software rendering
            self._renderers[key] = r
        return self._renderers[key]

    def camera_id(self, name: str) -> int:
        cid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cid < 0:
            names = [self.model.camera(i).name for i in range(self.model.ncam)]
            raise KpamError(ErrorCode.INVALID_FIELD, f"no camera {name!r}; this world has {names}")
        return cid

    def calibration(self, data: mujoco.MjData, cam: int, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """K (3, 3) [px] and X_WC, the camera in world with +z forward, +y down."""
        K = camera_intrinsics(width, height, float(self.model.cam_fovy[cam]))
        X_WC = make_X(data.cam_xmat[cam].reshape(3, 3) @ R_CV_TO_MJ, data.cam_xpos[cam])
        return K, X_WC

    @_on_gl_thread
    def rgbd(self, data: mujoco.MjData, cam: int, width: int, height: int, depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        r = self._renderer(width, height)
        r.update_scene(data, camera=cam, scene_option=self._option)
        rgb = r.render().copy()
        if not depth:
            return rgb, None
        r.enable_depth_rendering()
        r.update_scene(data, camera=cam, scene_option=self._option)
        z = r.render().astype(np.float32)
        r.disable_depth_rendering()
        z[z >= 0.99 * self.model.vis.map.zfar * self.model.stat.extent] = 0.0  # nothing hit
        return rgb, z

    @_on_gl_thread
    def segmentation(self, data: mujoco.MjData, cam: int, width: int, height: int) -> np.ndarray:
        """(H, W) geom ids, -1 for background."""
        r = self._renderer(width, height)
        r.enable_segmentation_rendering()
        r.update_scene(data, camera=cam, scene_option=self._option)
        seg = r.render()
        r.disable_segmentation_rendering()
        geom = seg[..., 0].copy()
        geom[seg[..., 1] != mujoco.mjtObj.mjOBJ_GEOM] = -1
        return geom

    @_on_gl_thread
    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
