"""Faults: a service killed with SIGKILL mid-trial is restarted by the supervisor, and the trial is run
again and counted as an infrastructure fault, never as a robot failure."""

from __future__ import annotations

import signal
import time

import psutil
import pytest

from common.bus import DISCOVERY_GRACE, free_loopback_endpoint
from common.scenes import draw_scene_sample
from services.episodes.pick_place import EpisodeOptions
from services.episodes.toolkit import FAILURES
from services.evaluate import run_trial
from services.stacks import served_stack

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def kill(service: str, endpoint: str) -> None:
    """SIGKILL this process's ``kpam <service>`` child on ``endpoint`` (other stacks may run beside it), and
    give zenoh a moment to see its link close. The victim is left for the supervisor to reap (a
    ``psutil`` wait would reap it first, and the supervisor would see exit status 0)."""
    victim = next(p for p in psutil.Process().children(recursive=True)
                  if p.cmdline()[3:4] == [service] and endpoint in p.cmdline())
    victim.send_signal(signal.SIGKILL)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        try:
            if victim.status() == psutil.STATUS_ZOMBIE:
                break
        except psutil.NoSuchProcess:  # already reaped by the supervisor
            break
        time.sleep(0.02)
    time.sleep(0.3)


class KillingStack:
    """The stack, except that its first ``method`` call kills ``service`` first: a fault at a known point."""

    def __init__(self, stack, method: str, service: str, endpoint: str):
        self._stack, self._method, self._service, self._endpoint, self.killed = stack, method, service, endpoint, False

    def __getattr__(self, name):
        attr = getattr(self._stack, name)
        if name != self._method or self.killed:
            return attr

        def call(*args, **kw):
            self.killed = True
            kill(self._service, self._endpoint)
            return attr(*args, **kw)

        return call


@pytest.mark.parametrize("method,service", [("execute", "simulator"), ("detect", "perception"), ("grasp", "planner")])
def test_a_service_killed_mid_trial_is_restarted_and_the_trial_run_again(tmp_path, method, service):
    endpoint = free_loopback_endpoint()
    with served_stack(endpoint, tmp_path) as stack:
        time.sleep(DISCOVERY_GRACE)  # within it, a call nobody answers is retried: the restarted service would answer it
        faulty = KillingStack(stack, method, service, endpoint)
        result = run_trial(faulty, "mug_on_shelf", draw_scene_sample("mug", "val", 5), 5, EpisodeOptions(world_id="fault"))
        stack.wait_healthy(10.0)  # the restarted service answers
    assert faulty.killed and len(result.infra_faults) == 1, result.infra_faults
    assert result.failure in ("", *FAILURES) and result.sim_time > 0  # a real outcome of the run after the fault
    assert result.success, result.reason  # this val trial succeeds when nothing breaks it
