"""No message can kill or wedge a service: the findings of the hardening issue, each as a test.

Decoding refuses what would break a key, a limit or the decoder; a handler's exception of any
kind becomes a typed reply; a service whose serving threads stop says so on health and exits."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time
import types

import numpy as np
import pytest
import zenoh

import common.bus
from common import codec, keys
from common.bus import Bus, BusConfig
from common.errors import ErrorCode, KpamError
from common.messages import (
    ControlMode, ExecuteRequest, GripperReply, GripperRequest, HealthReply, HealthRequest, IkRequest, KpamRequest, PlanRequest,
    ResetReply, ResetRequest, RobotState, ServoCommand, StepRequest,
)
from common.robot.model import Q_HOME
from common.scenes import single_object_scene
from common.service_shell import EXIT_CANNOT_SERVE
from services.episodes.client import Stack
from common.message_examples import EXAMPLES
from tests.test_e2e import wait_until


def decode_error(msg_type, wire: dict) -> KpamError:
    with pytest.raises(KpamError) as err:
        msg_type.decode(codec.pack(wire))
    return err.value


def wire_of(msg_type, **changes) -> dict:
    d = EXAMPLES[msg_type].to_wire()
    d.update(changes)
    return d


KEY_FIELDS = [(ServoCommand, "sim"), (ServoCommand, "world_id"), (GripperRequest, "sim"), (ExecuteRequest, "world_id"),
              (ResetRequest, "world_id")]
BAD_CHUNKS = {"": ErrorCode.INVALID_FIELD, "$x": ErrorCode.INVALID_FIELD, "a/b": ErrorCode.INVALID_FIELD,
              "a*": ErrorCode.INVALID_FIELD, "x" * 70_000: ErrorCode.OVERSIZE, "x" * 65: ErrorCode.OVERSIZE}


@pytest.mark.parametrize("msg_type,name", KEY_FIELDS, ids=[f"{t.__name__}.{n}" for t, n in KEY_FIELDS])
@pytest.mark.parametrize("chunk", list(BAD_CHUNKS), ids=["empty", "dollar", "slash", "star", "70k", "65"])
def test_names_that_become_key_chunks_are_checked_at_decode(msg_type, name, chunk):
    err = decode_error(msg_type, wire_of(msg_type, **{name: chunk}))
    assert err.code is BAD_CHUNKS[chunk] and name in err.message
    assert len(err.message) < 300  # the 70k name is not echoed back


@pytest.mark.parametrize("version", [True, 1.0, "1", None])
def test_the_schema_version_must_be_the_integer(version):
    assert decode_error(ServoCommand, wire_of(ServoCommand, _v=version)).code is ErrorCode.WRONG_VERSION


@pytest.mark.parametrize("msg_type,name,rows", [(IkRequest, "q_seed", False), (PlanRequest, "q_start", False),
                                                (ServoCommand, "q", False), (ExecuteRequest, "path", True)])
def test_joint_values_outside_the_limits_are_refused(msg_type, name, rows):
    q = Q_HOME.copy()
    q[2] = 4.45  # [rad] the plan start that was accepted
    err = decode_error(msg_type, wire_of(msg_type, **{name: np.stack([Q_HOME, q]) if rows else q}))
    assert err.code is ErrorCode.OUT_OF_LIMITS and name in err.message and "4.45" in err.message


def test_a_huge_task_name_is_oversize_not_internal():
    err = decode_error(KpamRequest, wire_of(KpamRequest, task="t" * 10_000_000))
    assert err.code is ErrorCode.OVERSIZE


def test_deep_nesting_is_malformed():
    nested = 0
    for _ in range(200):
        nested = [nested]
    assert decode_error(IkRequest, wire_of(IkRequest, X_WG=nested)).code is ErrorCode.MALFORMED


class Panic(BaseException):
    """Stands for zenoh's PanicException, which is no Exception."""


@pytest.mark.e2e
def test_a_handler_raising_a_base_exception_gets_internal_and_the_next_query_an_answer(bus):
    calls = []

    def handler(_req, _key):
        calls.append(1)
        if len(calls) == 1:
            raise Panic("panicked")
        return HealthReply("t", "t0", "0", 0.0)

    with Bus(BusConfig(connect=bus.config.connect)) as server:
        server.serve("kpam/test/panic", HealthRequest, handler)
        time.sleep(0.3)
        with pytest.raises(KpamError) as err:
            bus.call("kpam/test/panic", HealthRequest(), HealthReply)
        assert err.value.code is ErrorCode.INTERNAL and "Panic" in err.value.message
        assert bus.call("kpam/test/panic", HealthRequest(), HealthReply).instance == "t0"
        server.check_serving()


@pytest.mark.e2e
def test_a_subscriber_callback_raising_a_base_exception_keeps_its_subscription(bus):
    got = []

    def callback(_key, msg):
        got.append(msg)
        raise Panic("in a callback")

    with Bus(BusConfig(connect=bus.config.connect)) as listener:
        listener.subscribe("kpam/test/sub", HealthReply, callback)
        time.sleep(0.3)
        for _ in range(3):
            bus.put("kpam/test/sub", HealthReply("t", "t0", "0", 0.0))
            time.sleep(0.1)
        assert wait_until(lambda: len(got) == 3)


class BreakingQueue:
    """Fault injection: a queryable whose queue breaks after its first query."""

    def __init__(self, queryable):
        self.queryable, self.served = queryable, 0

    def recv(self):
        if self.served:
            raise RuntimeError("queue broke")
        self.served += 1
        return self.queryable.recv()


class BreakingSession:
    def __init__(self, session, broken_key: str):
        self.session, self.broken_key = session, broken_key

    def __getattr__(self, name):
        return getattr(self.session, name)

    def declare_queryable(self, key):
        q = self.session.declare_queryable(key)
        return BreakingQueue(q) if key == self.broken_key else q


def breaking_zenoh(broken_key: str):
    """The zenoh module as ``common.bus`` sees it, with sessions whose ``broken_key`` queue breaks."""
    return types.SimpleNamespace(**{**vars(zenoh), "open": lambda c: BreakingSession(zenoh.open(c), broken_key)})


BROKEN = "kpam/test/broken"


@pytest.mark.e2e
def test_health_fails_once_a_serving_thread_has_stopped(bus, monkeypatch):
    monkeypatch.setattr(common.bus, "zenoh", breaking_zenoh(BROKEN))
    with Bus(BusConfig(connect=bus.config.connect)) as server:
        server.serve(BROKEN, HealthRequest, lambda _r, _k: HealthReply("t", "t0", "0", 0.0))
        time.sleep(0.3)
        server.check_serving()
        bus.call(BROKEN, HealthRequest(), HealthReply)  # its one query: then its queue breaks
        assert wait_until(lambda: server.failed is not None)
        with pytest.raises(KpamError) as err:
            server.check_serving()
    assert err.value.code is ErrorCode.INTERNAL and BROKEN in err.value.message and "queue broke" in err.value.message


@pytest.mark.e2e
def test_a_service_that_cannot_serve_exits_to_be_restarted(stack_endpoint):
    script = textwrap.dedent(f"""
        import common.bus
        from common.bus import BusConfig
        from common.messages import HealthReply, HealthRequest
        from common.service_shell import run_service
        from tests.test_hardening import BROKEN, breaking_zenoh

        common.bus.zenoh = breaking_zenoh(BROKEN)
        def declare(bus):
            bus.serve(BROKEN, HealthRequest, lambda r, k: HealthReply("t", "t0", "0", 0.0))
            return dict
        run_service("tester", "t0", BusConfig(connect=({stack_endpoint!r},)), declare)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with Bus(BusConfig(connect=(stack_endpoint,))) as bus:
            assert wait_until(lambda: keys.alive("tester", "t0") in bus.alive(), timeout=20)
            bus.call(keys.health("tester", "t0"), HealthRequest(), HealthReply)  # healthy
            bus.call(BROKEN, HealthRequest(), HealthReply)
        assert proc.wait(timeout=20) == EXIT_CANNOT_SERVE
    finally:
        proc.kill()
    out = proc.stdout.read()
    assert "cannot serve (serving kpam/test/broken stopped" in out


@pytest.mark.e2e
def test_the_findings_do_not_kill_the_stack(bus):
    """The issue's reproductions against the real processes: each gets a typed error (or is dropped, for a
    publication) and the service goes on answering health and real requests."""
    huge = "x" * 70_000
    bus.session.put(keys.ctrl_servo("ctrl0"), codec.pack(wire_of(ServoCommand, sim=huge)))
    for msg_type, reply_type, key, changes in [
        (GripperRequest, GripperReply, keys.ctrl_gripper("ctrl0"), {"sim": huge}),
        (ExecuteRequest, GripperReply, keys.ctrl_execute("ctrl0"), {"world_id": "$x"}),
        (ResetRequest, ResetReply, keys.sim_reset("sim0"), {"world_id": "w" * 10_000_000}),
        (ResetRequest, ResetReply, keys.sim_reset("sim0"), {"world_id": "a/b"}),
    ]:
        with pytest.raises(KpamError) as err:
            bus.call_raw(key, codec.pack(wire_of(msg_type, **changes)), reply_type, timeout=30.0)
        assert err.value.code in (ErrorCode.INVALID_FIELD, ErrorCode.OVERSIZE), err.value
    for service, inst in (("controller", "ctrl0"), ("simulator", "sim0")):
        assert bus.call(keys.health(service, inst), HealthRequest(), HealthReply).instance == inst
    stack = Stack(bus)
    stack.reset("hardening", single_object_scene("mug", 5), 5)
    assert stack.gripper("hardening", 0.05).state.gripper_width == pytest.approx(0.05, abs=2e-3)


@pytest.mark.e2e
def test_a_world_deleted_over_the_bus_is_gone_with_its_state_stream(bus):
    stack = Stack(bus)
    stack.reset("doomed", single_object_scene("mug", 5), 5)
    states = []
    bus.subscribe(keys.sim_joint_state("sim0", "doomed"), RobotState, lambda _k, s: states.append(s))
    time.sleep(0.3)
    stack.step("doomed", StepRequest(ControlMode.POSITION, Q_HOME[None]))
    assert wait_until(lambda: len(states) == 1)
    assert stack.delete("doomed").world_id == "doomed"
    with pytest.raises(KpamError) as err:
        stack.step("doomed", StepRequest(ControlMode.POSITION, Q_HOME[None]))
    assert err.value.code is ErrorCode.UNKNOWN_WORLD
    detail = bus.call(keys.health("simulator", "sim0"), HealthRequest(), HealthReply).detail
    assert "doomed" not in detail["worlds"].split(",")
