"""End to end over Zenoh: every service is its own process on loopback (fixture ``stack_endpoint``)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import jsonschema
import numpy as np
import pytest

from common import codec, keys
from common.bus import Bus, BusConfig
from common.errors import ErrorCode, KpamError
from common.messages import ControlMode, HealthReply, HealthRequest, ResetReply, StepReply, StepRequest
from common.robot.model import Q_HOME, Q_MAX
from common.schema import schema_document
from common.scenes import single_object_scene
from services.episodes.lift import run_lift_episode
from services.episodes.toolkit import LIFT_HEIGHT
from services.episodes.client import Stack
from services.supervisor import INSTANCES
from common.message_examples import EXAMPLES

pytestmark = pytest.mark.e2e


def good_step(bus, world):
    return bus.call(keys.sim_step("sim0", world), StepRequest(ControlMode.POSITION, Q_HOME[None]), StepReply)


def wire_with(**changes) -> bytes:
    d = EXAMPLES[StepRequest].to_wire()
    d.update(changes)
    return codec.pack(d)


BAD_PAYLOADS = {
    "malformed msgpack": (b"\xc1\x00\xff", ErrorCode.MALFORMED),
    "wrong schema version": (wire_with(_v=2), ErrorCode.WRONG_VERSION),
    "wrong message type": (EXAMPLES[HealthRequest].encode(), ErrorCode.WRONG_TYPE),
    "NaN": (wire_with(targets=np.full((3, 7), np.nan)), ErrorCode.NOT_FINITE),
    "inf": (wire_with(gripper_force=float("inf")), ErrorCode.NOT_FINITE),
    "wrong shape": (wire_with(targets=np.zeros((3, 8))), ErrorCode.INVALID_FIELD),
    "oversize": (b"\x00" * (codec.MAX_PAYLOAD_BYTES + 1), ErrorCode.OVERSIZE),
}


@pytest.fixture
def world(bus):
    Stack(bus).reset("e2e", single_object_scene("mug", 5), 5)
    return "e2e"


def test_every_service_answers_health(bus):
    for service, inst in INSTANCES.items():
        reply = bus.call(keys.health(service, inst), HealthRequest(), HealthReply)
        assert (reply.service, reply.instance) == (service, inst)
    wanted = {keys.alive(s, i) for s, i in INSTANCES.items()}
    assert wait_until(lambda: set(bus.alive()) >= wanted), bus.alive()  # tokens reach a new subscriber asynchronously


def wait_until(predicate, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.05)
    return predicate()


def test_alive_reports_tokens_the_subscriber_saw_when_the_query_comes_back_empty(bus, stack_endpoint, monkeypatch):
    monkeypatch.setattr(bus, "_query_alive", lambda pattern, timeout: set())  # what zenoh 1.10.2 sometimes answers under load
    key = keys.alive("test", "token0")
    with Bus(BusConfig(connect=(stack_endpoint,))) as other:
        other.announce(key)
        assert wait_until(lambda: key in bus.alive())
        assert key not in bus.alive("kpam/alive/risk/*")  # the pattern still filters
    assert wait_until(lambda: key not in bus.alive())  # gone with the session that held it


@pytest.mark.parametrize("case", list(BAD_PAYLOADS), ids=list(BAD_PAYLOADS))
def test_bad_input_gets_a_typed_error_and_the_service_answers_the_next_request(bus, world, case):
    payload, code = BAD_PAYLOADS[case]
    before = good_step(bus, world).state.time
    with pytest.raises(KpamError) as err:
        bus.call_raw(keys.sim_step("sim0", world), payload, StepReply, timeout=30.0)
    assert err.value.code is code
    after = good_step(bus, world).state.time
    assert after == pytest.approx(before + 0.002)  # the bad request did not step the world


def test_a_declared_querier_streams_lockstep_steps(bus, world):
    querier = bus.querier(keys.sim_step("sim0", world), StepReply)
    times = [querier.call(StepRequest(ControlMode.POSITION, Q_HOME[None], n_steps=5)).state.time for _ in range(3)]
    assert np.allclose(np.diff(times), 0.01)


def test_a_query_that_is_not_answered_in_time_is_a_timeout(bus):
    from common.bus import Bus, BusConfig

    with Bus(BusConfig(connect=bus.config.connect)) as slow:
        slow.serve("kpam/test/slow", HealthRequest, lambda _r, _k: time.sleep(2.0) or HealthReply("t", "0", "0", 0.0))
        time.sleep(0.5)
        with pytest.raises(KpamError) as err:
            bus.call("kpam/test/slow", HealthRequest(), HealthReply, timeout=0.5)
    assert err.value.code is ErrorCode.TIMEOUT


def test_unknown_world_is_a_typed_error(bus):
    with pytest.raises(KpamError) as err:
        good_step(bus, "no-such-world")
    assert err.value.code is ErrorCode.UNKNOWN_WORLD


def test_out_of_limit_targets_are_refused_or_clamped(bus, world):
    q = Q_HOME.copy()
    q[5] = Q_MAX[5] + 0.5
    with pytest.raises(KpamError) as err:
        bus.call(keys.sim_step("sim0", world), StepRequest(ControlMode.POSITION, q[None]), StepReply)
    assert err.value.code is ErrorCode.OUT_OF_LIMITS
    reply = bus.call(keys.sim_step("sim0", world), StepRequest(ControlMode.POSITION, q[None], clamp=True), StepReply)
    assert reply.clamped and reply.state.q_cmd[5] == pytest.approx(Q_MAX[5])


def test_bad_scene_reset_is_refused(bus):
    d = EXAMPLES[type(EXAMPLES[StepRequest])].to_wire()  # a StepRequest sent to the reset key
    with pytest.raises(KpamError) as err:
        bus.call_raw(keys.sim_reset("sim0"), codec.pack(d), ResetReply)
    assert err.value.code is ErrorCode.WRONG_TYPE


@pytest.mark.slow
def test_lift_episode_end_to_end(bus):
    """reset -> render -> IK -> execute: reach the pre-grasp within 2 mm / 0.5 deg, close on the
    mug by friction, lift it 10 cm and hold it for 2 s of simulated time."""
    stack = Stack(bus)
    result = run_lift_episode(stack, seed=7, world_id="lift")
    img = stack.render("lift", "wrist_camera")
    assert img.rgb.shape == (240, 320, 3) and np.all(img.depth >= 0)
    assert result.pre_grasp_pos_err < 2e-3 and np.degrees(result.pre_grasp_rot_err) < 0.5
    assert result.success, result.reason
    assert result.rise >= LIFT_HEIGHT - 0.005
    assert result.slip < 0.01


def spy_one(bus, world, stack_endpoint, *flags) -> str:
    """What `kpam spy` prints for one joint state of ``world``."""
    spy = subprocess.Popen([sys.executable, "-m", "services.cli", "spy", keys.sim_joint_state("sim0", "*"), "--count", "1",
                            "--connect", stack_endpoint, *flags], stdout=subprocess.PIPE, text=True)
    time.sleep(1.5)  # the subscriber has joined
    for _ in range(20):
        good_step(bus, world)
        if spy.poll() is not None:
            break
        time.sleep(0.1)
    return spy.communicate(timeout=10)[0]


def test_spy_prints_decoded_joint_state(bus, world, stack_endpoint):
    out = spy_one(bus, world, stack_endpoint)
    assert keys.sim_joint_state("sim0", world) in out
    assert "_type: 'RobotState'" in out and "q_cmd: float64[7]" in out


def test_spy_json_prints_a_line_that_validates_against_the_schema(bus, world, stack_endpoint):
    line = json.loads(spy_one(bus, world, stack_endpoint, "--json").splitlines()[0])
    assert line["key"] == keys.sim_joint_state("sim0", world)
    jsonschema.Draft202012Validator({**schema_document(), "$ref": "#/$defs/RobotState"}).validate(line["message"])
    assert line["message"]["q"]["shape"] == [7]


def test_health_asked_without_a_payload_answers_json_as_curl_through_rest_would(bus):
    def get():  # what the REST plugin sends for a GET; a fresh session may not know the queryable yet (Bus.call retries too)
        return list(bus.session.get(keys.health("simulator", "sim0"), timeout=5.0))

    assert wait_until(get, timeout=10.0)
    replies = get()
    assert replies[0].ok is not None
    assert str(replies[0].ok.encoding).startswith("application/json")
    health = json.loads(replies[0].ok.payload.to_bytes())
    assert health["_type"] == "HealthReply" and health["instance"] == "sim0"
