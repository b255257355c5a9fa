"""Where a risk worker's pipeline rollouts run (``kpam risk worker --services``, a campaign's ``services``):

- ``local`` (default): every service core in the worker's own process (``services.stacks.local_stack``);
- ``own``: the worker starts its own simulator, planner, controller and perception processes on its
  bus, named after it (``sim-<worker>``, …), and drives them over the bus: adding a host adds workers
  with their services;
- ``sim=NAME,planner=NAME,ctrl=NAME,perception=NAME``: instances already on the bus.

The same rollout gives the same result whichever it is (the scene seam).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from common import keys
from services.episodes.client import Stack

ROLES = {"sim": "simulator", "planner": "planner", "ctrl": "controller", "perception": "perception"}  # Stack's names
READY_TIMEOUT = 60.0  # [s] for the named services' liveliness tokens

_source: Callable[[], Stack] | None = None


def rollout_stack() -> Stack:
    """The stack a pipeline risk made now runs its rollouts on."""
    if _source is None:
        from services.stacks import local_stack  # the service cores: loaded only where risks are evaluated

        return local_stack()[0]
    return _source()


def parse_services(spec: str, worker: str) -> dict[str, str] | None:
    """The instance per Stack role of a ``--services`` value; None for ``local``. ValueError names what is wrong."""
    if spec == "local":
        return None
    if spec == "own":
        return {"sim": f"sim-{worker}", "planner": f"planner-{worker}", "ctrl": f"ctrl-{worker}", "perception": f"perception-{worker}"}
    names = dict(part.split("=", 1) for part in spec.split(",") if "=" in part)
    if set(names) != set(ROLES) or len(spec.split(",")) != len(ROLES):
        raise ValueError(f"--services {spec!r}: local, own, or {','.join(f'{r}=NAME' for r in ROLES)}")
    return {role: keys.as_chunk(name) for role, name in names.items()}


def start_own(names: dict[str, str], endpoint: str, tls_dir: Path | None, log_dir: Path):
    """The worker's own service processes on ``endpoint``, watched (restarted if one dies): their supervisor."""
    from services.supervisor import Supervisor

    supervisor = Supervisor(endpoint, log_dir, tls_dir)
    tls = [] if tls_dir is None else ["--tls", str(tls_dir)]
    for role, service in ROLES.items():
        supervisor.start(service, [service, "--connect", endpoint, "--instance", names[role], *tls])
    supervisor.watch()
    return supervisor


def use_services(bus, names: dict[str, str]) -> None:
    """From now on, pipeline risks run on these instances over ``bus``, once their liveliness tokens are up."""
    global _source
    wanted = {keys.alive(ROLES[role], name) for role, name in names.items()}
    deadline = time.monotonic() + READY_TIMEOUT
    while missing := wanted - set(bus.alive()):
        if time.monotonic() > deadline:
            raise TimeoutError(f"rollout services not up after {READY_TIMEOUT} s: {sorted(missing)}")
        time.sleep(0.1)
    _source = lambda: Stack(bus, **names)
