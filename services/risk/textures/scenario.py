"""Scenario `textures/mug`: the deployed keypoint perception under texture switching (thesis sec. 8.1).

- X, continuous (sec. 8.1.1), uniform over the box X_NAMES / X_LOW / X_HIGH: the mug's pose on the table
  (position, yaw; lying on its side below LYING_FRACTION of the ``lying`` coordinate, then turned by ``roll``
  about its own axis, handle up), its scale, the camera (the keypoint network's training view ranges of
  ``services.datagen.views``: distance, elevation, azimuth about the direction to the robot, aim jitter, roll
  about the optical axis) and the lighting (key light direction and intensity, the headlight's ambient and
  diffuse: ``kpam data``'s ranges).
- Y, empirical: the N_TEXTURES textures of ``texture_set``, embedded by the texture VAE's latent means.
- r(x, y; seed): render the fixed mug (the first ``test`` instance; sec. 8.1 keeps the geometry fixed) with
  texture y as x puts it, at the keypoint network's training resolution, with the default sensor noise
  seeded from the evaluation seed; run the deployed perception on it (the geometric segmentation and the
  keypoint network, batched over the evaluations); the risk is the largest keypoint error [cm] against the
  truth from x, RISK_NO_DETECTION where the segmentation finds no object.
- `textures/mug/detected`: the same r where the segmentation found the mug, 0 where it found nothing. A miss is not a
  silent keypoint error (the pipeline knows it saw nothing and looks again), and the few missed views (~6e-5 of the
  prior) are a plateau above every threshold that splitting's chains rarely reach: table 8.1 estimates the silent
  errors by splitting on this scenario and counts the misses apart, by naive Monte Carlo.
- Failure: r >= THRESHOLD_CM (the thesis's table 8.1 sweeps 3.5-5 cm; ``kpam reproduce table-8.1`` picks its own).

Registered when this module is imported (``services.risk.scenarios.PLUGIN_MODULES``).
"""

from __future__ import annotations

from functools import partial

import numpy as np

from common.geometry import make_X, rot_axis_angle
from common.messages import LightingSpec
from common.objects.registry import get_category
from common.objects.splits import split_range
from common.scenes import object_region
from services.datagen import views
from services.risk.empirical import EmpiricalSet
from services.risk.priors import BoxUniform
from services.risk.scenarios import Scenario, register
from services.risk.textures import texture_set
from services.risk.textures.renderer import Frame, TextureSwitchRenderer, View

RESOLUTION = views.DEFAULT_SIZE  # [px] width, height: what the keypoint network was trained on (episodes render 320x240)
LYING_FRACTION = views.LYING_PROBABILITY["mug"]  # of the `lying` coordinate's range: the mug lies on its side
SCALE = (0.85, 1.15)  # [-] of the mug's geometry
KEY_TILT_DEG = 45.0  # [deg] the key light's direction at most this far from straight down
THRESHOLD_CM = 4.0  # [cm] a perception failure (thesis eq. 8.3)
RISK_NO_DETECTION = 100.0  # [cm] the risk of a view where the segmentation finds no object
NET_CHUNK = 8  # views per network call: a view's risk does not depend on the batch it came in

_region_x, _region_y = object_region("mug")
X_BOX = {  # name: (low, high), in this order
    "x": _region_x, "y": _region_y, "yaw": (-np.pi, np.pi),  # [m], [m], [rad]
    "lying": (0.0, 1.0), "roll": (0.0, np.pi),  # [-], [rad] about the mug's axis when lying (0..pi: handle up)
    "scale": SCALE,
    "distance": views.VIEW_DISTANCE,  # [m] camera to aim point
    "elevation": views.VIEW_ELEVATION_DEG, "azimuth": (-views.VIEW_AZIMUTH_DEG, views.VIEW_AZIMUTH_DEG),  # [deg]
    "aim_x": (-views.AIM_JITTER, views.AIM_JITTER), "aim_y": (-views.AIM_JITTER, views.AIM_JITTER),  # [m]
    "aim_z": (-views.AIM_JITTER, views.AIM_JITTER),
    "camera_roll": (-views.VIEW_ROLL_DEG, views.VIEW_ROLL_DEG),  # [deg]
    "key_tilt": (0.0, KEY_TILT_DEG), "key_azimuth": (-180.0, 180.0),  # [deg]
    "key_diffuse": views.KEY_LIGHT_DIFFUSE, "headlight_ambient": views.HEADLIGHT_AMBIENT,
    "headlight_diffuse": views.HEADLIGHT_DIFFUSE,
}
X_NAMES = tuple(X_BOX)


def x_prior() -> BoxUniform:
    low, high = np.array(list(X_BOX.values()), float).T
    return BoxUniform(low, high)


def mug_params():
    """The fixed mug: the first instance of the test split."""
    return get_category("mug").sample_params(np.random.default_rng(split_range("test").start))


def mug_rotation(v: dict[str, float], params) -> np.ndarray:
    """R_WO: turned by yaw; lying, on its side along the line where its wall touches the table (a tapered wall
    tilts the axis), turned by roll about its axis."""
    R_yaw = rot_axis_angle([0, 0, 1], v["yaw"])
    if v["lying"] >= LYING_FRACTION:
        return R_yaw
    r_bottom, r_top = params.outer_radius(0.0), params.outer_radius(params.height)
    tilt = np.arctan2(r_bottom - r_top, params.height)
    return R_yaw @ rot_axis_angle([1, 0, 0], np.pi / 2 + tilt) @ rot_axis_angle([0, 0, 1], v["roll"])


def view_of(x: np.ndarray, renderer: TextureSwitchRenderer) -> View:
    """The render of continuous input x (X_NAMES order) for ``renderer``."""
    v = dict(zip(X_NAMES, (float(c) for c in x)))
    R_WO = mug_rotation(v, renderer.params)
    X_WO = make_X(R_WO, [v["x"], v["y"], renderer.rest_height(R_WO, v["scale"])])
    aim_W = renderer.pose(View(X_WO, v["scale"], np.eye(4), LightingSpec())).mean(axis=0)
    X_WC = views.camera_pose(aim_W, np.array([v["aim_x"], v["aim_y"], v["aim_z"]]), v["distance"], v["elevation"],
                             v["azimuth"], v["camera_roll"])
    tilt, azimuth = np.radians(v["key_tilt"]), np.radians(v["key_azimuth"])
    key_dir_W = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)])
    lighting = LightingSpec(key_dir_W, v["key_diffuse"], v["headlight_ambient"], v["headlight_diffuse"])
    return View(X_WO, v["scale"], X_WC, lighting)


class TextureRisk:
    """r(x, y; seed) [cm]: render, noise, segment, detect (the network batched over the evaluations); a view where
    nothing is segmented has risk ``no_detection_risk``."""

    def __init__(self, no_detection_risk: float = RISK_NO_DETECTION):
        import torch

        from services.perception.core import PerceptionCore

        torch.set_num_threads(1)  # one core per worker: workers are the parallelism
        self.renderer = TextureSwitchRenderer(mug_params(), *RESOLUTION)
        self.detector = PerceptionCore().detector("mug")
        self.textures = texture_set.textures()
        self.no_detection_risk = no_detection_risk

    def __call__(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> np.ndarray:
        return self.with_details(xs, ys, seeds)[0]

    def sense(self, x: np.ndarray, y: int, seed: int) -> tuple[Frame, np.ndarray, np.ndarray, np.ndarray]:
        """The frame of (x, y), the sensor's noisy RGB and depth (noise from ``seed``) and the segmentation's mask."""
        from services.perception.segmentation import segment_target
        from services.simulator.sensor_noise import SensorNoise

        frame = self.renderer.render(view_of(x, self.renderer), self.textures[int(y)])
        rgb, depth = SensorNoise().apply(frame.rgb, frame.depth, frame.K, np.random.default_rng(int(seed)))
        try:
            mask = segment_target(depth, frame.K, frame.X_WC).mask
        except ValueError:  # no support plane in view
            mask = np.zeros(depth.shape, np.uint8)
        return frame, rgb, depth, mask

    def _perceive(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> tuple[list, list]:
        """Each evaluation's ``sense`` and the detector's output for it (None where nothing was segmented)."""
        sensed = [self.sense(x, y, seed) for x, y, seed in zip(xs, ys, seeds)]
        found = self.detector.detect_many([(rgb, depth, mask, f.K, f.X_WC) for f, rgb, depth, mask in sensed], chunk=NET_CHUNK)
        return sensed, found

    def _score(self, frame: Frame, mask: np.ndarray, out) -> tuple[float, dict]:
        """The risk [cm] of one detector output against the frame's truth, and its details."""
        if out is None:
            return self.no_detection_risk, {"detected": False, "mask_px": int(mask.sum())}
        errors_cm = 100.0 * np.linalg.norm(out[1] - frame.keypoints_W, axis=1)
        return float(errors_cm.max()), {"detected": True, "mask_px": int(mask.sum()),
                                        "errors_cm": {k: round(float(e), 3) for k, e in zip(self.renderer.keypoint_names, errors_cm)}}

    def with_details(self, xs: np.ndarray, ys: np.ndarray, seeds: np.ndarray) -> tuple[np.ndarray, list[dict]]:
        sensed, found = self._perceive(xs, ys, seeds)
        scored = [self._score(f, mask, out) for (f, _, _, mask), out in zip(sensed, found)]
        return np.array([risk for risk, _ in scored]), [detail for _, detail in scored]

    def picture(self, x: np.ndarray, y: int, seed: int) -> tuple[float, np.ndarray]:
        """The risk of (x, y; seed) and what perception saw: the noisy RGB, the mask tinted red, the true keypoints
        green and the detected ones yellow (3×3 px), upscaled 3×."""
        from common.camera import project

        [(frame, rgb, _, mask)], [found] = self._perceive(x[None], np.array([y]), np.array([seed], np.uint64))
        risk, _ = self._score(frame, mask, found)
        image = rgb.copy()
        image[mask > 0] = (0.6 * image[mask > 0] + [102, 0, 0]).astype(np.uint8)
        marks = [(project(frame.K, frame.X_WC, frame.keypoints_W), (0, 255, 0))] + ([] if found is None else [(found[0], (255, 255, 0))])
        for uvz, colour in marks:
            for u, v, _ in uvz:
                u, v = int(round(u)), int(round(v))
                image[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2] = colour
        return risk, np.kron(image, np.ones((3, 3, 1), np.uint8))

    def replay(self, x: np.ndarray, y: int, seed: int, video) -> tuple[float, dict]:
        """`kpam risk replay`: the risk again, and the picture of the view beside ``video`` (as a PNG)."""
        from PIL import Image

        risk, image = self.picture(x, y, seed)
        path = video.with_suffix(".png")
        path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(image).save(path)
        return risk, {"artifact": str(path)}


def texture_scenario(name: str = "textures/mug", no_detection_risk: float = RISK_NO_DETECTION) -> Scenario:
    return Scenario(name=name, x_prior=x_prior(), y_set=EmpiricalSet(texture_set.N_TEXTURES),
                    y_embedding=texture_set.embedding(), threshold=THRESHOLD_CM,
                    make_risk=partial(TextureRisk, no_detection_risk))


register("textures/mug", texture_scenario)
register("textures/mug/detected", partial(texture_scenario, "textures/mug/detected", 0.0))
