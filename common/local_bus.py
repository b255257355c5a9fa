"""An in-process stand-in for ``Bus``: the same ``serve``/``call``/``put``/``subscribe`` calls,
dispatched by key expression to handlers in this process, with no encoding and no network.

Services declare their keys on either, so one core runs in-process (tests, benchmarks of the
bus's cost) and networked, through the same code.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import zenoh

from common.errors import ErrorCode, KpamError
from common.message import Message
from common.messages import ErrorReply

log = logging.getLogger(__name__)


class LocalBus:
    def __init__(self):
        self._queryables: list[tuple[zenoh.KeyExpr, Callable]] = []
        self._subscribers: list[tuple[zenoh.KeyExpr, type, Callable]] = []

    def __enter__(self) -> LocalBus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._queryables.clear()
        self._subscribers.clear()

    def serve(self, key: str, request_type: type, handler: Callable):
        self._queryables.append((zenoh.KeyExpr(key), handler))

    def call(self, key: str, request: Message, reply_type: type, timeout: float = 10.0):
        k = zenoh.KeyExpr(key)
        for pattern, handler in self._queryables:
            if pattern.intersects(k):
                try:
                    return handler(request, key)
                except Exception as exc:  # same contract as the networked bus (Ctrl-C still stops this process)
                    if not isinstance(exc, KpamError):
                        log.exception("handler for %s failed", key)
                    err = ErrorReply.of(exc)
                    raise KpamError(err.code, err.message) from exc
        raise KpamError(ErrorCode.TIMEOUT, f"nothing serves {key} in this process")

    def put(self, key: str, msg: Message) -> None:
        k = zenoh.KeyExpr(key)
        for pattern, _type, callback in self._subscribers:
            if pattern.intersects(k):
                callback(key, msg)

    def publisher(self, key: str, block: bool = False) -> _LocalPublisher:
        return _LocalPublisher(self, key)

    def subscribe(self, key: str, msg_type: type, callback: Callable):
        self._subscribers.append((zenoh.KeyExpr(key), msg_type, callback))

    def undeclare(self, entity) -> None:
        pass  # a local publisher holds nothing

    def announce(self, key: str):
        return None


class _LocalPublisher:
    def __init__(self, bus: LocalBus, key: str):
        self._bus, self._key = bus, key

    def put(self, msg: Message) -> None:
        self._bus.put(self._key, msg)

    def has_subscribers(self) -> bool:
        k = zenoh.KeyExpr(self._key)
        return any(pattern.intersects(k) for pattern, _t, _c in self._bus._subscribers)
