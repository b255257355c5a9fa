"""msgpack codec that carries numpy arrays exactly (dtype, shape and bytes).

Arrays travel as msgpack extension type 1 holding ``[dtype.str, shape, raw bytes]``.
Only the dtypes in ``ALLOWED_DTYPES`` cross the wire: object arrays never do.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np

from common.errors import ErrorCode, KpamError

NDARRAY_EXT = 1
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024  # [B] larger payloads are refused before decoding
MAX_STR_BYTES = 1024 * 1024  # [B] one msgpack string (message fields have tighter limits of their own)
MAX_CONTAINER_LEN = 1024 * 1024  # items in one msgpack list or map (arrays travel as extensions)
MAX_DEPTH = 32  # nesting of lists and maps, far beyond any message (the deepest is about 6)
ALLOWED_DTYPES = frozenset(
    np.dtype(t).str for t in ("<f4", "<f8", "<i4", "<i8", "|u1", "<u2", "<u4", "|b1", "<i2")
)


def _default(obj):
    if isinstance(obj, np.ndarray):
        arr = obj  # tobytes() is C-order whatever the layout, and keeps 0-d arrays 0-d
        if arr.dtype.byteorder == ">":
            arr = arr.astype(arr.dtype.newbyteorder("<"))
        if arr.dtype.str not in ALLOWED_DTYPES:
            raise KpamError(ErrorCode.INVALID_FIELD, f"dtype {arr.dtype} cannot be encoded")
        return msgpack.ExtType(
            NDARRAY_EXT, msgpack.packb([arr.dtype.str, list(arr.shape), arr.tobytes()])
        )
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code: int, data: bytes):
    if code != NDARRAY_EXT:
        raise KpamError(ErrorCode.MALFORMED, f"unknown msgpack extension type {code}")
    try:
        dtype_str, shape, raw = msgpack.unpackb(data)
        dtype = np.dtype(dtype_str)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise KpamError(ErrorCode.MALFORMED, f"bad ndarray extension: {exc}") from exc
    if dtype.str not in ALLOWED_DTYPES:
        raise KpamError(ErrorCode.MALFORMED, f"dtype {dtype_str!r} is not allowed on the wire")
    if not isinstance(shape, list) or not all(type(s) is int and s >= 0 for s in shape):
        raise KpamError(ErrorCode.MALFORMED, f"ndarray shape {shape!r} is not a list of non-negative integers")
    shape = tuple(shape)
    if math.prod(shape) * dtype.itemsize != len(raw):
        raise KpamError(ErrorCode.MALFORMED, f"ndarray of shape {shape} does not match {len(raw)} bytes")
    return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()


def pack(obj) -> bytes:
    """Encode plain data (dicts, lists, scalars, strings, numpy arrays) as msgpack bytes."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def unpack(payload: bytes, max_bytes: int = MAX_PAYLOAD_BYTES):
    """Decode msgpack bytes; a payload that is oversize or malformed raises a typed ``KpamError``."""
    if len(payload) > max_bytes:
        raise KpamError(ErrorCode.OVERSIZE, f"payload of {len(payload)} B exceeds the {max_bytes} B limit")
    try:
        data = msgpack.unpackb(payload, ext_hook=_ext_hook, raw=False, strict_map_key=True, max_str_len=MAX_STR_BYTES,
                               max_bin_len=max_bytes, max_ext_len=max_bytes, max_array_len=MAX_CONTAINER_LEN,
                               max_map_len=MAX_CONTAINER_LEN)
    except KpamError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        code = ErrorCode.OVERSIZE if "exceeds max_" in str(exc) else ErrorCode.MALFORMED  # msgpack's limits are ValueErrors
        raise KpamError(code, f"not valid msgpack: {str(exc)[:200]}") from exc
    _check_depth(data)
    return data


def _check_depth(data) -> None:
    """MALFORMED beyond MAX_DEPTH levels of lists and maps (iterative: no recursion to exhaust)."""
    level = [data]
    for _ in range(MAX_DEPTH + 1):
        level = [x for c in level if isinstance(c, (list, dict)) for x in (c.values() if isinstance(c, dict) else c)]
        if not level:
            return
    raise KpamError(ErrorCode.MALFORMED, f"nested deeper than {MAX_DEPTH} levels")
