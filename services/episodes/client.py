"""A typed client of the whole service stack, over Zenoh or in-process through the same cores."""

from __future__ import annotations

import time

import numpy as np

from common import keys
from common.bus import Bus
from common.errors import KpamError
from common.local_bus import LocalBus
from common.messages import (
    CollisionScene,
    CompleteRequest,
    DeleteWorldReply,
    DeleteWorldRequest,
    DetectReply,
    DetectRequest,
    ExecuteReply,
    ExecuteRequest,
    FitTemplateReply,
    FitTemplateRequest,
    FuseReply,
    FuseRequest,
    GraspReply,
    GraspRequest,
    ObjectModel,
    GripperReply,
    GripperRequest,
    HoldReply,
    HoldRequest,
    HealthReply,
    HealthRequest,
    IkReply,
    IkRequest,
    KpamReply,
    KpamRequest,
    PathKind,
    PlanReply,
    PlanRequest,
    RecordReply,
    RecordRequest,
    RenderReply,
    RenderRequest,
    ResetReply,
    ResetRequest,
    SceneSpec,
    SegmentationReply,
    SegmentationRequest,
    StepReply,
    StepRequest,
    TruthRequest,
    WorldTruth,
)

CALL_TIMEOUT = 120.0  # [s] wall; an execute call lasts as long as its motion takes to simulate


class Stack:
    """Calls to one simulator, planner, controller and perception instance, by name."""

    def __init__(self, bus: Bus | LocalBus, sim: str = "sim0", planner: str = "planner0", ctrl: str = "ctrl0",
                 perception: str = "perception0"):
        self.bus, self.sim, self.planner, self.ctrl, self.perception = bus, sim, planner, ctrl, perception

    # simulator
    def reset(self, world_id: str, scene: SceneSpec, seed: int) -> ResetReply:
        return self.bus.call(keys.sim_reset(self.sim), ResetRequest(world_id, scene, seed), ResetReply, CALL_TIMEOUT)

    def delete(self, world_id: str) -> DeleteWorldReply:
        return self.bus.call(keys.sim_delete(self.sim, world_id), DeleteWorldRequest(), DeleteWorldReply, CALL_TIMEOUT)

    def step(self, world_id: str, req: StepRequest) -> StepReply:
        return self.bus.call(keys.sim_step(self.sim, world_id), req, StepReply, CALL_TIMEOUT)

    def render(self, world_id: str, camera: str, width: int = 320, height: int = 240, depth: bool = True) -> RenderReply:
        return self.bus.call(keys.sim_render(self.sim, world_id), RenderRequest(camera, width, height, depth), RenderReply, CALL_TIMEOUT)

    def record(self, world_id: str, cameras: list[str], fps: float = 15.0, width: int = 320, height: int = 240) -> RecordReply:
        """Frames since the last call; then record ``cameras`` at ``fps`` (0 stops)."""
        return self.bus.call(keys.sim_record(self.sim, world_id), RecordRequest(cameras, fps, width, height), RecordReply, CALL_TIMEOUT)

    def truth(self, world_id: str) -> WorldTruth:
        """Ground truth: for scoring and labels only."""
        return self.bus.call(keys.truth(self.sim, world_id), TruthRequest(), WorldTruth, CALL_TIMEOUT)

    def segmentation(self, world_id: str, camera: str, width: int = 320, height: int = 240) -> SegmentationReply:
        """Ground-truth segmentation: for labels only."""
        return self.bus.call(keys.truth_segmentation(self.sim, world_id), SegmentationRequest(camera, width, height), SegmentationReply, CALL_TIMEOUT)

    # planner
    def ik(self, X_WG: np.ndarray, q_seed: np.ndarray | None = None, seed: int = 0) -> IkReply:
        return self.bus.call(keys.planner_ik(self.planner), IkRequest(X_WG, q_seed, seed=seed), IkReply, CALL_TIMEOUT)

    def plan(self, q_start: np.ndarray, X_WG_goal: np.ndarray, kind: PathKind = PathKind.JOINT, seed: int = 0,
             collision: CollisionScene | None = None, q_seed_goal: np.ndarray | None = None) -> PlanReply:
        req = PlanRequest(q_start, X_WG_goal, kind, seed, collision=collision, q_seed_goal=q_seed_goal)
        return self.bus.call(keys.planner_plan(self.planner), req, PlanReply, CALL_TIMEOUT)

    def grasp(self, req: GraspRequest) -> GraspReply:
        return self.bus.call(keys.planner_grasp(self.planner), req, GraspReply, CALL_TIMEOUT)

    def kpam(self, req: KpamRequest) -> KpamReply:
        return self.bus.call(keys.planner_kpam(self.planner), req, KpamReply, CALL_TIMEOUT)

    # perception
    def detect(self, req: DetectRequest) -> DetectReply:
        return self.bus.call(keys.perception_detect(self.perception), req, DetectReply, CALL_TIMEOUT)

    def fuse(self, req: FuseRequest) -> FuseReply:
        return self.bus.call(keys.perception_fuse(self.perception), req, FuseReply, CALL_TIMEOUT)

    def fit_template(self, req: FitTemplateRequest) -> FitTemplateReply:
        return self.bus.call(keys.perception_fit_template(self.perception), req, FitTemplateReply, CALL_TIMEOUT)

    def complete(self, req: CompleteRequest) -> ObjectModel:
        return self.bus.call(keys.perception_complete(self.perception), req, ObjectModel, CALL_TIMEOUT)

    # controller
    def execute(self, world_id: str, path: np.ndarray, speed: float = 0.5, settle_s: float = 0.2,
                abort_force: float | None = None, force_axis_S: np.ndarray | None = None) -> ExecuteReply:
        req = ExecuteRequest(self.sim, world_id, path, speed, settle_s, abort_force, force_axis_S)
        return self.bus.call(keys.ctrl_execute(self.ctrl), req, ExecuteReply, CALL_TIMEOUT)

    def hold(self, world_id: str, duration: float, q: np.ndarray | None = None) -> HoldReply:
        """The world runs ``duration`` [s] with the arm held at ``q`` (None: where the servo holds it)."""
        return self.bus.call(keys.ctrl_hold(self.ctrl), HoldRequest(self.sim, world_id, duration, q), HoldReply, CALL_TIMEOUT)

    def gripper(self, world_id: str, width: float, force: float = 40.0) -> GripperReply:
        return self.bus.call(keys.ctrl_gripper(self.ctrl), GripperRequest(self.sim, world_id, width, force), GripperReply, CALL_TIMEOUT)

    def wait_healthy(self, timeout: float) -> None:
        """Until the simulator, planner, controller and perception all answer health (TIMEOUT after ``timeout`` s)."""
        deadline = time.monotonic() + timeout
        for service, inst in (("simulator", self.sim), ("planner", self.planner), ("controller", self.ctrl),
                              ("perception", self.perception)):
            while True:
                try:
                    self.health(service, inst)
                    break
                except KpamError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.5)

    def health(self, service: str, inst: str) -> HealthReply:
        return self.bus.call(keys.health(service, inst), HealthRequest(), HealthReply, 5.0)
