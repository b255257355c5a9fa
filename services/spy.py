"""`kpam spy KEYEXPR`: print the messages on a key expression, decoded (``--json``: one JSON object a line)."""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from common import codec
from common.bus import Bus, BusConfig
from common.errors import KpamError
from common.schema import to_json

ALIVE_PREFIX = "kpam/alive"


def summarise(value, indent: str = "  ") -> str:
    """A readable one-screen view: arrays as dtype/shape plus their first values."""
    if isinstance(value, np.ndarray):
        flat = value.ravel()
        head = np.array2string(flat[:6], precision=4, separator=", ")
        return f"{value.dtype}{list(value.shape)} {head}{' …' if flat.size > 6 else ''}"
    if isinstance(value, dict):
        return "\n".join(f"{indent}{k}: {summarise(v, indent + '  ').lstrip() if not isinstance(v, dict) else chr(10) + summarise(v, indent + '  ')}"
                         for k, v in value.items() if k != "_v")
    if isinstance(value, list) and value and isinstance(value[0], dict):
        return "\n".join(summarise(v, indent) for v in value)
    return repr(value)


def json_line(key: str, payload: bytes | None, kind: str = "") -> str:
    """``{"time", "key", "event"?, "message" | "error"}``: the message in the JSON view of docs/schema.json."""
    line: dict = {"time": round(time.time(), 6), "key": key}
    if kind:
        line["event"] = kind.strip()
    if payload:
        try:
            line["message"] = to_json(codec.unpack(payload))
        except KpamError as exc:
            line["error"] = str(exc)
    return json.dumps(line, allow_nan=False)


def run_spy(keyexpr: str, config: BusConfig, count: int | None = None, out=sys.stdout, as_json: bool = False) -> None:
    """Subscribe and print until Ctrl-C (or ``count`` messages). Liveliness keys list who is up."""
    seen = [0]

    def show(key: str, payload: bytes | None, kind: str = "") -> None:
        if as_json:
            print(json_line(key, payload, kind), file=out, flush=True)
        else:
            try:
                body = summarise(codec.unpack(payload)) if payload else ""
            except KpamError as exc:
                body = f"  (undecodable: {exc})"
            print(f"{time.strftime('%H:%M:%S')} {kind}{key}\n{body}", file=out, flush=True)
        seen[0] += 1

    with Bus(config) as bus:
        if keyexpr.startswith(ALIVE_PREFIX):
            bus.watch_alive(keyexpr, lambda key, up: show(key, None, "up " if up else "gone "))
        else:
            bus.subscribe_raw(keyexpr, show)
        try:
            while count is None or seen[0] < count:
                time.sleep(0.05)
        except KeyboardInterrupt:
            pass
