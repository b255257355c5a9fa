"""Zenoh key expressions, one constant or builder per key. Documented in docs/keys.md.

``{inst}`` is a service instance name (``sim0``, ``planner0``…); ``{world}`` a world id.
Zenoh does not load-balance queries between queryables on one key, so every service key
carries its instance: clients pick the instance (liveliness tells who is up).
"""

from __future__ import annotations

import re

from common.message import KEY_CHUNK_CHARS, MAX_KEY_CHUNK

ROOT = "kpam"
SERVICES = ("simulator", "planner", "controller", "perception", "risk")

ALIVE_ALL = f"{ROOT}/alive/**"


def as_chunk(name: str) -> str:
    """``name`` made a key chunk (``common.message.KEY_CHUNK``): other characters become '-', at most MAX_KEY_CHUNK."""
    return re.sub(f"[^{KEY_CHUNK_CHARS}]", "-", name)[:MAX_KEY_CHUNK] or "-"


def alive(service: str, inst: str) -> str:
    """Liveliness token of one service instance."""
    return f"{ROOT}/alive/{service}/{inst}"


def health(service: str, inst: str) -> str:
    """HealthRequest -> HealthReply (query)."""
    return f"{ROOT}/{service}/{inst}/health"


# ---- simulator
def sim_reset(inst: str) -> str:
    """ResetRequest -> ResetReply (query)."""
    return f"{ROOT}/simulator/{inst}/reset"


def sim_step(inst: str, world: str) -> str:
    """StepRequest -> StepReply (query, lockstep)."""
    return f"{ROOT}/simulator/{inst}/{world}/step"


def sim_render(inst: str, world: str) -> str:
    """RenderRequest -> RenderReply (query): RGB-D and calibration, what perception may see."""
    return f"{ROOT}/simulator/{inst}/{world}/render"


def sim_delete(inst: str, world: str) -> str:
    """DeleteWorldRequest -> DeleteWorldReply (query)."""
    return f"{ROOT}/simulator/{inst}/{world}/delete"


def sim_record(inst: str, world: str) -> str:
    """RecordRequest -> RecordReply (query): frames captured while stepping, for videos."""
    return f"{ROOT}/simulator/{inst}/{world}/record"


def sim_joint_state(inst: str, world: str) -> str:
    """RobotState (publication) after every step request, and at 50 Hz in real-time mode."""
    return f"{ROOT}/simulator/{inst}/{world}/joint_state"


# ---- ground truth: scoring and labels only, never perception
def truth(inst: str, world: str) -> str:
    """TruthRequest -> WorldTruth (query); also published once per reset."""
    return f"{ROOT}/truth/{inst}/{world}"


def truth_segmentation(inst: str, world: str) -> str:
    """SegmentationRequest -> SegmentationReply (query)."""
    return f"{ROOT}/truth/{inst}/{world}/segmentation"


# ---- planner
def planner_ik(inst: str) -> str:
    """IkRequest -> IkReply (query)."""
    return f"{ROOT}/planner/{inst}/ik"


def planner_plan(inst: str) -> str:
    """PlanRequest -> PlanReply (query)."""
    return f"{ROOT}/planner/{inst}/plan"


# ---- controller
def ctrl_execute(inst: str) -> str:
    """ExecuteRequest -> ExecuteReply (query; replies on completion)."""
    return f"{ROOT}/controller/{inst}/execute"


def ctrl_gripper(inst: str) -> str:
    """GripperRequest -> GripperReply (query; replies on completion)."""
    return f"{ROOT}/controller/{inst}/gripper"


def ctrl_hold(inst: str) -> str:
    """HoldRequest -> HoldReply (query; replies once the time has passed)."""
    return f"{ROOT}/controller/{inst}/hold"


def ctrl_status(inst: str) -> str:
    """ControllerStatus (publication on change, and query)."""
    return f"{ROOT}/controller/{inst}/status"


def ctrl_servo(inst: str) -> str:
    """ServoCommand (subscription): streamed setpoints, guarded by the watchdog."""
    return f"{ROOT}/controller/{inst}/servo"


# ---- risk campaigns
def risk_worker_alive(inst: str) -> str:
    """Liveliness token of one risk worker."""
    return f"{ROOT}/alive/risk-worker/{inst}"


RISK_WORKERS_ALIVE = f"{ROOT}/alive/risk-worker/*"


def risk_worker_evaluate(inst: str) -> str:
    """EvaluateRequest -> EvaluateReply (query)."""
    return f"{ROOT}/risk/worker/{inst}/evaluate"


def risk_progress(inst: str, campaign_id: str) -> str:
    """CampaignProgress (publication) after every batch of a campaign."""
    return f"{ROOT}/risk/{inst}/campaign/{campaign_id}/progress"


def planner_kpam(inst: str) -> str:
    """KpamRequest -> KpamReply (query): the kPAM optimisation's T_action."""
    return f"{ROOT}/planner/{inst}/kpam"


def planner_grasp(inst: str) -> str:
    """GraspRequest -> GraspReply (query): keypoint-guided grasp candidates with IK."""
    return f"{ROOT}/planner/{inst}/grasp"


# ---- perception
def perception_detect(inst: str) -> str:
    """DetectRequest -> DetectReply (query): keypoints of one instance from RGB-D, calibration and a mask."""
    return f"{ROOT}/perception/{inst}/detect"


def perception_fuse(inst: str) -> str:
    """FuseRequest -> FuseReply (query): several views' keypoints of one instance fused (a lying mug's ends refit)."""
    return f"{ROOT}/perception/{inst}/fuse"


def perception_complete(inst: str) -> str:
    """CompleteRequest -> ObjectModel (query): an instance's keypoints and its completed mesh in W (kPAM-SC)."""
    return f"{ROOT}/perception/{inst}/complete"


def perception_fit_template(inst: str) -> str:
    """FitTemplateRequest -> FitTemplateReply (query): the pose baseline's template fit."""
    return f"{ROOT}/perception/{inst}/fit_template"
