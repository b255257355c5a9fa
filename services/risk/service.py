"""`kpam risk`: the risk service and its campaign commands.

    kpam risk                       the service: liveliness, health (its store's campaigns)
    kpam risk worker                a risk worker (any number, on any host)
    kpam risk run CONFIG.toml       run a campaign over the workers (or --spawn them, or --in-process)
    kpam risk resume ID             continue a stored campaign
    kpam risk report ID             JSON, Markdown and plots of a campaign
    kpam risk replay ID INDEX       rerun one stored evaluation (its video, where the scenario records one)
    kpam risk import DIR            put a campaign's report folder back into the store (then resume it)
    kpam risk list                  stored campaigns
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common import keys
from common.bus import Bus, Shutdown, free_loopback_endpoint
from common.errors import ErrorCode, KpamError
from common.messages import EvaluateRequest
from common.service_shell import add_bus_args, bus_config, run_service
from services.risk.campaign_config import ConfigError, load_config, parse_config
from services.risk.store import REPLAYED_DETAILS, Store, replay_differences

DEFAULT_STORE = Path("runs/risk.sqlite")


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    serve_flags = argv and argv[0].startswith("-") and argv[0] not in ("-h", "--help")
    args = parser.parse_args(["serve", *argv] if not argv or serve_flags else argv)
    try:
        sys.exit(args.func(args) or 0)
    except (ConfigError, KeyError) as exc:
        print(f"kpam risk: {exc.args[0] if isinstance(exc, KeyError) else exc}", file=sys.stderr)
        sys.exit(2)
    except KpamError as exc:
        print(f"kpam risk: {exc}", file=sys.stderr)
        sys.exit(1)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kpam risk", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("serve", help="the risk service (default when no command is given)")
    p.add_argument("--instance", default="risk0", help="instance name in the keys (default risk0)")
    _store_arg(p)
    add_bus_args(p)
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("worker", help="evaluate risks for campaigns, announced by liveliness")
    p.add_argument("--instance", default=keys.as_chunk(f"{socket.gethostname()}-{os.getpid()}"), help="worker name (default host-pid)")
    p.add_argument("--services", default="local", help="where pipeline rollouts run: local (the service cores in this process, "
                   "default), own (start this worker's own simulator, planner, controller and perception on its router), or "
                   "sim=NAME,planner=NAME,ctrl=NAME,perception=NAME (instances already on the bus)")
    add_bus_args(p)
    p.set_defaults(func=cmd_worker)

    for name, helptext in (("run", "run a campaign from a TOML config"), ("resume", "continue a stored campaign")):
        p = sub.add_parser(name, help=helptext)
        p.add_argument("target", metavar="CONFIG.toml" if name == "run" else "ID")
        _store_arg(p)
        mode = p.add_mutually_exclusive_group()
        mode.add_argument("--spawn", action="store_true", help="start a private router and the config's number of workers")
        mode.add_argument("--in-process", action="store_true", help="evaluate in this process, without the bus")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")
        p.add_argument("--instance", default="risk0", help="risk service instance in the progress key")
        add_bus_args(p)
        p.set_defaults(func=cmd_run)

    p = sub.add_parser("report", help="write JSON, Markdown and plots of a campaign")
    p.add_argument("target", metavar="ID")
    _store_arg(p)
    p.add_argument("--out", type=Path, help="output folder (default runs/risk-<ID>/)")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("replay", help="rerun one stored evaluation from its seed and input, in process: the same outcome, "
                                      "and a video where the scenario records one")
    p.add_argument("target", metavar="ID")
    p.add_argument("index", type=int, help="the evaluation's index in the campaign")
    _store_arg(p)
    p.add_argument("--video", type=Path, help="the video's path (default runs/replay-<ID>-<INDEX>.mp4)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("import", help="put a campaign's report folder (kpam risk report --out DIR) back into the store "
                                      "under its id, to resume it in another checkout or on another host")
    p.add_argument("target", metavar="DIR", type=Path)
    _store_arg(p)
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("list", help="stored campaigns")
    _store_arg(p)
    p.set_defaults(func=cmd_list)
    return parser


def _store_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--store", type=Path, default=DEFAULT_STORE, help=f"SQLite store (default {DEFAULT_STORE})")


def cmd_serve(args) -> int:
    store = Store(args.store)
    run_service("risk", args.instance, bus_config(args, "risk"), lambda _bus: lambda: {"campaigns": str(len(store.campaigns())), "store": str(args.store)})
    return 0


def cmd_worker(args) -> int:
    from services.risk import rollout_stack
    from services.risk.worker import WorkerCore, use_one_core

    use_one_core()
    core = WorkerCore(args.instance)
    try:
        names = rollout_stack.parse_services(args.services, args.instance)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    own = None
    if args.services == "own":
        if not args.connect:
            raise ConfigError("--services own: the worker's services join its router: give --connect")
        own = rollout_stack.start_own(names, args.connect[0], Path(args.tls) if args.tls else None,
                                      Path("runs") / f"risk-worker-{args.instance}-services")

    def declare(bus: Bus):
        if names is not None:
            rollout_stack.use_services(bus, names)
        bus.serve(keys.risk_worker_evaluate(args.instance), EvaluateRequest, lambda r, _k: core.evaluate(r))
        return lambda: {"scenarios loaded": ",".join(core.loaded()), "services": args.services}

    try:
        run_service("risk-worker", args.instance, bus_config(args, "risk-worker"), declare)
    finally:
        if own is not None:
            own.stop()
    return 0


def cmd_run(args) -> int:
    store = Store(args.store)
    if args.command == "run":
        config = load_config(Path(args.target))
        campaign_id = store.create_campaign(Path(args.target).read_text())
    else:
        campaign_id = args.target
        row = store.campaign(campaign_id)
        config = parse_config(row.config, f"campaign {campaign_id}")
    print(f"kpam risk: campaign {campaign_id} ({config.scenario}, {config.algorithm.value}, seed {config.seed}) in {args.store}", flush=True)
    mode = "in-process" if args.in_process else "spawn" if args.spawn else "bus"
    stop = Shutdown().install()  # Ctrl-C stops the campaign once the replies in hand are stored
    try:
        result = run_campaign(store, campaign_id, config, mode, lambda: bus_config(args, "risk"), args.instance,
                              show_progress=not args.no_progress, stop=lambda: stop.requested)
    except KeyboardInterrupt:
        n = len(store.evaluations(campaign_id)["idx"])
        print(f"\nkpam risk: interrupted; campaign {campaign_id} keeps its {n:,} stored evaluations: "
              f"`kpam risk resume {campaign_id}` continues it", file=sys.stderr)
        return 130
    return _print_result(campaign_id, result)


def run_campaign(store: Store, campaign_id: str, config, mode: str, bus_config_of=None, instance: str = "risk0",
                 show_progress: bool = True, stop: Callable[[], bool] = lambda: False) -> dict:
    """Run (or resume) a stored campaign: ``mode`` "in-process" (no bus), "spawn" (a private router and the
    config's workers) or "bus" (the workers already on the bus of ``bus_config_of()``). Its result; ``stop``: the
    campaign's (``Campaign``)."""
    from services.risk.campaign import Campaign
    from services.risk.pool import BusPool, LocalPool
    from services.risk.rollout_stack import READY_TIMEOUT

    if mode == "in-process":
        return Campaign(store, campaign_id, config, LocalPool(config.batch_size), show_progress=show_progress, stop=stop).run()
    supervisor = _spawn(config.workers, config.services) if mode == "spawn" else None
    try:
        with Bus(bus_config_of() if supervisor is None else supervisor.client_config("risk")) as bus:
            bus.announce(keys.alive("risk-campaign", campaign_id))
            pool = BusPool(bus, config.batch_size)
            pool.wait_for(config.workers, timeout=60.0 + (READY_TIMEOUT if config.services == "own" else 0.0))  # a worker
            # announces itself once its own services are up
            progress = bus.publisher(keys.risk_progress(instance, campaign_id), block=True)
            campaign = Campaign(store, campaign_id, config, pool, progress.put, show_progress=show_progress, stop=stop)
            try:
                result = campaign.run()
            finally:
                pool.close()
            if campaign.reused:
                print(f"kpam risk: reused {campaign.reused} stored evaluations; {pool.resent} batches re-sent after lost workers")
    finally:
        if supervisor is not None:
            supervisor.stop()
    return result


def _spawn(n_workers: int, services: str = "local"):
    """A private router and ``n_workers`` worker processes on loopback (each with ``--services``), logs under runs/."""
    import time

    from services.supervisor import Supervisor

    supervisor = Supervisor(free_loopback_endpoint(), Path("runs") / f"risk-workers-{time.strftime('%Y%m%d-%H%M%S')}")
    supervisor.start("router", ["router", "--listen", supervisor.endpoint])
    for i in range(n_workers):
        supervisor.start(f"worker{i}", ["risk", "worker", "--instance", f"w{i}", "--connect", supervisor.endpoint, "--services", services])
    supervisor.watch()  # a worker that dies is restarted; its batches are re-sent meanwhile
    return supervisor


def _print_result(campaign_id: str, result: dict) -> int:
    if "probability" in result:
        print(f"kpam risk: {result['status']}: estimate {result['probability']:.4g}, 95% CI [{result['ci_low']:.4g}, "
              f"{result['ci_high']:.4g}], {result['n_evaluations']:,} evaluations ({result['n_nan_evaluations']} NaN)")
    elif "visited" in result:
        print(f"kpam risk: {result['status']}: {len(set(result['failures']['ys']))} distinct failing y among "
              f"{len(result['visited'])} visited, {result['n_evaluations']:,} evaluations")
    else:
        print(f"kpam risk: {result['status']} after {result['n_evaluations']:,} evaluations")
    print(f"kpam risk: report with `kpam risk report {campaign_id}`")
    return 0 if result["status"] == "done" else 1


def cmd_report(args) -> int:
    from services.risk.report import write_report

    out = args.out or Path("runs") / f"risk-{args.target}"
    for path in write_report(Store(args.store), args.target, out):
        print(path)
    return 0


def cmd_replay(args) -> int:
    """Exit 0 when the rerun gives the stored risk (and, where stored, the simulated time), 1 otherwise."""
    from services.risk.scenarios import make_scenario

    store = Store(args.store)
    config = parse_config(store.campaign(args.target).config, f"campaign {args.target}")
    ev = store.evaluations(args.target)
    at = np.flatnonzero(ev["idx"] == args.index)
    if not len(at):
        raise KpamError(ErrorCode.INVALID_FIELD, f"campaign {args.target} has no stored evaluation {args.index}")
    i = int(at[0])
    x, y, seed, stored, detail = ev["x"][i], int(ev["y"][i]), int(ev["seed"][i]), float(ev["risk"][i]), ev["detail"][i] or {}
    risk = make_scenario(config.scenario).make_risk()
    video = args.video or Path("runs") / f"replay-{args.target}-{args.index}.mp4"
    if hasattr(risk, "replay"):
        value, again = risk.replay(x, y, seed, video)
        print(f"kpam risk: {'picture ' + again.pop('artifact') if 'artifact' in again else f'video {video}'}")
    else:
        value, again = float(risk(x[None], np.array([y]), np.array([seed], np.uint64))[0]), {}
    print(f"kpam risk: evaluation {args.index} of {args.target} ({config.scenario}): x {np.round(x, 4).tolist()}, y {y}, "
          f"seed {seed}\n  stored risk {stored:.6g}, replayed {value:.6g}")
    for key in REPLAYED_DETAILS:
        if key in detail and key in again:
            print(f"  stored {key} {detail[key]!r}, replayed {again[key]!r}")
    differs = replay_differences(value, again, stored, detail)
    print("kpam risk: replay " + (f"DIFFERS ({', '.join(differs)})" if differs else "matches"))
    return 1 if differs else 0


def cmd_import(args) -> int:
    from services.risk.report import import_report

    campaign_id, n = import_report(Store(args.store), args.target)
    print(f"kpam risk: campaign {campaign_id}: {n:,} evaluations in {args.store}; continue it with `kpam risk resume {campaign_id}`")
    return 0


def cmd_list(args) -> int:
    for row in Store(args.store).campaigns():
        estimate = (row.result or {}).get("probability")
        print(f"{row.id}  {row.state:<18} {'' if estimate is None else f'{estimate:.4g}'}")
    return 0
