"""One valid instance of every message type: the round-trip tests' cases, the fuzzer's seeds
(``bench/fuzz.py``) and the examples of the generated schema (``docs/schema.json``)."""

from __future__ import annotations

import numpy as np

from common import messages as m
from common.message import Message
from common.scenes import single_object_scene

STATE = m.RobotState(time=1.5, q=np.linspace(-1, 1, 7), dq=np.full(7, 0.1), q_cmd=np.zeros(7), tau_ext=np.arange(7.0),
                     wrench_S=np.arange(6.0), gripper_width=0.05, X_WG=np.eye(4))
SCENE = single_object_scene("mug", 3)
RNG = np.random.default_rng(0)
TETRAHEDRON = m.TriangleMesh(np.array([[0.0, 0, 0], [0.05, 0, 0], [0, 0.05, 0], [0, 0, 0.05]]),
                             np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
KEYPOINTS = {"bottom_center": np.zeros(3), "top_center": np.array([0.0, 0.0, 0.1]), "handle_center": np.array([0.06, 0.0, 0.05])}
COLLISION = m.CollisionScene(SCENE.fixtures, [TETRAHEDRON], TETRAHEDRON, 0.04)

EXAMPLES: dict[type, Message] = {
    m.ErrorReply: m.ErrorReply(m.ErrorCode.UNKNOWN_WORLD, "no world 'x'"),
    m.HealthRequest: m.HealthRequest(),
    m.HealthReply: m.HealthReply("simulator", "sim0", "0.1.0", 3.5, {"worlds": "a,b"}),
    m.FixtureSpec: SCENE.fixtures[1],
    m.ObjectSpec: SCENE.objects[0],
    m.CameraSpec: SCENE.cameras[0],
    m.SceneSpec: SCENE,
    m.ResetRequest: m.ResetRequest("w0", SCENE, 7),
    m.RobotState: STATE,
    m.ResetReply: m.ResetReply("w0", STATE, ["mug"], ["external", "wrist_camera"], 0.002, {"shelf_surface": np.eye(4)}),
    m.StepRequest: m.StepRequest(m.ControlMode.POSITION, RNG.normal(size=(3, 7)) * 0.1, dq_ff=np.zeros((3, 7)),
                                 gripper_width=np.array([0.1, 0.05, 0.0]), gripper_force=30.0, n_steps=2, clamp=True, record=True,
                                 expect_q_cmd=np.zeros(7)),
    m.StepReply: m.StepReply(m.StepStatus.OK, STATE, True, 0.01, np.zeros((3, 7)), np.arange(3.0), np.full(3, 0.05), ""),
    m.RenderRequest: m.RenderRequest("wrist_camera", 64, 48, True),
    m.RenderReply: m.RenderReply("wrist_camera", 0.5, RNG.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                                 RNG.random((48, 64)).astype(np.float32), np.eye(3), np.eye(4)),
    m.DeleteWorldRequest: m.DeleteWorldRequest(),
    m.DeleteWorldReply: m.DeleteWorldReply("w0", 3),
    m.RecordRequest: m.RecordRequest(["external"], 10.0, 64, 48),
    m.RecordReply: m.RecordReply(np.arange(2.0), {"external": np.zeros((2, 48, 64, 3), np.uint8)}),
    m.TruthRequest: m.TruthRequest(),
    m.ObjectTruth: m.ObjectTruth("mug", np.eye(4), {"top_center": np.ones(3)}, {"radius": 0.04}, 1),
    m.ContactSpan: m.ContactSpan("robot/wsg_finger_left", "mug", 1.2, 1.5, 0.0004),
    m.WorldTruth: m.WorldTruth("w0", 2.0, {"mug": m.ObjectTruth("mug", np.eye(4), {"top_center": np.ones(3)}, {}, 1)},
                               [m.ContactSpan("mug", "table", 0.0, 2.0, 0.0001)]),
    m.SegmentationRequest: m.SegmentationRequest("wrist_camera", 64, 48),
    m.SegmentationReply: m.SegmentationReply("wrist_camera", np.zeros((48, 64), np.int32), {"1": "mug"}),
    m.IkRequest: m.IkRequest(np.eye(4), np.zeros(7), 4, 9, 1e-3, 1e-2),
    m.IkReply: m.IkReply(np.zeros(7), 1e-4, 1e-3, 2),
    m.TriangleMesh: TETRAHEDRON,
    m.CompleteRequest: m.CompleteRequest("mug", "target", RNG.normal(size=(50, 3)) * 0.03, KEYPOINTS),
    m.ObjectModel: m.ObjectModel("mug", "target", TETRAHEDRON, KEYPOINTS, 0.01),
    m.CollisionScene: COLLISION,
    m.PlanRequest: m.PlanRequest(np.zeros(7), np.eye(4), m.PathKind.CARTESIAN, 3, 0.02, COLLISION),
    m.PlanReply: m.PlanReply(np.zeros((5, 7)), 1e-4, 1e-3),
    m.FitTemplateRequest: m.FitTemplateRequest("mug", np.zeros((50, 3)), {"top_center": np.ones(3)}, seed=2),
    m.FitTemplateReply: m.FitTemplateReply(np.eye(4), {"top_center": np.ones(3)}, 0.002, 0.97),
    m.FuseRequest: m.FuseRequest("mug", {k: np.ones((3, 3)) for k in ("bottom_center", "top_center", "handle_center")},
                                 np.zeros((50, 3))),
    m.FuseReply: m.FuseReply({"top_center": np.ones(3)}, True),
    m.LightingSpec: m.LightingSpec(np.array([0.1, 0.2, -1.0]), 0.5, 0.2, 0.3),
    m.GraspRequest: m.GraspRequest("mug", np.zeros((50, 3)), {"top_center": np.ones(3)}, np.zeros(7), seed=3),
    m.GraspReply: m.GraspReply(np.tile(np.eye(4), (2, 1, 1)), np.tile(np.eye(4), (2, 1, 1)), np.full(2, 0.04),
                               np.array([2.1, 1.7]), np.zeros((2, 7)), np.tile(np.eye(4), (2, 1, 1)), np.full(2, 0.03)),
    m.ExecuteRequest: m.ExecuteRequest("sim0", "w0", np.zeros((2, 7)), 0.3, 0.1),
    m.ExecuteReply: m.ExecuteReply(m.ExecStatus.DONE, STATE, 1.2, 0.01, ""),
    m.GripperRequest: m.GripperRequest("sim0", "w0", 0.02, 30.0, 1.0),
    m.GripperReply: m.GripperReply(STATE, True),
    m.HoldRequest: m.HoldRequest("sim0", "w0", 0.5, np.zeros(7)),
    m.HoldReply: m.HoldReply(STATE),
    m.StatusRequest: m.StatusRequest(),
    m.ControllerStatus: m.ControllerStatus("ctrl0", m.ControllerMode.HELD, "sim0", "w0", 0.5, "watchdog"),
    m.ServoCommand: m.ServoCommand("sim0", "w0", np.zeros(7)),
    m.EvaluateRequest: m.EvaluateRequest("c1", "analytic/four-branch", np.arange(3), np.array([5, 6, 7]), np.zeros((3, 2)), np.zeros(3, int)),
    m.EvaluateReply: m.EvaluateReply("w0", np.arange(3), np.array([0.5, np.nan, np.inf]), 0.01, ['{"success": true}', "{}", "{}"]),
    m.CampaignProgress: m.CampaignProgress("c1", "running", 1000, 2, "level 2", 1e-3, ""),
    m.KpamRequest: m.KpamRequest("mug_on_shelf", {"bottom_center": np.zeros(3), "top_center": np.ones(3)},
                                 {"shelf_surface": np.eye(4)}, {"bottom_center": np.eye(4)}),
    m.KpamReply: m.KpamReply(np.eye(4), {"bottom_on_shelf": 1e-9, "upright": 0.0}, {"bottom_on_shelf": True}, 1e-4, 3, 0.002),
    m.DetectRequest: m.DetectRequest("mug", RNG.integers(0, 255, (48, 64, 3), dtype=np.uint8), RNG.random((48, 64)).astype(np.float32),
                                     np.eye(3), np.eye(4), np.ones((48, 64), np.uint8)),
    m.DetectReply: m.DetectReply({"top_center": np.ones(3)}, {"top_center": np.array([32.0, 24.0, 0.6])}, 0.004, 120,
                                 np.zeros((120, 3))),
}
