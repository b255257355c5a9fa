"""Fuzz every queryable and subscribed key of a running stack with bad messages.

Starts a router and every service as processes (as `kpam up` does), then sends each key
``--cases`` payloads made from a valid message of its request type by one seeded mutation:
malformed or truncated msgpack, a non-map, wrong or boolean schema versions, a wrong type,
missing or unknown fields, NaN and inf, wrong types and shapes, oversized strings and arrays,
bad key chunks, out-of-limit values, deep nesting (and, as a control, the valid message).

A reply passes when it is the key's reply type or a typed ``ErrorReply`` other than
``internal``; a timeout, an ``internal`` or an undecodable reply is a finding. Every service must
stay up and answer health, and its memory is sampled before and after.

    python -m bench.fuzz --cases 10000        # the long run (results in bench/results/fuzz.md)
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import psutil
from tqdm import tqdm

from bench.report import write
from common import codec, keys, messages as m
from common.bus import ENCODING, Bus, BusConfig, free_loopback_endpoint
from common.errors import ErrorCode, KpamError
from common.message import Message
from common.message_examples import EXAMPLES
from common.scenes import single_object_scene
from services.episodes.client import Stack
from services.supervisor import INSTANCES, Supervisor

WORLD = "fuzz"
SIM, PLANNER, CTRL, PERCEPTION = (INSTANCES[s] for s in ("simulator", "planner", "controller", "perception"))
WORKER = "w0"  # the risk worker this run starts beside the stack
SERVICE_INSTANCES = {**INSTANCES, "risk-worker": WORKER}
REPLY_TIMEOUT = 30.0  # [s] a valid request may do real work (a reset, a detection, a move)
HEALTH_EVERY = 250  # cases between health checks of the key's service
DEEP = 40  # nesting levels of the deep-nesting mutation (the decoder allows 32)


@dataclass(frozen=True)
class Target:
    """One key under fuzz: what its service expects and answers (``reply`` None: a subscription)."""

    service: str
    key: str
    request: type[Message]
    reply: type[Message] | None


TARGETS = [
    *(Target(s, keys.health(s, i), m.HealthRequest, m.HealthReply) for s, i in SERVICE_INSTANCES.items()),
    Target("simulator", keys.sim_reset(SIM), m.ResetRequest, m.ResetReply),
    Target("simulator", keys.sim_step(SIM, WORLD), m.StepRequest, m.StepReply),
    Target("simulator", keys.sim_render(SIM, WORLD), m.RenderRequest, m.RenderReply),
    Target("simulator", keys.sim_record(SIM, WORLD), m.RecordRequest, m.RecordReply),
    Target("simulator", keys.truth(SIM, WORLD), m.TruthRequest, m.WorldTruth),
    Target("simulator", keys.truth_segmentation(SIM, WORLD), m.SegmentationRequest, m.SegmentationReply),
    Target("planner", keys.planner_ik(PLANNER), m.IkRequest, m.IkReply),
    Target("planner", keys.planner_plan(PLANNER), m.PlanRequest, m.PlanReply),
    Target("planner", keys.planner_kpam(PLANNER), m.KpamRequest, m.KpamReply),
    Target("planner", keys.planner_grasp(PLANNER), m.GraspRequest, m.GraspReply),
    Target("controller", keys.ctrl_status(CTRL), m.StatusRequest, m.ControllerStatus),
    Target("controller", keys.ctrl_gripper(CTRL), m.GripperRequest, m.GripperReply),
    Target("controller", keys.ctrl_execute(CTRL), m.ExecuteRequest, m.ExecuteReply),
    Target("controller", keys.ctrl_hold(CTRL), m.HoldRequest, m.HoldReply),
    Target("controller", keys.ctrl_servo(CTRL), m.ServoCommand, None),
    Target("perception", keys.perception_detect(PERCEPTION), m.DetectRequest, m.DetectReply),
    Target("perception", keys.perception_fuse(PERCEPTION), m.FuseRequest, m.FuseReply),
    Target("perception", keys.perception_fit_template(PERCEPTION), m.FitTemplateRequest, m.FitTemplateReply),
    Target("risk-worker", keys.risk_worker_evaluate(WORKER), m.EvaluateRequest, m.EvaluateReply),
    Target("simulator", keys.sim_delete(SIM, WORLD), m.DeleteWorldRequest, m.DeleteWorldReply),  # last: it may delete the world
]


def seed_message(request: type[Message], live: dict[str, np.ndarray]) -> dict:
    """A valid ``request`` on the wire, aimed at this stack's world: the example of its type with the
    sim and world of this run and, where it has them, a reachable gripper pose and the world's keypoints."""
    msg = EXAMPLES[request]
    names = {f.name for f in dataclasses.fields(msg)}
    for name, value in live.items():
        if name in names:
            try:
                msg = msg.replace(**{name: value})
            except KpamError:
                pass  # a field of the same name and another shape (a fusion's per-view keypoints)
    return msg.to_wire()


def live_fields(stack: Stack) -> dict:
    """Field values that make the examples requests the stack can carry out."""
    reset = stack.reset(WORLD, single_object_scene("mug", 3), 3)
    mug = next(iter(stack.truth(WORLD).objects.values()))
    return {"sim": SIM, "world_id": WORLD, "X_WG": reset.state.X_WG, "X_WG_goal": reset.state.X_WG, "q_seed": reset.state.q,
            "q_start": reset.state.q, "keypoints_W": mug.keypoints_W, "fixture_frames": reset.fixture_frames,
            "expect_q_cmd": None}


# ---------------------------------------------------------------- mutations

NAN, INF = float("nan"), float("inf")
SMALL_BAD = [None, True, False, 0, -1, 7, 2**63 - 1, -(2**63), 1e308, -1e308, NAN, INF, -INF, 0.5, "", "$x", "a/b", "*", "**",
             "x" * 300, "\u2603\x00", b"\x00" * 64, [], [1.0] * 7, [[1.0]], {}, {"a": 1.0}, {"": None}]
BIG_BAD = [lambda: "x" * 70_000, lambda: b"\x00" * 5_000_000, lambda: np.zeros(4097 * 4097, np.uint8)]  # rare: they are slow to send


def _bad_array(rng: np.random.Generator, value: np.ndarray):
    """A corrupted version of a valid array: NaN or inf inside, far out of range, wrong shape or dtype."""
    kind = rng.integers(6)
    if kind == 0 and value.size and value.dtype.kind == "f":
        out = value.copy()
        out.flat[rng.integers(value.size)] = rng.choice([NAN, INF, -INF])
        return out
    if kind == 1:
        return (value * 1e3 + 100).astype(value.dtype) if value.dtype.kind in "fi" else value
    if kind == 2:
        return value.reshape(-1)[:-1] if value.size else np.zeros(3)
    if kind == 3:
        return value.astype(rng.choice([np.int64, np.float32, np.bool_, np.uint8]))
    if kind == 4:
        return np.zeros((0,) + value.shape[1:], value.dtype)
    return np.repeat(value[None], 2, axis=0)


def _bad_value(rng: np.random.Generator, value):
    if rng.random() < 0.002:
        return BIG_BAD[rng.integers(len(BIG_BAD))]()
    if isinstance(value, np.ndarray) and rng.random() < 0.6:
        return _bad_array(rng, value)
    if isinstance(value, (int, float)) and not isinstance(value, bool) and rng.random() < 0.5:
        return value * rng.choice([-1.0, 1e6, -1e6]) + rng.choice([0.0, 1e-9, 1.0])
    if rng.random() < 0.1:
        nested = 0.0
        for _ in range(DEEP):
            nested = [nested]
        return nested
    return SMALL_BAD[rng.integers(len(SMALL_BAD))]


def _pick_field(rng: np.random.Generator, wire: dict) -> tuple[dict, str] | None:
    """A random (container, field) of the message, descending into nested messages and maps."""
    container = wire
    while True:
        names = [k for k in container if k not in ("_type", "_v")]
        if not names:
            return None
        name = names[rng.integers(len(names))]
        inner = container[name]
        if isinstance(inner, list) and inner and isinstance(inner[0], dict) and rng.random() < 0.6:
            inner = inner[rng.integers(len(inner))]
        if isinstance(inner, dict) and inner and rng.random() < 0.6:
            container = inner
            continue
        return container, name


def mutate(rng: np.random.Generator, wire: dict) -> tuple[str, bytes]:
    """One mutation of a valid message on the wire: its kind and the payload."""
    wire = dict(wire)  # fields are replaced, never changed in place
    kind = ["garbage", "truncated", "not_a_map", "type", "version", "missing", "unknown", "field", "field", "field",
            "field", "valid"][rng.integers(12)]
    if kind == "garbage":
        return kind, rng.bytes(int(rng.integers(0, 200)))
    payload = codec.pack(wire)
    if kind == "truncated":
        return kind, payload[: int(rng.integers(0, len(payload)))]
    if kind == "not_a_map":
        return kind, codec.pack(_bad_value(rng, None))
    if kind == "type":
        wire["_type"] = rng.choice([None, 5, "", "ErrorReply", *sorted(Message.REGISTRY)])
    elif kind == "version":
        wire["_v"] = [True, 1.0, 0, 2, "1", None, -1, 2**40, [1]][rng.integers(9)]
    elif kind == "missing":
        del wire[list(wire)[rng.integers(len(wire))]]
    elif kind == "unknown":
        wire[rng.choice(["extra", "", "_x", "x" * 300])] = _bad_value(rng, None)
    elif kind == "field":
        wire = _deep_copy_dicts(wire)
        picked = _pick_field(rng, wire)
        if picked is None:
            kind = "valid"
        else:
            container, name = picked
            container[name] = _bad_value(rng, container[name])
    return kind, _pack(wire)


def _deep_copy_dicts(wire):
    """Copies of the maps and lists (arrays are shared: mutations build new ones)."""
    if isinstance(wire, dict):
        return {k: _deep_copy_dicts(v) for k, v in wire.items()}
    if isinstance(wire, list):
        return [_deep_copy_dicts(v) for v in wire]
    return wire


def _pack(obj) -> bytes:
    """msgpack of anything a mutation made (values msgpack cannot hold become garbage bytes)."""
    try:
        return codec.pack(obj)
    except (TypeError, ValueError, OverflowError, KpamError, msgpack.PackException):
        return b"\xc1" + repr(obj)[:100].encode()


# ---------------------------------------------------------------- the run


@dataclass
class KeyReport:
    target: Target
    cases: int = 0
    outcomes: Counter = field(default_factory=Counter)  # "answer", an error code, or a finding
    kinds: Counter = field(default_factory=Counter)
    findings: list[str] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def n_findings(self) -> int:
        return len(self.findings)


FINDINGS = ("internal", "timeout", "bad_reply", "unhealthy")


def query_outcome(bus: Bus, target: Target, payload: bytes) -> str:
    """``answer`` (the reply type), an error code, or a finding: ``internal``, ``timeout``, ``bad_reply``."""
    replies = list(bus.session.get(target.key, payload=payload, encoding=ENCODING, timeout=REPLY_TIMEOUT))
    if not replies:
        return "timeout"
    reply = replies[0]
    try:
        if reply.ok is not None:
            target.reply.decode(reply.ok.payload.to_bytes())
            return "answer"
        err = m.ErrorReply.decode(reply.err.payload.to_bytes())
    except KpamError:
        return "timeout" if reply.err is not None and reply.err.payload.to_bytes().startswith(b"Timeout") else "bad_reply"
    return "internal" if err.code is ErrorCode.INTERNAL else err.code.value


def healthy(bus: Bus, service: str) -> bool:
    try:
        bus.call(keys.health(service, SERVICE_INSTANCES[service]), m.HealthRequest(), m.HealthReply, timeout=10.0)
        return True
    except KpamError:
        return False


def fuzz_target(bus: Bus, target: Target, cases: int, seed: int, progress: Callable[[], None]) -> KeyReport:
    """``cases`` mutations of the target's seed message, the service's health checked every HEALTH_EVERY."""
    rng = np.random.default_rng([seed, TARGETS.index(target)])
    report, t0 = KeyReport(target), time.monotonic()
    wire = seed_message(target.request, live_fields(Stack(bus)))  # (re)builds the world the per-world keys address
    for i in range(cases):
        kind, payload = mutate(rng, wire)
        if target.reply is None:
            bus.session.put(target.key, payload, encoding=ENCODING)
            outcome = "published"
        else:
            outcome = query_outcome(bus, target, payload)
        if (i + 1) % HEALTH_EVERY == 0 or i == cases - 1:
            if not healthy(bus, target.service):
                outcome = "unhealthy"
        report.cases += 1
        report.kinds[kind] += 1
        report.outcomes[outcome] += 1
        if outcome in FINDINGS:
            report.findings.append(f"case {i} ({kind}): {outcome}; payload {payload[:120]!r}")
        progress()
    report.wall_s = time.monotonic() - t0
    return report


def rss_mb(sup: Supervisor) -> dict[str, float]:
    return {name: psutil.Process(p.pid).memory_info().rss / 2**20 for name, p in sup.procs.items() if p.poll() is None}


def run_fuzz(endpoint: str, sup: Supervisor, cases: int, seed: int, targets: list[Target] = TARGETS,
             show_progress: bool = True, passes: int = 2) -> dict:
    """Fuzz ``targets`` on a stack started by ``sup`` in ``passes`` passes of ``cases / passes`` per key
    (seeds ``seed``, ``seed + 1``…); the processes' memory after each pass (flat: later passes add
    little), per-key reports, and who died."""
    with Bus(BusConfig(connect=(endpoint,))) as bus:
        bar = tqdm(total=cases * len(targets), desc="fuzz", unit="case", disable=not show_progress)
        runs, rss = [], []
        for p in range(passes):
            n = cases // passes + (1 if p < cases % passes else 0)
            runs.append([fuzz_target(bus, t, n, seed + p, bar.update) for t in targets])
            rss.append(rss_mb(sup))
        bar.close()
        healthy_after = {s: healthy(bus, s) for s in SERVICE_INSTANCES}
    reports = [merge(per_pass) for per_pass in zip(*runs)]
    dead = [name for name, p in sup.procs.items() if p.poll() is not None]
    return {"reports": reports, "rss": rss, "healthy_after": healthy_after, "dead": dead}


def merge(reports: tuple[KeyReport, ...]) -> KeyReport:
    out = KeyReport(reports[0].target)
    for r in reports:
        out.cases += r.cases
        out.outcomes += r.outcomes
        out.kinds += r.kinds
        out.findings += r.findings
        out.wall_s += r.wall_s
    return out


def markdown(result: dict, cases: int, seed: int) -> str:
    rows = ["| key | request | cases | answers | typed errors (top codes) | findings | wall [s] |", "|---|---|---|---|---|---|---|"]
    for r in result["reports"]:
        errors = {k: v for k, v in r.outcomes.items() if k not in ("answer", "published", *FINDINGS)}
        top = ", ".join(f"{k} {v}" for k, v in Counter(errors).most_common(4))
        answers = r.outcomes["answer"] if r.target.reply else f"{r.outcomes['published']} published"
        rows.append(f"| `{r.target.key}` | {r.target.request.__name__} | {r.cases:,} | {answers} | {top} | {r.n_findings} | {r.wall_s:.0f} |")
    mem = ["| process | " + " | ".join(f"RSS after pass {p + 1} [MB]" for p in range(len(result["rss"]))) + " |",
           "|---|" + "---|" * len(result["rss"])]
    mem += [f"| {n} | " + " | ".join(f"{r.get(n, float('nan')):.0f}" for r in result["rss"]) + " |" for n in result["rss"][0]]
    findings = [f for r in result["reports"] for f in r.findings[:5]]
    total = sum(r.cases for r in result["reports"])
    return "\n".join([
        f"{total:,} cases ({cases:,} per key, seed {seed}); findings: {sum(r.n_findings for r in result['reports'])}; "
        f"dead processes: {result['dead'] or 'none'}; healthy after: {all(result['healthy_after'].values())}.", "",
        *rows, "", *mem, "", *(["Findings (first 5 per key):", "", *(f"- {f}" for f in findings)] if findings else []), ""])


def start_fuzz_stack(sup: Supervisor) -> None:
    """The stack as `kpam up --insecure` runs it, and a risk worker."""
    sup.start_stack()
    sup.start("risk-worker", ["risk", "worker", "--instance", WORKER, "--connect", sup.endpoint])
    sup.wait_ready()
    with Bus(sup.client_config()) as bus:
        bus.wait_alive([keys.risk_worker_alive(WORKER)])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.fuzz", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", type=int, default=10_000, help="cases per key (default 10,000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the mutations (default 0)")
    parser.add_argument("--only", metavar="TEXT", help="fuzz only the keys containing TEXT")
    parser.add_argument("--passes", type=int, default=2, help="passes over the keys, memory sampled after each (default 2)")
    args = parser.parse_args(argv)
    targets = [t for t in TARGETS if args.only is None or args.only in t.key]
    endpoint = free_loopback_endpoint()
    sup = Supervisor(endpoint, Path(tempfile.mkdtemp(prefix="kpam-fuzz-")))
    try:
        start_fuzz_stack(sup)
        result = run_fuzz(endpoint, sup, args.cases, args.seed, targets, passes=args.passes)
    finally:
        sup.stop()
    write("fuzz", "Fuzzing every key of the stack", markdown(result, args.cases, args.seed))
    return 0 if not result["dead"] and all(r.n_findings == 0 for r in result["reports"]) else 1


if __name__ == "__main__":
    raise SystemExit(main())
