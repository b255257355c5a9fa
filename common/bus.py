"""Bus helpers: session config, typed publish/subscribe/query over Zenoh, liveliness, clean shutdown.

Every payload is a ``Message`` encoded with msgpack. A queryable decodes and validates the
request, calls a plain handler (the service core) and replies with its message, or with
an ``ErrorReply`` through ``reply_err`` when the request or the handler fails. A caller
gets the reply message back, or a ``KpamError`` carrying the remote code.
"""

from __future__ import annotations

import json
import logging
import signal
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import zenoh

from common import access, keys
from common.errors import ErrorCode, KpamError
from common.message import Message
from common.messages import ErrorReply
from common.schema import to_json

log = logging.getLogger(__name__)

DEFAULT_ROUTER = "tcp/127.0.0.1:7447"  # `kpam router` listens here unless told otherwise
DEFAULT_SECURE_ROUTER = "tls/127.0.0.1:7447"  # and here with certificates (`kpam up` without --insecure)
ENCODING = zenoh.Encoding("application/msgpack")
DISCOVERY_GRACE = 3.0  # [s] after opening a session, during which "nobody answered" is retried
M = TypeVar("M", bound=Message)


@dataclass(frozen=True)
class BusConfig:
    """Where a process joins the bus.

    By default a peer on loopback: it listens on an ephemeral loopback port and connects to
    the router endpoint, which gossips peers to each other so traffic then flows peer to
    peer. For several hosts, point ``connect`` at a router there and listen on a routable
    address (or run in ``client`` mode).
    """

    mode: str = "peer"
    connect: tuple[str, ...] = (DEFAULT_ROUTER,)
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    multicast: bool = False
    tls_dir: str | None = None  # certificates (`kpam certs`): mutual TLS as ``subject``; a router also applies the ACL
    subject: str = "runner"  # whose certificate: a service's name, runner, risk-worker (common/access.py)
    client_wait_s: float = 30.0  # [s] a client retries its router this long before opening fails (it may start first)

    def zenoh_config(self) -> zenoh.Config:
        c = zenoh.Config()
        c.insert_json5("mode", json.dumps(self.mode))
        c.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        c.insert_json5("listen/endpoints", json.dumps(list(self.listen) if self.mode != "client" else []))
        c.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast))
        if self.mode == "client":
            c.insert_json5("connect/timeout_ms", json.dumps({"client": int(self.client_wait_s * 1000)}))
            c.insert_json5("connect/retry", json.dumps({"period_init_ms": 200, "period_max_ms": 2000, "period_increase_factor": 2}))
        if self.tls_dir is not None:
            c.insert_json5("transport/link/tls", json.dumps(access.tls_settings(self.tls_dir, self.subject)))
            if self.mode == "router":
                c.insert_json5("access_control", json.dumps(access.acl_config()))
        return c


def secure_config(connect: tuple[str, ...], tls_dir: str | Path, subject: str = "runner", client_wait_s: float = 30.0) -> BusConfig:
    """A client of the router at ``connect`` over mutual TLS: all its traffic crosses the router's ACL."""
    return BusConfig(mode="client", connect=connect, listen=(), tls_dir=str(tls_dir), subject=subject, client_wait_s=client_wait_s)


def free_loopback_endpoint() -> str:
    """A TCP endpoint on loopback whose port was free a moment ago (for private routers)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def router_config(listen: tuple[str, ...] = (DEFAULT_ROUTER,), tls_dir: str | Path | None = None) -> BusConfig:
    return BusConfig(mode="router", connect=(), listen=listen, tls_dir=None if tls_dir is None else str(tls_dir), subject="router")


class Bus:
    """An open Zenoh session with typed helpers. Use as a context manager: closing is what
    prevents the exit hang of a session with callback subscribers."""

    def __init__(self, config: BusConfig = BusConfig(), connect_timeout: float = 5.0):
        self.config = config
        self.session = zenoh.open(config.zenoh_config())
        self._declared: list = []
        self._servers: list[threading.Thread] = []
        self.failed: str | None = None  # why a serving thread stopped: the process should exit and be restarted
        self._opened = time.monotonic()
        self._alive_seen: set[str] = set()  # tokens up, as this session's liveliness subscriber saw them (zenoh
        # merges tokens of one key: a PUT for the first, a DELETE after the last, so a set and not a count)
        self._alive_lock = threading.Lock()
        if config.mode != "router":
            if config.connect:
                self._wait_connected(connect_timeout)
            self.watch_alive(keys.ALIVE_ALL, self._note_alive)

    def _wait_connected(self, timeout: float) -> None:
        """Until this session has a router or peer: earlier queries would find nobody."""
        deadline = time.monotonic() + timeout
        while not (list(self.session.info.routers_zid()) or list(self.session.info.peers_zid())):
            if time.monotonic() > deadline:
                log.warning("no router or peer at %s after %.0f s; continuing unconnected", ", ".join(self.config.connect), timeout)
                return
            time.sleep(0.01)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except (zenoh.ZError, RuntimeError):
                pass  # already undeclared by the session, or in use by a thread that the closing session ends
        self._declared.clear()
        if not self.session.is_closed():
            self.session.close()
        for thread in self._servers:
            thread.join(timeout=1.0)
        self._servers.clear()

    def _keep(self, entity):
        self._declared.append(entity)
        return entity

    def undeclare(self, entity) -> None:
        """Undeclare a publisher or subscriber of this bus before the session closes."""
        self._declared.remove(entity)
        entity.undeclare()

    # ---- publish / subscribe
    def put(self, key: str, msg: Message) -> None:
        """One-off publication (drops under congestion, like a state stream)."""
        self.session.put(key, msg.encode(), encoding=ENCODING)

    def publisher(self, key: str, block: bool = False) -> TypedPublisher:
        """``block=True`` never drops under congestion (results); the default drops (state streams)."""
        cc = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        return self._keep(TypedPublisher(self.session.declare_publisher(key, encoding=ENCODING, congestion_control=cc)))

    def subscribe(self, key: str, msg_type: type[M], callback: Callable[[str, M], None]):
        """Calls ``callback(key, message)``; messages that fail to decode are logged and skipped."""

        def on_sample(sample: zenoh.Sample):
            try:
                callback(str(sample.key_expr), msg_type.decode(sample.payload.to_bytes()))
            except KpamError as exc:
                log.warning("dropped a %s on %s: %s", msg_type.__name__, sample.key_expr, str(exc)[:300])
            except BaseException:  # nothing a publisher sends may escape into zenoh's callback thread
                log.exception("subscriber callback on %s failed", sample.key_expr)

        return self._keep(self.session.declare_subscriber(key, on_sample))

    def subscribe_raw(self, key: str, callback: Callable[[str, bytes], None]):
        """Calls ``callback(key, payload)`` with undecoded payloads (for tools such as `kpam spy`)."""
        return self._keep(self.session.declare_subscriber(key, lambda s: callback(str(s.key_expr), s.payload.to_bytes())))

    # ---- request / reply
    def serve(self, key: str, request_type: type[M], handler: Callable[[M, str], Message], json_if_empty: bool = False):
        """Answer queries on ``key`` with ``handler(request, key)``; errors become ``ErrorReply``.
        ``json_if_empty``: a query without a payload (a REST GET, `curl`) gets the reply to the default
        request as JSON (the view of docs/schema.json).

        Queries wait in a FIFO and are answered one at a time on a thread of this queryable's
        own, never on Zenoh's runtime threads: a handler may itself make blocking calls (the
        controller's lockstep steps) without stalling the session."""
        queryable = self.session.declare_queryable(key)  # its receiving thread holds it: the session's close ends it

        def answer(query: zenoh.Query):
            reply_key = str(query.key_expr)
            try:
                if query.payload is None and json_if_empty:
                    body = json.dumps(to_json(handler(request_type(), reply_key).to_wire()), allow_nan=False)
                    query.reply(reply_key, body, encoding=zenoh.Encoding.APPLICATION_JSON, express=True)
                    return
                if query.payload is None:
                    raise KpamError(ErrorCode.MALFORMED, f"{reply_key} expects a {request_type.__name__} payload")
                payload = handler(request_type.decode(query.payload.to_bytes()), reply_key).encode()
                query.reply(reply_key, payload, encoding=ENCODING, express=True)
            except BaseException as exc:  # whatever a handler (or a reply) raises, the next query is answered
                if not isinstance(exc, KpamError):
                    log.exception("handler for %s failed", reply_key)
                try:
                    query.reply_err(ErrorReply.of(exc).encode(), encoding=ENCODING)
                except BaseException:
                    log.exception("could not reply on %s", reply_key)
            finally:
                query.drop()

        def serve_forever():
            try:
                while True:
                    try:
                        query = queryable.recv()
                    except zenoh.ZError:  # undeclared: the session is closing (or someone undeclared it)
                        if not self.session.is_closed():
                            self.failed = f"serving {key} stopped: its queryable was undeclared"
                        return
                    answer(query)
            except BaseException as exc:  # the queue itself broke: this service cannot go on serving
                log.critical("serving %s stopped: %s: %s", key, type(exc).__name__, exc)
                self.failed = f"serving {key} stopped: {type(exc).__name__}: {exc}"

        thread = threading.Thread(target=serve_forever, name=f"serve {key}", daemon=True)
        thread.start()
        self._servers.append(thread)
        return queryable

    def check_serving(self) -> None:
        """INTERNAL unless every queryable's serving thread is answering (what health reports)."""
        if self.failed:
            raise KpamError(ErrorCode.INTERNAL, self.failed)

    def call(self, key: str, request: Message, reply_type: type[M], timeout: float = 10.0) -> M:
        """Send one request and return the typed reply, or raise ``KpamError`` (remote code or TIMEOUT)."""
        return self.call_raw(key, request.encode(), reply_type, timeout)

    def call_raw(self, key: str, payload: bytes, reply_type: type[M], timeout: float = 10.0) -> M:
        return self._first_reply(key, lambda: self.session.get(key, payload=payload, encoding=ENCODING, timeout=timeout, express=True), reply_type)

    def querier(self, key: str, reply_type: type[M], timeout: float = 10.0) -> TypedQuerier:
        """A declared querier for repeated requests to one key (lockstep streams)."""
        return TypedQuerier(self, self._keep(self.session.declare_querier(key, timeout=timeout)), key, reply_type)

    def _first_reply(self, key: str, get: Callable, reply_type: type[M]) -> M:
        """A query that finds no queryable returns at once; within DISCOVERY_GRACE of opening the
        session that is retried, since declarations from the other side may still be arriving."""
        while True:
            for reply in get():
                if reply.ok is not None:
                    return reply_type.decode(reply.ok.payload.to_bytes())
                payload = reply.err.payload.to_bytes()
                try:
                    err = ErrorReply.decode(payload)
                except KpamError:  # not ours: Zenoh itself answers a query that timed out with b"Timeout"
                    raise KpamError(ErrorCode.TIMEOUT, f"no reply on {key} in time ({payload[:60]!r}): is the service up and not stuck?") from None
                raise KpamError(err.code, err.message)
            if time.monotonic() - self._opened > DISCOVERY_GRACE:
                break
            time.sleep(0.02)
        raise KpamError(ErrorCode.TIMEOUT, f"no reply on {key}: is the service up? try `kpam spy 'kpam/alive/**'`")

    # ---- liveliness
    def announce(self, key: str):
        """Declare a liveliness token; it disappears when this session closes or the process dies."""
        return self._keep(self.session.liveliness().declare_token(key))

    def watch_alive(self, pattern: str, callback: Callable[[str, bool], None]):
        """Calls ``callback(key, up)`` for tokens present now and as they appear or vanish."""
        sub = self.session.liveliness().declare_subscriber(
            pattern, lambda s: callback(str(s.key_expr), s.kind == zenoh.SampleKind.PUT), history=True)
        return self._keep(sub)

    def _note_alive(self, key: str, up: bool) -> None:
        with self._alive_lock:
            if up:
                self._alive_seen.add(key)
            else:
                self._alive_seen.discard(key)

    def alive(self, pattern: str = keys.ALIVE_ALL, timeout: float = 1.0) -> list[str]:
        """Keys of the liveliness tokens up now: a liveliness query's answer joined with what
        this session's token subscriber has seen. Under CPU load a query alone sometimes comes
        back empty at once (zenoh 1.10.2, a session a few ms to s old); the subscriber's history
        still arrives."""
        queried = self._query_alive(pattern, timeout)
        wanted = zenoh.KeyExpr(pattern)
        with self._alive_lock:
            watched = {k for k in self._alive_seen if wanted.intersects(zenoh.KeyExpr(k))}
        return sorted(queried | watched)

    def _query_alive(self, pattern: str, timeout: float) -> set[str]:
        return {str(r.ok.key_expr) for r in self.session.liveliness().get(pattern, timeout=timeout) if r.ok}

    def wait_alive(self, wanted: list[str], timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            missing = set(wanted) - set(self.alive())
            if not missing:
                return
            if time.monotonic() > deadline:
                raise KpamError(ErrorCode.TIMEOUT, f"services not up after {timeout} s: {sorted(missing)}")
            time.sleep(0.05)


class TypedQuerier:
    def __init__(self, bus: Bus, querier: zenoh.Querier, key: str, reply_type: type[M]):
        self._bus, self._querier, self._key, self._reply_type = bus, querier, key, reply_type

    def call(self, request: Message):
        payload = request.encode()
        return self._bus._first_reply(self._key, lambda: self._querier.get(payload=payload, encoding=ENCODING), self._reply_type)

    def undeclare(self) -> None:
        self._querier.undeclare()


class TypedPublisher:
    def __init__(self, publisher: zenoh.Publisher):
        self._pub = publisher

    def put(self, msg: Message) -> None:
        self._pub.put(msg.encode())

    def has_subscribers(self) -> bool:
        return self._pub.matching_status.matching

    def undeclare(self) -> None:
        self._pub.undeclare()


class Shutdown:
    """Set by SIGINT/SIGTERM; a service's main thread waits on it and then closes its bus.

    The handler only sets a flag: calling ``threading.Event.set`` from a signal handler can
    deadlock against an ``Event.wait`` in progress on the same (main) thread."""

    POLL = 0.1  # [s]

    def __init__(self):
        self.requested = False

    def install(self) -> Shutdown:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        return self

    def _on_signal(self, *_) -> None:
        self.requested = True

    def wait(self, timeout: float | None = None) -> bool:
        """True once a stop was requested; False after ``timeout`` seconds without one."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self.requested:
            remaining = self.POLL if deadline is None else min(self.POLL, deadline - time.monotonic())
            if remaining <= 0:
                break
            time.sleep(remaining)
        return self.requested
