"""JSON Schemas of the messages, generated from the protocol's own schema (``schema.py``).

One schema per kind (``kind_schema``), named ``cfot.<PayloadClass>`` (``cfot.PlantState``),
describing the wire map of that kind: the header fields and the payload map, with
every field's type, range, enumeration and, for arrays, the ``dtype``, the rank and
the fixed sizes. It is the schema a recording names for each message (MCAP schema
encoding ``jsonschema``). A message is msgpack, not JSON: it is checked against its
schema as :func:`json_view` shows it, the msgpack decoded with its binary values as
base64 strings (``contentEncoding: base64``, as tools that read JSON take bytes).

What JSON Schema cannot say is left to the decoder (``codec.decode``): that an array's
``data`` holds exactly ``prod(shape) * 8`` bytes of finite floats, that symbolic
dimensions agree between fields, and the checks against the key.
"""

from __future__ import annotations

import base64
import json
from typing import Any

from cfot.protocol.messages import Header, Kind, all_kinds, kind_info
from cfot.protocol.schema import (
    DIMENSIONS,
    MAX_ARRAY_ELEMENTS,
    MAX_INT,
    Array,
    Bool,
    Exactly,
    Float,
    Int,
    IntChoice,
    Spec,
    Str,
    wire_fields,
)

DIALECT = "https://json-schema.org/draft/2020-12/schema"
PREFIX = "cfot."  # a kind's schema is named PREFIX + its payload class's name


def schema_name(kind: Kind) -> str:
    """``cfot.<PayloadClass>``: the name of ``kind``'s schema (``cfot.AsvPrediction``)."""
    return PREFIX + kind_info(kind).payload_type.__name__


def _dimension(axis: int | str) -> dict[str, Any]:
    if isinstance(axis, int):
        return {"const": axis}
    name, _, offset = axis.partition("+")
    dim = DIMENSIONS[name]
    extra = int(offset or 0)
    return {"type": "integer", "minimum": dim.minimum + extra, "maximum": dim.maximum + extra}


def field_schema(spec: Spec, doc: str = "", unit: str = "") -> dict[str, Any]:
    """The JSON Schema of one field of the protocol's schema."""
    text = doc + (f" [{unit}]" if unit else "")
    out: dict[str, Any]
    if isinstance(spec, Exactly):
        out = {"type": "integer", "const": spec.value}
    elif isinstance(spec, IntChoice):
        out = {"type": "integer", "enum": sorted(int(c) for c in spec.choices)}
    elif isinstance(spec, Int):
        out = {"type": "integer", "minimum": spec.minimum, "maximum": min(spec.maximum, MAX_INT)}
    elif isinstance(spec, Float):
        out = {"type": "number"} | ({} if spec.minimum is None else {"minimum": spec.minimum})
    elif isinstance(spec, Bool):
        out = {"type": "boolean"}
    elif isinstance(spec, Str):
        out = {"type": "string", "maxLength": spec.max_length}
        if spec.choices is not None:
            out["enum"] = [c.value for c in spec.choices]
    elif isinstance(spec, Array):
        out = {
            "type": "object",
            "properties": {
                "dtype": {"enum": list(spec.dtypes)},
                "shape": {
                    "type": "array",
                    "prefixItems": [_dimension(axis) for axis in spec.shape],
                    "minItems": len(spec.shape),
                    "maxItems": len(spec.shape),
                },
                "data": {"type": "string", "contentEncoding": "base64", "maxLength": 4 * ((8 * MAX_ARRAY_ELEMENTS + 2) // 3)},
            },
            "required": ["dtype", "shape", "data"],
            "additionalProperties": False,
            "x-cfot-shape": list(spec.shape),
        }
    else:  # a new Spec subclass must say how it is written in JSON Schema
        raise TypeError(f"no JSON Schema for a {type(spec).__name__} field")
    if text:
        out["description"] = text
    return out


def _object(cls: type) -> dict[str, Any]:
    fields = wire_fields(cls)
    return {
        "type": "object",
        "properties": {name: field_schema(doc.spec, doc.doc, doc.unit) for name, doc in fields},
        "required": [name for name, _ in fields],
        "additionalProperties": False,
    }


def kind_schema(kind: Kind) -> dict[str, Any]:
    """The JSON Schema of a message of ``kind`` on the wire (as :func:`json_view` shows it)."""
    info = kind_info(kind)
    out = _object(Header)
    out["properties"]["kind"] = {"type": "integer", "const": int(kind), "description": f"{kind.name}"}
    out["properties"]["payload"] = _object(info.payload_type)
    out["required"] = out["required"] + ["payload"]
    return {
        "$schema": DIALECT,
        "title": schema_name(kind),
        "description": (info.payload_type.__doc__ or "").strip() + f" Published by {', '.join(info.publishers)} on its '{info.topic}' topic.",
    } | out


def all_schemas() -> dict[Kind, dict[str, Any]]:
    """Every kind's schema, by kind."""
    return {info.kind: kind_schema(info.kind) for info in all_kinds()}


def schema_bytes(schema: dict[str, Any]) -> bytes:
    """A schema as the UTF-8 JSON a file stores."""
    return json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()


def json_view(value: Any) -> Any:
    """A decoded msgpack value as JSON sees it: bytes as base64 strings, map keys as strings."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, dict):
        return {str(k): json_view(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_view(v) for v in value]
    return value


#: The recording's two channels of its own (``cfot/<run>/@liveliness``, ``cfot/<run>/@refused``), JSON messages.
LIVELINESS_SCHEMA: dict[str, Any] = {
    "$schema": DIALECT,
    "title": PREFIX + "Liveliness",
    "description": "A participant's liveliness token appeared (put) or went away (delete).",
    "type": "object",
    "properties": {"key": {"type": "string", "description": "the token's key, cfot/<run>/alive/<role>[/<i>]"}, "kind": {"enum": ["put", "delete"]}},
    "required": ["key", "kind"],
    "additionalProperties": False,
}
REFUSED_SCHEMA: dict[str, Any] = {
    "$schema": DIALECT,
    "title": PREFIX + "Refused",
    "description": "A sample on the run's keys that the protocol refused: the key, the Reject reason, the bytes.",
    "type": "object",
    "properties": {
        "key": {"type": "string"},
        "reason": {"type": "string", "description": "a Reject code (protocol/README.md)"},
        "bytes_hex": {"type": "string", "pattern": "^([0-9a-f]{2})*$"},
    },
    "required": ["key", "reason", "bytes_hex"],
    "additionalProperties": False,
}
