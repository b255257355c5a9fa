"""What every episode shares: the wall clock per phase, the video recorder, the one failure type and
the result skeleton."""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common.errors import INFRASTRUCTURE, KpamError
from common.messages import ExecStatus, ExecuteReply
from services.episodes.client import Stack

FAILURES = ("perception", "planning", "grasp", "execution")  # a failed episode's category
LIFT_HEIGHT = 0.10  # [m] straight up after closing on an object
IMAGE_SIZE = (320, 240)  # [px] every wrist-camera frame of an episode (perception, settle, belief): the simulator
# makes a renderer per image size and world, ~0.14 s each
VIDEO_FPS = 15.0  # [frames/s] of simulated time
VIDEO_SIZE = (320, 240)  # [px] per camera


class EpisodeFailed(Exception):
    """An episode that cannot go on: its category (one of FAILURES), a reason naming the phase and, for a
    motion that stopped, how it ended (``stopped``)."""

    def __init__(self, category: str, reason: str, stopped: ExecStatus | None = None):
        super().__init__(reason)
        self.category, self.reason, self.stopped = category, reason, stopped


def phase(category: str, call, *args, **kw):
    """``call(*args, **kw)``; a typed error from a service becomes an ``EpisodeFailed`` of ``category``,
    except an infrastructure fault (``common.errors.INFRASTRUCTURE``), which propagates."""
    try:
        return call(*args, **kw)
    except KpamError as exc:
        if exc.code in INFRASTRUCTURE:
            raise
        raise EpisodeFailed(category, f"{exc.code.value}: {exc.message}") from None


def unless_unreachable(call, *args, **kw):
    """``call(*args, **kw)``, or None where it failed for want of a path (a planning failure); any other
    failure propagates."""
    try:
        return call(*args, **kw)
    except EpisodeFailed as exc:
        if exc.category != "planning":
            raise
        return None


def executed(reply: ExecuteReply, what: str, category: str = "execution") -> ExecuteReply:
    """The reply of a motion that ended DONE; any other end fails the episode, naming ``what``."""
    if reply.status is not ExecStatus.DONE:
        raise EpisodeFailed(category, f"{what}: {reply.status.value}: {reply.message}", reply.status)
    return reply


@dataclass
class EpisodeResult:
    """What every episode reports; a failed one has ``failure`` (one of FAILURES) and a reason."""

    seed: int = 0
    success: bool = False
    failure: str = ""
    reason: str = ""
    sim_time: float = 0.0  # [s]
    wall_time: float = 0.0  # [s]
    timings: dict[str, float] = field(default_factory=dict)  # [s] wall per phase

    def to_dict(self) -> dict:
        return asdict(self)


class Clock:
    """Wall time per phase: ``lap(name)`` closes the phase that began at the last lap."""

    def __init__(self):
        self.timings: dict[str, float] = {}
        self.started = self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.timings[name] = now - self._t
        self._t = now

    def elapsed(self) -> float:
        return time.perf_counter() - self.started


class Recorder:
    """Drains wrist and external frames from the simulator on a thread while the episode runs."""

    CAMERAS = ["external", "wrist_camera"]
    DRAIN_PERIOD = 0.5  # [s] wall, keeps each reply well under the message size limit

    def __init__(self, stack: Stack, world_id: str):
        self.stack, self.world_id = stack, world_id
        self.chunks: list[np.ndarray] = []
        self._stop = threading.Event()
        stack.record(world_id, self.CAMERAS, fps=VIDEO_FPS, width=VIDEO_SIZE[0], height=VIDEO_SIZE[1])
        self._thread = threading.Thread(target=self._drain_loop, daemon=True)
        self._thread.start()

    def _drain(self, fps: float) -> None:
        rec = self.stack.record(self.world_id, self.CAMERAS if fps else [], fps=fps, width=VIDEO_SIZE[0], height=VIDEO_SIZE[1])
        if len(rec.times):
            self.chunks.append(np.concatenate([rec.frames[c] for c in self.CAMERAS], axis=2))  # side by side

    def _drain_loop(self) -> None:
        while not self._stop.wait(self.DRAIN_PERIOD):
            self._drain(VIDEO_FPS)

    def save(self, path: Path) -> None:
        import imageio.v2 as imageio

        self._stop.set()
        self._thread.join()
        self._drain(0.0)
        if self.chunks:
            path.parent.mkdir(parents=True, exist_ok=True)
            imageio.mimwrite(path, list(np.concatenate(self.chunks)), fps=VIDEO_FPS, macro_block_size=8)
