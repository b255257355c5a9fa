"""The planner answers KpamRequests (core and bus shell); bad requests are typed errors."""

from __future__ import annotations

import numpy as np
import pytest

from common import keys
from common.errors import ErrorCode, KpamError
from common.local_bus import LocalBus
from common.messages import KpamReply, KpamRequest
from services.planner.core import PlannerCore
from common.tasks import TASKS_DIR
from services.planner.service import declare
from tests.kpam.cases import FRAMES, mug_keypoints_W


@pytest.fixture(scope="module")
def planner():
    return PlannerCore()


def test_core_answers_a_task_request(planner):
    reply = planner.solve_kpam(KpamRequest("mug_on_shelf", mug_keypoints_W(4), FRAMES))
    assert isinstance(reply, KpamReply) and reply.satisfied == {"bottom_on_shelf": True, "upright": True}
    assert set(reply.residuals) == {"bottom_on_shelf", "upright", "handle_yaw"} and reply.solve_time_s > 0
    assert KpamReply.decode(reply.encode()) == reply


def test_core_answers_a_spec_text_request(planner):
    text = (TASKS_DIR / "mug_on_rack.toml").read_text()
    reply = planner.solve_kpam(KpamRequest(keypoints_W=mug_keypoints_W(5), fixture_frames=FRAMES, spec_toml=text))
    assert reply.satisfied == {"handle_on_peg": True}


@pytest.mark.parametrize("request_kw, code, says", [
    (dict(task="mug_on_the_moon"), ErrorCode.INVALID_FIELD, "no task 'mug_on_the_moon'"),
    (dict(task="mug_on_shelf", fixture_frames={}), ErrorCode.INVALID_FIELD, "frame 'shelf_surface' missing"),
    (dict(task="shoe_on_rack"), ErrorCode.INVALID_FIELD, "needs keypoints ['toe'"),
    (dict(spec_toml='name = "x"\nkeypoints = ["a"]\n'), ErrorCode.INVALID_FIELD, "spec_toml.terms: expected at least one"),
])
def test_bad_requests_are_typed_errors(planner, request_kw, code, says):
    kw = dict(keypoints_W=mug_keypoints_W(6), fixture_frames=FRAMES) | request_kw
    with pytest.raises(KpamError) as err:
        planner.solve_kpam(KpamRequest(**kw))
    assert err.value.code is code and says in err.value.message


def test_request_validation():
    for kw in (dict(), dict(task="mug_on_shelf", spec_toml="name = 'x'")):
        with pytest.raises(KpamError) as err:
            KpamRequest(**kw)
        assert err.value.code is ErrorCode.INVALID_FIELD and "exactly one of task" in err.value.message
    with pytest.raises(KpamError) as err:
        KpamRequest("mug_on_shelf", fixture_frames={"shelf_surface": np.diag([2.0, 1.0, 1.0, 1.0])})
    assert err.value.code is ErrorCode.INVALID_FIELD and "shelf_surface" in err.value.message


def test_infeasible_request_is_unreachable_unless_allowed(planner):
    kp = mug_keypoints_W(7)
    spec = ('name = "x"\nkeypoints = ["bottom_center", "top_center"]\n[[terms]]\nname = "b"\nkind = "point_target"\n'
            'keypoint = "bottom_center"\ntarget = [0, 0, 0]\n[[terms]]\nname = "t"\nkind = "point_target"\n'
            'keypoint = "top_center"\ntarget = [0, 0, 1]\n')
    with pytest.raises(KpamError) as err:
        planner.solve_kpam(KpamRequest(keypoints_W=kp, spec_toml=spec))
    assert err.value.code is ErrorCode.UNREACHABLE
    reply = planner.solve_kpam(KpamRequest(keypoints_W=kp, spec_toml=spec, allow_infeasible=True))
    assert not all(reply.satisfied.values()) and reply.residuals["b"] + reply.residuals["t"] > 0.5


def test_the_shell_serves_the_kpam_key(planner):
    with LocalBus() as bus:
        declare(bus, planner, "planner0")
        reply = bus.call(keys.planner_kpam("planner0"), KpamRequest("mug_on_rack", mug_keypoints_W(8), FRAMES), KpamReply)
        assert reply.satisfied == {"handle_on_peg": True}
        with pytest.raises(KpamError) as err:
            bus.call(keys.planner_kpam("planner0"), KpamRequest("nope", mug_keypoints_W(8), FRAMES), KpamReply)
        assert err.value.code is ErrorCode.INVALID_FIELD
