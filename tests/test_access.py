"""Only authorised peers: a stack under mutual TLS and the router's ACL (common/access.py), with real processes.

A peer without a certificate, or with one from another CA, cannot join; a peer with a certificate
of the wrong role cannot reset, step, servo, read truth or impersonate a service's queryable; the
authorised runner still runs an episode."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zenoh

from common import keys
from common.bus import Bus, BusConfig, free_loopback_endpoint, secure_config
from common.certs import make_certs
from common.errors import ErrorCode, KpamError
from common.messages import (
    ControllerMode, ControllerStatus, ControlMode, HealthReply, HealthRequest, IkReply, IkRequest, ResetReply, ResetRequest, ServoCommand, StatusRequest,
    StepReply, StepRequest, TruthRequest, WorldTruth,
)
from common.robot.model import Q_HOME
from common.scenes import single_object_scene
from services.episodes.client import Stack
from services.episodes.lift import run_lift_episode
from services.supervisor import Supervisor

pytestmark = pytest.mark.e2e
WORLD = "secure"


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    root = tmp_path_factory.mktemp("access")
    certs, other_ca = make_certs(root / "certs"), make_certs(root / "other")
    endpoint = free_loopback_endpoint().replace("tcp/", "tls/")
    sup = Supervisor(endpoint, root / "logs", certs)
    sup.start_stack()
    try:
        sup.wait_ready()
        with Bus(sup.client_config()) as runner:
            Stack(runner).reset(WORLD, single_object_scene("mug", 5), 5)
            yield endpoint, certs, other_ca, runner
    finally:
        sup.stop()


def as_role(endpoint, certs, role: str) -> Bus:
    return Bus(secure_config((endpoint,), certs, role, client_wait_s=2.0))


def refused(call) -> bool:
    """A denied query finds no queryable: it ends in ``timeout`` (nothing answers), never in a reply."""
    try:
        call()
    except KpamError as exc:
        return exc.code is ErrorCode.TIMEOUT
    return False


def test_a_peer_without_a_certificate_cannot_join(secure):
    endpoint = secure[0]
    with pytest.raises(zenoh.ZError):
        Bus(BusConfig(mode="client", connect=(endpoint,), listen=(), client_wait_s=2.0))
    config = zenoh.Config()  # trusts the CA but shows no certificate of its own
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(secure[1] / "ca.pem")}))
    config.insert_json5("connect/timeout_ms", json.dumps({"client": 2000}))
    with pytest.raises(zenoh.ZError):
        zenoh.open(config)


def test_a_certificate_from_another_ca_cannot_join(secure):
    endpoint, _certs, other_ca, _runner = secure
    with pytest.raises(zenoh.ZError):
        as_role(endpoint, other_ca, "runner")


@pytest.mark.parametrize("role", ["perception", "planner"])
def test_a_wrong_role_cannot_reset_step_servo_or_read_truth(secure, role):
    endpoint, certs, _other, runner = secure
    with as_role(endpoint, certs, role) as intruder:
        time.sleep(0.3)
        assert refused(lambda: intruder.call(keys.sim_reset("sim0"), ResetRequest("taken", single_object_scene("mug", 1), 1),
                                             ResetReply, timeout=1.0))
        assert refused(lambda: intruder.call(keys.sim_step("sim0", WORLD), StepRequest(ControlMode.POSITION, Q_HOME[None]),
                                             StepReply, timeout=1.0))
        assert refused(lambda: intruder.call(keys.truth("sim0", WORLD), TruthRequest(), WorldTruth, timeout=1.0))
        for _ in range(5):
            intruder.put(keys.ctrl_servo("ctrl0"), ServoCommand("sim0", WORLD, Q_HOME))
        time.sleep(0.3)
    assert runner.call(keys.ctrl_status("ctrl0"), StatusRequest(), ControllerStatus).mode is ControllerMode.IDLE
    assert "taken" not in runner.call(keys.health("simulator", "sim0"), HealthRequest(), HealthReply).detail["worlds"].split(",")


def test_a_runner_cannot_step_a_world_itself(secure):
    runner = secure[3]
    assert refused(lambda: runner.call(keys.sim_step("sim0", WORLD), StepRequest(ControlMode.POSITION, Q_HOME[None]),
                                       StepReply, timeout=1.0))


def test_no_one_can_impersonate_a_queryable(secure):
    endpoint, certs, _other, runner = secure
    fake_q = np.full(7, 0.123)
    X_WG = Stack(runner).reset("pose", single_object_scene("mug", 2), 2).state.X_WG  # reachable: the home pose
    with as_role(endpoint, certs, "runner") as impostor:
        impostor.serve(keys.planner_ik("planner0"), IkRequest, lambda _r, _k: IkReply(fake_q))
        time.sleep(0.5)
        replies = [runner.call(keys.planner_ik("planner0"), IkRequest(X_WG), IkReply) for _ in range(20)]
    assert not any(np.allclose(r.q, fake_q) for r in replies)


def test_the_authorised_stack_runs_an_episode(secure):
    result = run_lift_episode(Stack(secure[3]), seed=7, world_id="lift")
    assert result.success, result.reason
