"""Typed messages: dataclasses with a schema version, validated when built and when decoded.

A field is described by its annotation; arrays and bounded numbers add a spec in the
field's metadata (``array(...)``, ``number(...)``). Supported annotations: ``int``,
``float``, ``bool``, ``str``, ``bytes``, a ``str`` ``Enum``, ``np.ndarray`` (with an
``ArraySpec``), another ``Message``, ``list[T]``, ``dict[str, T]`` and ``T | None``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
import enum
import math
import re
import reprlib
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from common import codec
from common.errors import ErrorCode, KpamError

MAX_ARRAY_ELEMENTS = 16 * 1024 * 1024  # per array, beyond any image we render
MAX_TEXT = 256  # [characters] a str field (or map key) without its own ``text(...)`` limit
MAX_KEY_CHUNK = 64  # [characters] a name that becomes part of a Zenoh key
KEY_CHUNK_CHARS = "A-Za-z0-9_-"  # the characters of such a name (a regex class): no '/', '*', '$', '?', '#' or spaces
KEY_CHUNK = re.compile(f"[{KEY_CHUNK_CHARS}]+")
_SHORT = reprlib.Repr()  # values quoted in error messages: a 10 MB string or a deep list stays a line
_SHORT.maxstring, _SHORT.maxother, _SHORT.maxlist, _SHORT.maxlevel = 60, 60, 6, 2
_short = _SHORT.repr


@dataclass(frozen=True)
class ArraySpec:
    """Shape (``None`` for a free axis), dtype kind (``"f"``, ``"i"``, ``"u"``, ``"b"``) and finiteness."""

    shape: tuple[int | None, ...] | None
    kind: str = "f"
    finite: bool = True
    max_elements: int = MAX_ARRAY_ELEMENTS
    bounds: tuple[tuple[float, ...], tuple[float, ...]] | None = None  # per element of the last axis: (lo, hi)


@dataclass(frozen=True)
class TextSpec:
    """A str field's length limit, and a pattern it must match in full (``None``: any text)."""

    max_len: int = MAX_TEXT
    pattern: re.Pattern | None = None
    allow_empty: bool = True


@dataclass(frozen=True)
class NumberSpec:
    lo: float = -math.inf
    hi: float = math.inf


def array(shape, kind: str = "f", finite: bool = True, default=dataclasses.MISSING, bounds=None,
          max_elements: int = MAX_ARRAY_ELEMENTS, **kw):
    """A numpy-array field of the given shape, e.g. ``array((7,))`` or ``array((None, 3))``; ``bounds``
    = (lo, hi), each one value per element of the last axis (OUT_OF_LIMITS outside); more than
    ``max_elements`` is OVERSIZE."""
    if default is None:
        kw["default"] = None
    elif default is not dataclasses.MISSING:
        kw["default_factory"] = lambda: np.array(default)
    if bounds is not None:
        bounds = tuple(tuple(float(x) for x in b) for b in bounds)
    return field(metadata={"spec": ArraySpec(shape, kind, finite, max_elements, bounds)}, **kw)


def text(max_len: int, **kw):
    """A str field of at most ``max_len`` characters (free text: messages, task files)."""
    return field(metadata={"spec": TextSpec(max_len)}, **kw)


def key_chunk(**kw):
    """A str field that becomes part of a Zenoh key (a world id, an instance): 1 to MAX_KEY_CHUNK of
    ``[A-Za-z0-9_-]``; with ``default=""`` it may also be empty (none)."""
    return field(metadata={"spec": TextSpec(MAX_KEY_CHUNK, KEY_CHUNK, allow_empty=kw.get("default") == "")}, **kw)


def array_map(shape, kind: str = "f"):
    """A ``dict[str, np.ndarray]`` field whose values all have the given shape (e.g. keypoints)."""
    return field(default_factory=dict, metadata={"spec": ArraySpec(shape, kind)})


def number(lo: float = -math.inf, hi: float = math.inf, **kw):
    """A finite int or float field within [lo, hi]."""
    return field(metadata={"spec": NumberSpec(lo, hi)}, **kw)


class Message:
    """Base class of every message. Subclasses are dataclasses with a ``VERSION``."""

    VERSION: ClassVar[int] = 1
    REGISTRY: ClassVar[dict[str, type[Message]]] = {}

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        Message.REGISTRY[cls.__name__] = cls

    def __post_init__(self):
        for name, path, check, _ in _schema(type(self)):
            object.__setattr__(self, name, check(getattr(self, name), path))

    def to_wire(self) -> dict:
        out = {"_type": type(self).__name__, "_v": self.VERSION}
        for f in dataclasses.fields(self):
            out[f.name] = _to_plain(getattr(self, f.name))
        return out

    def encode(self) -> bytes:
        return codec.pack(self.to_wire())

    @classmethod
    def from_wire(cls, data: Any, path: str | None = None):
        path = path or cls.__name__
        if not isinstance(data, dict):
            raise KpamError(ErrorCode.MALFORMED, f"{path}: expected a map, got {type(data).__name__}")
        if data.get("_type") != cls.__name__:
            raise KpamError(ErrorCode.WRONG_TYPE, f"{path}: expected message {cls.__name__}, got {_short(data.get('_type'))}")
        version = data.get("_v")
        if type(version) is not int or version != cls.VERSION:  # not True, not 1.0
            raise KpamError(
                ErrorCode.WRONG_VERSION,
                f"{path}: schema version {_short(version)} (an integer), this side speaks {cls.VERSION}; run matching kpam versions",
            )
        required, allowed = _field_names(cls)
        unknown = data.keys() - allowed
        if unknown:
            raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: unknown fields {_short(sorted(map(str, unknown)))}")
        missing = [k for k in required if k not in data]
        if missing:
            raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: missing field {missing[0]!r}")
        kwargs = {name: from_plain(data[name], f"{path}.{name}") for name, _, _, from_plain in _schema(cls) if name in data}
        try:
            return cls(**kwargs)
        except TypeError as exc:
            raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: {exc}") from exc

    @classmethod
    def decode(cls, payload: bytes, max_bytes: int = codec.MAX_PAYLOAD_BYTES):
        return cls.from_wire(codec.unpack(payload, max_bytes))

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def __eq__(self, other):
        if type(other) is not type(self):
            return NotImplemented
        return all(_equal(getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self))


def _schema(cls) -> list[tuple[str, str, Callable, Callable]]:
    """Per field: name, error path, validator and wire decoder, compiled once per class."""
    schema = cls.__dict__.get("_schema_cache")
    if schema is None:
        hints = typing.get_type_hints(cls)
        schema = [(f.name, f"{cls.__name__}.{f.name}", _compile_check(hints[f.name], f.metadata.get("spec")),
                   _compile_from_plain(hints[f.name])) for f in dataclasses.fields(cls)]
        cls._schema_cache = schema
    return schema


def _field_names(cls) -> tuple[tuple[str, ...], frozenset[str]]:
    """Fields a message on the wire must carry (no default), and every key it may carry."""
    names = cls.__dict__.get("_names_cache")
    if names is None:
        fields = dataclasses.fields(cls)
        required = tuple(f.name for f in fields if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING)
        names = cls._names_cache = (required, frozenset(f.name for f in fields) | {"_type", "_v"})
    return names


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return a == b


def _to_plain(value):
    if isinstance(value, Message):
        return value.to_wire()
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, list):
        return [_to_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_plain(v) for k, v in value.items()}
    return value


def _optional_inner(tp):
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0]
    return None


def _compile_from_plain(tp) -> Callable:
    """Wire value -> Python value for annotation ``tp`` (nested messages and enums rebuilt)."""
    inner = _optional_inner(tp)
    if inner is not None:
        conv = _compile_from_plain(inner)
        return lambda v, path: None if v is None else conv(v, path)
    origin = typing.get_origin(tp)
    if isinstance(tp, type) and issubclass(tp, Message):
        return tp.from_wire
    if origin is list:
        conv = _compile_from_plain(typing.get_args(tp)[0])

        def from_list(v, path):
            if not isinstance(v, list):
                raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected a list, got {type(v).__name__}")
            return [conv(x, f"{path}[{i}]") for i, x in enumerate(v)]

        return from_list
    if origin is dict:
        conv = _compile_from_plain(typing.get_args(tp)[1])

        def from_dict(v, path):
            if not isinstance(v, dict):
                raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected a map, got {type(v).__name__}")
            return {k: conv(x, f"{path}[{_short(k)}]") for k, x in v.items()}

        return from_dict
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return lambda v, path: _enum(tp, v, path)
    return lambda v, path: v


def _enum(tp, value, path):
    try:
        return tp(value)
    except ValueError:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: {_short(value)} is not one of {[e.value for e in tp]}") from None


def _compile_check(tp, spec) -> Callable:
    """A validator ``(value, path) -> normalised value`` for annotation ``tp`` and field spec."""
    inner = _optional_inner(tp)
    if inner is not None:
        check = _compile_check(inner, spec)
        return lambda v, path: None if v is None else check(v, path)
    origin = typing.get_origin(tp)
    if tp is np.ndarray:
        if spec is None:
            raise TypeError("an ndarray field needs array(...) metadata")
        return lambda v, path: _check_array(v, spec, path)
    if origin is list:
        check = _compile_check(typing.get_args(tp)[0], spec)

        def check_list(v, path):
            if not isinstance(v, (list, tuple)):
                raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected a list, got {type(v).__name__}")
            return [check(x, f"{path}[{i}]") for i, x in enumerate(v)]

        return check_list
    if origin is dict:
        check = _compile_check(typing.get_args(tp)[1], spec)

        def check_dict(v, path):
            if not isinstance(v, dict):
                raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected a map, got {type(v).__name__}")
            for k in v:
                if not isinstance(k, str) or len(k) > MAX_TEXT:
                    raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: keys must be strings of at most {MAX_TEXT} characters, got {_short(k)}")
            return {k: check(x, f"{path}[{_short(k)}]") for k, x in v.items()}

        return check_dict
    if isinstance(tp, type) and issubclass(tp, Message):
        def check_message(v, path):
            if not isinstance(v, tp):
                raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected {tp.__name__}, got {type(v).__name__}")
            return v

        return check_message
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return lambda v, path: _enum(tp, v, path)
    if tp is bool:
        def check_bool(v, path):
            if not isinstance(v, (bool, np.bool_)):
                raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected bool, got {type(v).__name__}")
            return bool(v)

        return check_bool
    if tp in (int, float):
        return lambda v, path: _check_number(tp, v, spec, path)
    if tp is str:
        return lambda v, path: _check_text(v, spec or TextSpec(), path)
    if tp is bytes:
        def check_bytes(v, path):
            if not isinstance(v, bytes):
                raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected bytes, got {type(v).__name__}")
            return v

        return check_bytes
    raise TypeError(f"unsupported message field annotation {tp!r}")


def _check_text(value, spec: TextSpec, path):
    if not isinstance(value, str):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected str, got {type(value).__name__}")
    if len(value) > spec.max_len:
        raise KpamError(ErrorCode.OVERSIZE, f"{path}: {len(value)} characters exceed {spec.max_len}")
    if spec.pattern is not None and not (spec.pattern.fullmatch(value) or spec.allow_empty and not value):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: {_short(value)} is not a key chunk (1 to {MAX_KEY_CHUNK} of A-Z a-z 0-9 _ -)")
    return value


def _check_number(tp, value, spec, path):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected {tp.__name__}, got {type(value).__name__}")
    if tp is int:
        if isinstance(value, (float, np.floating)):
            if not float(value).is_integer():
                raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected an integer, got {_short(value)}")
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise KpamError(ErrorCode.NOT_FINITE, f"{path}: {value} is not finite")
    if spec is not None and not spec.lo <= value <= spec.hi:
        raise KpamError(ErrorCode.OUT_OF_LIMITS, f"{path}: {value} outside [{spec.lo}, {spec.hi}]")
    return value


def _check_array(value, spec: ArraySpec, path):
    if type(value) is np.ndarray and value.dtype.kind == spec.kind == "f" and spec.shape is not None and value.ndim == len(spec.shape) \
            and all(e is None or e == s for e, s in zip(spec.shape, value.shape)) and value.size <= spec.max_elements:
        if spec.finite and not np.isfinite(value).all():
            raise KpamError(ErrorCode.NOT_FINITE, f"{path}: contains NaN or inf")
        return _check_bounds(value, spec, path)  # the common case, checked without copies
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as exc:
        raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: not an array: {exc}") from exc
    if arr.dtype.kind == "O" or arr.dtype.kind != spec.kind and not (spec.kind == "f" and arr.dtype.kind in "iu"):
        raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected dtype kind {spec.kind!r}, got {arr.dtype}")
    if spec.kind == "f" and arr.dtype.kind in "iu":
        arr = arr.astype(np.float64)
    if arr.size > spec.max_elements:
        raise KpamError(ErrorCode.OVERSIZE, f"{path}: {arr.size} elements exceed {spec.max_elements}")
    if spec.shape is not None:
        ok = arr.ndim == len(spec.shape) and all(e is None or e == s for e, s in zip(spec.shape, arr.shape))
        if not ok:
            want = ", ".join("N" if e is None else str(e) for e in spec.shape)
            raise KpamError(ErrorCode.INVALID_FIELD, f"{path}: expected shape ({want}), got {arr.shape}")
    if spec.finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise KpamError(ErrorCode.NOT_FINITE, f"{path}: contains NaN or inf")
    return _check_bounds(arr, spec, path)


def _check_bounds(arr: np.ndarray, spec: ArraySpec, path):
    if spec.bounds is None:
        return arr
    lo, hi = (np.asarray(b) for b in spec.bounds)
    bad = np.argwhere((arr < lo) | (arr > hi))  # NaN (where allowed) is not out of bounds
    if len(bad):
        *index, j = bad[0]
        where = f"[{', '.join(map(str, (*index, j)))}]"
        raise KpamError(ErrorCode.OUT_OF_LIMITS, f"{path}{where} = {arr[tuple(bad[0])]:.4g} outside [{lo[j]:.4g}, {hi[j]:.4g}]")
    return arr
