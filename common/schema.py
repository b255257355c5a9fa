"""Every message as JSON Schema, generated from the message classes, and the JSON view of a payload.

On the wire a message is a msgpack map; arrays are msgpack extension 1 holding
``[dtype.str, shape, raw little-endian C-order bytes]`` (``common/codec.py``). The JSON view (what
`kpam spy --json` prints and what ``docs/schema.json`` describes) writes an array as
``{"dtype", "shape", "data"}`` with ``data`` nested lists, non-finite floats as ``"nan"``, ``"inf"``
and ``"-inf"``, and bytes as ``{"base64": ...}``.

    python -m common.schema      # rewrite docs/schema.json and docs/messages.md
"""

from __future__ import annotations

import base64
import dataclasses
import enum
import inspect
import json
import math
import re
import typing
from pathlib import Path

import numpy as np

from common import messages  # noqa: F401  (registers every message class)
from common.codec import ALLOWED_DTYPES
from common.message import KEY_CHUNK_CHARS, MAX_TEXT, ArraySpec, Message, NumberSpec, TextSpec, _optional_inner

DOCS = Path(__file__).resolve().parent.parent / "docs"
SCHEMA_PATH, MESSAGES_DOC = DOCS / "schema.json", DOCS / "messages.md"
NON_FINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}
_FIELD_COMMENT = re.compile(r"^\s+(\w+):[^#]*#\s*(.+)$")


# ---------------------------------------------------------------- the JSON view


def to_json(value):
    """A decoded payload (``codec.unpack``'s plain data) as JSON-ready data."""
    if isinstance(value, np.ndarray):
        data = value.tolist()
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            data = _finite_or_names(data)
        return {"dtype": value.dtype.str, "shape": list(value.shape), "data": data}
    if isinstance(value, bytes):
        return {"base64": base64.b64encode(value).decode()}
    if isinstance(value, float) and not math.isfinite(value):
        return _finite_or_names(value)
    if isinstance(value, dict):
        return {k: to_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [to_json(v) for v in value]
    return value


def _finite_or_names(data):
    if isinstance(data, list):
        return [_finite_or_names(x) for x in data]
    if math.isnan(data):
        return "nan"
    return data if math.isfinite(data) else ("inf" if data > 0 else "-inf")


# ---------------------------------------------------------------- the schema


def _dtypes(kind: str) -> list[str]:
    kinds = "fiu" if kind == "f" else kind  # float fields also take integer arrays
    return sorted(d for d in ALLOWED_DTYPES if np.dtype(d).kind in kinds)


ARRAY_DATA = {  # nested lists of one element type, by the array spec's kind (and "F": floats that may be non-finite)
    kind: {"anyOf": [item, {"type": "array", "items": {"$ref": f"#/$defs/_data_{kind}"}}]}
    for kind, item in (("f", {"type": "number"}), ("F", {"anyOf": [{"type": "number"}, {"enum": list(NON_FINITE)}]}),
                       ("i", {"type": "integer"}), ("u", {"type": "integer", "minimum": 0}), ("b", {"type": "boolean"}))
}


def _array_schema(spec: ArraySpec) -> dict:
    data_kind = "F" if spec.kind == "f" and not spec.finite else spec.kind
    shape: dict = {"type": "array", "items": {"type": "integer", "minimum": 0}}
    if spec.shape is not None:
        shape.update(prefixItems=[{"type": "integer", "minimum": 0} if n is None else {"const": n} for n in spec.shape],
                     minItems=len(spec.shape), maxItems=len(spec.shape))
    out = {"type": "object", "required": ["dtype", "shape", "data"], "additionalProperties": False,
           "properties": {"dtype": {"enum": _dtypes(spec.kind)}, "shape": shape, "data": {"$ref": f"#/$defs/_data_{data_kind}"}},
           "x-max-elements": spec.max_elements, "x-msgpack": "extension 1: [dtype.str, shape, raw bytes]"}
    if spec.bounds is not None:
        out["x-bounds"] = {"lo": list(spec.bounds[0]), "hi": list(spec.bounds[1]), "axis": -1}
    return out


def _text_schema(spec: TextSpec) -> dict:
    out: dict = {"type": "string", "maxLength": spec.max_len}
    if spec.pattern is not None:
        chunk = f"[{KEY_CHUNK_CHARS}]{{1,{spec.max_len}}}"
        out["pattern"] = f"^({chunk})?$" if spec.allow_empty else f"^{chunk}$"
    return out


def _type_schema(tp, spec) -> dict:
    inner = _optional_inner(tp)
    if inner is not None:
        return {"anyOf": [_type_schema(inner, spec), {"type": "null"}]}
    origin = typing.get_origin(tp)
    if tp is np.ndarray:
        return _array_schema(spec)
    if origin is list:
        return {"type": "array", "items": _type_schema(typing.get_args(tp)[0], spec)}
    if origin is dict:
        return {"type": "object", "propertyNames": {"maxLength": MAX_TEXT},
                "additionalProperties": _type_schema(typing.get_args(tp)[1], spec)}
    if isinstance(tp, type) and issubclass(tp, Message):
        return {"$ref": f"#/$defs/{tp.__name__}"}
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return {"enum": [e.value for e in tp]}
    if tp is bool:
        return {"type": "boolean"}
    if tp in (int, float):
        out: dict = {"type": "integer" if tp is int else "number"}
        if isinstance(spec, NumberSpec):
            out.update({k: v for k, v in (("minimum", spec.lo), ("maximum", spec.hi)) if math.isfinite(v)})
        return out
    if tp is str:
        return _text_schema(spec or TextSpec())
    if tp is bytes:
        return {"type": "object", "required": ["base64"], "properties": {"base64": {"type": "string"}}}
    raise TypeError(f"no schema for {tp!r}")


def field_comments(cls: type[Message]) -> dict[str, str]:
    """The comment at the end of each field's line in the class body: units, frames and meaning. (The
    body is found by its ``class`` line, not by ``inspect.getsource``, whose ``ast.parse`` CPython 3.11
    can fail with "AST constructor recursion depth mismatch" when a finalizer runs during it.)"""
    lines = Path(inspect.getsourcefile(cls)).read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if re.match(rf"class {cls.__name__}\b", line))
    names, out = {f.name for f in dataclasses.fields(cls)}, {}
    for line in lines[start + 1:]:
        if line and not line[0].isspace():
            break  # the class body ended
        match = _FIELD_COMMENT.match(line)
        if match and match.group(1) in names:
            out[match.group(1)] = match.group(2).strip()
    return out


def message_schema(cls: type[Message]) -> dict:
    hints, comments = typing.get_type_hints(cls), field_comments(cls)
    props = {"_type": {"const": cls.__name__}, "_v": {"const": cls.VERSION, "type": "integer"}}
    required = ["_type", "_v"]
    for f in dataclasses.fields(cls):
        props[f.name] = _type_schema(hints[f.name], f.metadata.get("spec"))
        if f.name in comments:
            props[f.name]["description"] = comments[f.name]
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            required.append(f.name)
    doc = inspect.getdoc(cls) or ""
    out = {"type": "object", "properties": props, "required": required, "additionalProperties": False}
    if doc and not doc.startswith(f"{cls.__name__}("):  # not the dataclass's generated signature
        out["description"] = doc
    return out


def schema_document() -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": "kpam messages (JSON view; see common/schema.py)",
            "$defs": {**{name: message_schema(cls) for name, cls in sorted(Message.REGISTRY.items())},
                      **{f"_data_{kind}": d for kind, d in ARRAY_DATA.items()}}}


# ---------------------------------------------------------------- the human page


def _type_text(schema: dict) -> str:
    if "$ref" in schema:
        return schema["$ref"].split("/")[-1]
    if "anyOf" in schema and schema["anyOf"][-1] == {"type": "null"}:
        return f"{_type_text(schema['anyOf'][0])} or null"
    if "enum" in schema:
        return " \\| ".join(f"`{v}`" for v in schema["enum"])
    if schema.get("required") == ["dtype", "shape", "data"]:
        prefix = schema["properties"]["shape"].get("prefixItems")
        shape = "any" if prefix is None else "(" + ", ".join(str(p.get("const", "N")) for p in prefix) + ")"
        kind = {"f": "float", "F": "float", "i": "int", "u": "uint", "b": "bool"}[schema["properties"]["data"]["$ref"][-1]]
        return f"array {kind} {shape}"
    if schema.get("type") == "array":
        return f"list of {_type_text(schema['items'])}"
    if schema.get("type") == "object" and "additionalProperties" in schema:
        return f"map str → {_type_text(schema['additionalProperties'])}"
    return schema.get("type", "?")


def _limits_text(schema: dict) -> str:
    parts = []
    if "minimum" in schema or "maximum" in schema:
        parts.append(f"[{schema.get('minimum', '-∞')}, {schema.get('maximum', '∞')}]")
    if "pattern" in schema:
        parts.append("key chunk")
    if "maxLength" in schema and "pattern" not in schema:
        parts.append(f"≤ {schema['maxLength']:,} chars")
    if "x-bounds" in schema:
        parts.append("joint limits")
    if schema.get("properties", {}).get("data", {}).get("$ref", "").endswith("_F"):
        parts.append("NaN allowed")
    return ", ".join(parts)


def messages_markdown(doc: dict) -> str:
    lines = ["# Messages", "", "Generated by `python -m common.schema` from `common/messages.py` (do not edit; "
             "`tests/test_schema.py` checks it is current). The JSON Schema of the same is `docs/schema.json`.", "",
             "Every message is a msgpack map with `_type` (the class name) and `_v` (its schema version, an integer). "
             "Arrays are msgpack extension type 1 whose data is the msgpack array `[dtype, shape, raw]`: `dtype` a numpy "
             "dtype string (`<f8`, `<f4`, `<i4`, `<i8`, `|u1`, `<u2`, `<u4`, `|b1`, `<i2`), `shape` a list of integers, "
             "`raw` the little-endian C-order bytes. A key chunk is 1 to 64 of `A-Z a-z 0-9 _ -`. Units are SI "
             "([m], [rad], [s], [N], [N m]); transforms are 4×4, `X_AB` frame B in A.", ""]
    for name, schema in doc["$defs"].items():
        if name.startswith("_"):
            continue
        lines += [f"## {name}", ""]
        if "description" in schema:
            lines += [schema["description"].replace("\n", " "), ""]
        fields = [(k, v) for k, v in schema["properties"].items() if k not in ("_type", "_v")]
        if not fields:
            lines += ["No fields.", ""]
            continue
        lines += ["| field | type | limits | notes |", "| --- | --- | --- | --- |"]
        for k, v in fields:
            req = "" if k in schema["required"] else " (optional)"
            lines.append(f"| `{k}`{req} | {_type_text(v)} | {_limits_text(v)} | {v.get('description', '').replace('|', '/')} |")
        lines.append("")
    return "\n".join(lines)


def write_docs() -> None:
    doc = schema_document()
    SCHEMA_PATH.write_text(json.dumps(doc, indent=1) + "\n")
    MESSAGES_DOC.write_text(messages_markdown(doc))


if __name__ == "__main__":
    write_docs()
    print(f"wrote {SCHEMA_PATH} and {MESSAGES_DOC}")
