"""The simulator core: worlds by id, answering messages with messages. No bus in here."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from common.errors import ErrorCode, KpamError
from common.message import MAX_ARRAY_ELEMENTS
from common.messages import (
    DeleteWorldReply,
    ControlMode,
    RenderReply,
    RenderRequest,
    ResetReply,
    RecordReply,
    RecordRequest,
    ResetRequest,
    RobotState,
    SegmentationReply,
    SegmentationRequest,
    StepReply,
    StepRequest,
    WorldTruth,
)
from services.simulator.render import Cameras
from services.simulator.sensor_noise import SensorNoise
from services.simulator.world import World

MAX_WORLDS = 32
WORLD_TTL_S = 600.0  # [s] a world no request touched for this long is removed when a reset needs room


@dataclass
class Recording:
    """Frames captured every 1/fps of simulated time while a world steps."""

    cameras: list[int]
    names: list[str]
    fps: float
    width: int
    height: int
    next_time: float = 0.0
    times: list[float] = field(default_factory=list)
    frames: list[list[np.ndarray]] = field(default_factory=list)

    @property
    def max_frames(self) -> int:
        """Frames kept between drains (oldest dropped first): what one RecordReply array may carry."""
        return max(1, MAX_ARRAY_ELEMENTS // (self.width * self.height * 3))


class SimulatorCore:
    """Holds worlds; every public method takes and returns messages and is thread-safe.

    ``realtime=True`` paces stepping to the wall clock (for watching) and lets
    ``hold_tick`` keep worlds moving between requests, holding their last reference.
    """

    def __init__(self, realtime: bool = False, max_worlds: int = MAX_WORLDS, sensor_noise: SensorNoise = SensorNoise(),
                 world_ttl_s: float = WORLD_TTL_S):
        self.realtime = realtime
        self.sensor_noise = sensor_noise  # applied to RenderRequests with noise=True
        self.max_worlds = max_worlds
        self.world_ttl_s = world_ttl_s
        self._worlds: dict[str, World] = {}
        self._used: dict[str, float] = {}  # [s] monotonic time of each world's last request
        self._cameras: dict[str, Cameras] = {}
        self._recordings: dict[str, Recording] = {}
        self._lock = threading.RLock()

    def world_ids(self) -> list[str]:
        with self._lock:
            return sorted(self._worlds)

    def world(self, world_id: str) -> World:
        w = self._worlds.get(world_id)
        if w is None:
            raise KpamError(ErrorCode.UNKNOWN_WORLD, f"no world {world_id!r} (have {sorted(self._worlds)}): send a ResetRequest first")
        self._used[world_id] = time.monotonic()
        return w

    def delete(self, world_id: str) -> DeleteWorldReply:
        with self._lock:
            self.world(world_id)
            self._remove(world_id)
            return DeleteWorldReply(world_id, len(self._worlds))

    def _remove(self, world_id: str) -> None:
        self._worlds.pop(world_id)
        self._used.pop(world_id, None)
        self._recordings.pop(world_id, None)
        self._cameras.pop(world_id).release()

    def _expire_idle(self) -> list[str]:
        """Remove the worlds idle for longer than world_ttl_s; their ids."""
        now = time.monotonic()
        idle = [w for w, t in self._used.items() if now - t > self.world_ttl_s]
        for w in idle:
            self._remove(w)
        return idle

    def reset(self, req: ResetRequest) -> ResetReply:
        world = World(req.world_id, req.scene, req.seed)  # build first: a bad scene leaves the old world intact
        with self._lock:
            if req.world_id not in self._worlds and len(self._worlds) >= self.max_worlds and not self._expire_idle():
                raise KpamError(ErrorCode.OVERSIZE, f"already {self.max_worlds} worlds, none idle for {self.world_ttl_s:.0f} s: "
                                "reuse a world id or delete one (DeleteWorldRequest)")
            if req.world_id in self._worlds:
                self._remove(req.world_id)
            self._worlds[req.world_id] = world
            self._cameras[req.world_id] = Cameras(world.model)
            self._used[req.world_id] = time.monotonic()
            return world.reset_reply()

    def step(self, world_id: str, req: StepRequest) -> StepReply:
        with self._lock:
            return self.world(world_id).step(req, self._after_target(world_id))

    def _after_target(self, world_id: str):
        """What runs after each target: frame capture when recording, wall-clock pacing in real time."""
        capture = self._capture_hook(world_id)
        if not self.realtime:
            return capture
        world = self._worlds[world_id]
        start_wall, start_sim = time.monotonic(), world.data.time

        def pace():
            if capture is not None:
                capture()
            ahead = (world.data.time - start_sim) - (time.monotonic() - start_wall)  # [s] simulation ahead of the clock
            if ahead > 0:
                time.sleep(ahead)

        return pace

    def record(self, world_id: str, req: RecordRequest) -> RecordReply:
        """Drain the frames recorded so far and apply the new recording settings."""
        with self._lock:
            world, cams = self.world(world_id), self._cameras[world_id]
            ids = [cams.camera_id(c) for c in req.cameras]
            old = self._recordings.pop(world_id, None)
            if req.fps > 0 and ids:
                self._recordings[world_id] = Recording(ids, list(req.cameras), req.fps, req.width, req.height, world.data.time, [],
                                                       [[] for _ in ids])
            if old is None or not old.times:
                return RecordReply(np.zeros(0), {})
            return RecordReply(np.array(old.times), {n: np.stack(f) for n, f in zip(old.names, old.frames)})

    def _capture_hook(self, world_id: str):
        rec = self._recordings.get(world_id)
        if rec is None:
            return None
        world, cams = self._worlds[world_id], self._cameras[world_id]

        def capture():
            if world.data.time + 1e-9 < rec.next_time:
                return
            rec.next_time = max(rec.next_time + 1.0 / rec.fps, world.data.time)  # no burst after a long target
            rec.times.append(float(world.data.time))
            for cam, frames in zip(rec.cameras, rec.frames):
                frames.append(cams.rgbd(world.data, cam, rec.width, rec.height, depth=False)[0])
            if len(rec.times) > rec.max_frames:
                del rec.times[0]
                for frames in rec.frames:
                    del frames[0]

        return capture

    def hold_tick(self, duration: float) -> None:
        """Real-time mode: advance every world by ``duration`` [s], holding each one's reference."""
        with self._lock:
            for world in self._worlds.values():
                if world.unstable:
                    continue
                n = max(1, round(duration / world.model.opt.timestep))
                world.step(StepRequest(mode=ControlMode.POSITION, targets=world.q_ref[None], n_steps=n, clamp=True))

    def render(self, world_id: str, req: RenderRequest) -> RenderReply:
        with self._lock:
            world, cams = self.world(world_id), self._cameras[world_id]
            cam = cams.camera_id(req.camera)
            rgb, depth = cams.rgbd(world.data, cam, req.width, req.height, req.depth)
            K, X_WC = cams.calibration(world.data, cam, req.width, req.height)
            if req.noise:
                rgb, depth = self.sensor_noise.apply(rgb, depth, K, world.noise_rng)
            return RenderReply(req.camera, float(world.data.time), rgb, depth, K, X_WC)

    def state(self, world_id: str) -> RobotState:
        with self._lock:
            return self.world(world_id).state()

    def truth(self, world_id: str) -> WorldTruth:
        with self._lock:
            return self.world(world_id).truth()

    def segmentation(self, world_id: str, req: SegmentationRequest) -> SegmentationReply:
        """Per-pixel object ids (1-based, in scene order; 0 = anything else) from the segmentation render."""
        with self._lock:
            world, cams = self.world(world_id), self._cameras[world_id]
            geom = cams.segmentation(world.data, cams.camera_id(req.camera), req.width, req.height)
            m = world.model
            root_to_id = {m.body(o.name).id: i for i, o in enumerate(world.objects, start=1)}
            lut = np.array([root_to_id.get(int(m.body_rootid[m.geom_bodyid[g]]), 0) for g in range(m.ngeom)] + [0], dtype=np.int32)
            ids = lut[geom]  # geom -1 (background) picks the trailing 0
            return SegmentationReply(req.camera, ids, {str(i): o.name for i, o in enumerate(world.objects, start=1)})

    def close(self) -> None:
        with self._lock:
            for c in self._cameras.values():
                c.close()
            self._cameras.clear()
            self._worlds.clear()

