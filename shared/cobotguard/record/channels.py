"""Which MCAP schema and message encoding each Zenoh key gets, from the interface table.

Every channel is written in a *well-known* MCAP encoding, so Foxglove, rerun and the ``mcap`` decoders read it:
- protobuf streams (``TABLE`` encoding is a message name): message encoding ``protobuf``, schema encoding
  ``protobuf``, schema name ``cobotguard.v1.<Message>``, schema data = the serialized FileDescriptorSet;
- JSON keys (commands, command state, events): message encoding ``json``, schema encoding ``jsonschema``
  with the JSON Schema below (draft 2020-12);
- keys not in the table (a bench ping, another tool's key): JSON if the first payload parses as JSON
  (schema ``{}``), else a schemaless channel with message encoding ``application/octet-stream``.

Keys are matched as ``cobotguard/<robot>/<relative>`` for *any* robot chunk, so a replay remapped to
``cobotguard/replay/`` is recorded with the same schemas.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from cobotguard.interface import messages as M
from cobotguard.interface.keys import TABLE
from cobotguard.interface.payload import load_json

_VEC3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_TOOL = {"type": "object", "properties": {"size": _VEC3, "offset": _VEC3}}
_GOAL = {"type": "object", "properties": {"position": _VEC3, "rpy": _VEC3}, "required": ["position"]}

# JSON Schemas of the JSON keys (attribute name in keys.TABLE -> schema). They describe, they do not
# validate: the services' parsers stay the authority on what is accepted (commands.py).
JSON_SCHEMAS: dict[str, dict] = {
    "goal": _GOAL,
    "mode": {"type": "object", "properties": {"mode": {"enum": ["engage", "protective"]}}, "required": ["mode"]},
    "tool": _TOOL,
    "stop": {"type": "object"},
    "scenario": {"type": "object", "description": "a scenario (docs/scenarios.md) or {\"obstacles\": [...]}"},
    "command_state": {
        "type": "object",
        "properties": {
            "goal": {"anyOf": [_GOAL, {"type": "null"}]},
            "mode": {"enum": ["engage", "protective"]},
            "tool": _TOOL,
            "stopped": {"type": "boolean"},
        },
    },
    "events": {
        "type": "object",
        "properties": {
            "service": {"type": "string"},
            "level": {"enum": ["info", "warn", "error"]},
            "kind": {"type": "string"},
            "message": {"type": "string"},
            "stamp_ns": {"type": "integer"},
            "key": {"type": "string"},
        },
        "required": ["service", "level", "kind", "message", "stamp_ns"],
    },
}
_JSON_SCHEMA_URI = "https://json-schema.org/draft/2020-12/schema"
OCTET_STREAM = "application/octet-stream"


@dataclass(frozen=True)
class ChannelSpec:
    """How one key is stored: ``schema_name`` empty = schemaless channel."""

    message_encoding: str  # "protobuf" | "json" | OCTET_STREAM
    schema_name: str
    schema_encoding: str  # "protobuf" | "jsonschema" | ""
    schema_data: bytes
    message: str = ""  # protobuf message name (e.g. "JointState") or the TABLE attribute of a JSON key


def split_key(key: str) -> tuple[str, str] | None:
    """``cobotguard/<robot>/<relative>`` -> (robot, relative), or None for a key outside cobotguard."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != "cobotguard":
        return None
    return parts[1], parts[2]


def table_row(key: str) -> tuple[str, ...] | None:
    """The keys.TABLE row of ``key`` (any robot chunk), or None."""
    parts = split_key(key)
    if parts is None:
        return None
    for row in TABLE:
        if row[1] == parts[1] or (row[2] == "token" and parts[1].startswith(row[1] + "/")):
            return row
    return None


def json_schema_bytes(attr: str, title: str) -> bytes:
    schema = {"$schema": _JSON_SCHEMA_URI, "title": title, **JSON_SCHEMAS.get(attr, {})}
    return json.dumps(schema, sort_keys=True).encode()


def spec_for(key: str, first_payload: bytes = b"") -> ChannelSpec | None:
    """The channel spec of ``key``; None for keys that carry nothing to record (liveliness tokens)."""
    row = table_row(key)
    if row is not None:
        attr, rel, kind, enc = row[:4]
        if kind == "token":
            return None
        if enc in M.SCHEMAS:
            return ChannelSpec("protobuf", M.full_name(enc), "protobuf", M.file_descriptor_set(), enc)
        if enc == "json":
            name = f"cobotguard.json.{rel.replace('/', '.')}"
            return ChannelSpec("json", name, "jsonschema", json_schema_bytes(attr, name), attr)
    try:
        load_json(first_payload, "events", ValueError)  # an unknown key: JSON if it parses (events' limit)
        return ChannelSpec("json", "cobotguard.json.any", "jsonschema", json_schema_bytes("", "any"), "")
    except ValueError:
        return ChannelSpec(OCTET_STREAM, "", "", b"", "")


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        value |= (b & 0x7F) << shift
        i += 1
        if b < 0x80:
            return value, i
        shift += 7


_HEADER = M.Header


def header_of(payload: bytes) -> tuple[int, int, int] | None:
    """(seq, stamp_ns, origin_stamp_ns) of a protobuf stream message, reading only its field 1.

    Every stream message has ``Header header = 1`` and proto serializers write fields in number order,
    so the header is the first bytes (tag 0x0A, a length varint): this costs microseconds even for a
    200 KB depth frame, where a full parse would copy the image.
    """
    try:
        if not payload or payload[0] != 0x0A:
            return None
        n, i = _varint(payload, 1)
        h = _HEADER.FromString(payload[i : i + n])
        return int(h.seq), int(h.stamp_ns), int(h.origin_stamp_ns)
    except Exception:  # a malformed payload is still recorded, just without stamps
        return None


def json_stamp_ns(payload: bytes) -> int | None:
    """``stamp_ns`` of a JSON object payload (events, status), or None."""
    try:
        obj = load_json(payload, "events", ValueError)
    except ValueError:  # load_json turns whatever a hostile payload raises into ValueError
        return None
    v = obj.get("stamp_ns") if isinstance(obj, dict) else None
    return v if isinstance(v, int) and not isinstance(v, bool) else None
