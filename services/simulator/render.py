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
MAX_SPARE = 4  # renderers a released world leaves for the next one, per image size
HIDDEN_GEOM_GROUPS = (3,)  # collision-only geoms (see common/objects): never drawn
_GL_THREAD = ThreadPoolExecutor(max_workers=1, thread_name_prefix="gl")
_SPARE: dict[tuple[int, int], list[mujoco.Renderer]] = {}  # renderers no world holds, by (width, height); GL thread only


def _rebind(renderer: mujoco.Renderer, model: mujoco.MjModel) -> None:
    """Point a renderer at another model: a new MjrContext and MjvScene in its GL context, ~45 ms instead of
    ~100 ms for a new renderer (its GL context and framebuffers are kept). Uses mujoco.Renderer's private
    attributes (mujoco 4.0.1); tests/test_simulator.py checks the frames against a new renderer's."""
    renderer._gl_context.make_current()
    renderer._mjr_context.free()
    renderer._mjr_context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
    mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, renderer._mjr_context)
    renderer._mjr_context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
    renderer._scene = mujoco.MjvScene(model=model, maxgeom=renderer._scene.maxgeom)
    renderer._model = model


def on_gl_thread(method):
    """Run the decorated function on the GL thread, blocking for its result."""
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
            spare = _SPARE.get(key)
            if spare:
                r = spare.pop()
                _rebind(r, self.model)
            else:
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

    @on_gl_thread
    def rgbd(self, data: mujoco.MjData, cam: int, width: int, height: int, depth: bool) -> tuple[np.ndarray, np.ndarray | None]:
        r = self._renderer(width, height)
        r.update_scene(data, camera=cam, scene_option=self._option)
        if not depth:
            return r.render().copy(), None
        return render_rgbd(r)

    @on_gl_thread
    def segmentation(self, data: mujoco.MjData, cam: int, width: int, height: int) -> np.ndarray:
        """(H, W) geom ids, -1 for background."""
        r = self._renderer(width, height)
        r.enable_segmentation_rendering()
        try:
            r.update_scene(data, camera=cam, scene_option=self._option)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        geom = seg[..., 0].copy()
        geom[seg[..., 1] != mujoco.mjtObj.mjOBJ_GEOM] = -1
        return geom

    @on_gl_thread
    def release(self) -> None:
        """This world's renderers are spare for the next world (up to MAX_SPARE per size), the rest closed."""
        for key, r in self._renderers.items():
            r.disable_depth_rendering()
            r.disable_segmentation_rendering()
            spare = _SPARE.setdefault(key, [])
            if len(spare) < MAX_SPARE:
                spare.append(r)
            else:
                r.close()
        self._renderers.clear()

    @on_gl_thread
    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


def render_rgbd(renderer: mujoco.Renderer) -> tuple[np.ndarray, np.ndarray]:
    """RGB (H, W, 3) uint8 and depth (H, W) float32 [m] (0 where nothing was hit) of the renderer's current
    scene, from one render: mujoco.Renderer renders once per buffer. Uses its private GL context, MjrContext and
    viewport (mujoco 4.0.1); tests/test_simulator.py checks both against the Renderer's own two renders."""
    renderer._gl_context.make_current()
    mujoco.mjr_render(renderer._rect, renderer.scene, renderer._mjr_context)
    rgb = np.empty((renderer.height, renderer.width, 3), np.uint8)
    ndc = np.empty((renderer.height, renderer.width), np.float32)
    mujoco.mjr_readPixels(rgb, ndc, renderer._rect, renderer._mjr_context)
    model = renderer.model
    return np.flipud(rgb).copy(), np.flipud(metric_depth(ndc, model)).copy()


def metric_depth(ndc: np.ndarray, model: mujoco.MjModel) -> np.ndarray:
    """A perspective camera's reversed-z depth buffer (mjDEPTH_ZEROFAR: 1 at the near plane, 0 at the far one) ->
    depth along the optical axis [m], float32, 0 where nothing was hit (at the far plane)."""
    near = np.float32(model.vis.map.znear * model.stat.extent)
    far = np.float32(model.vis.map.zfar * model.stat.extent)
    z = (far * near / (near + ndc.astype(np.float64) * (far - near))).astype(np.float32)
    z[z >= 0.99 * far] = 0.0
    return z
