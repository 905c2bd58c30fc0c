"""msgpack encoding of messages, and validation of what is received.

On the wire a message is one msgpack map: the header fields at the top level and the
payload, a map of its own, under ``"payload"``. Arrays are maps
``{"dtype": "<f8", "shape": [...], "data": <bytes>}``. :func:`decode` refuses anything
else with a :class:`~protocol.errors.RejectedMessage` whose ``reason`` says which rule
was broken; :func:`encode` runs the same checks, so what is sent is what is accepted.
"""

from __future__ import annotations

from typing import Any

import msgpack

from cfot.protocol.errors import InvalidMessage, KeyFormatError, Reject, RejectedMessage
from cfot.protocol.keys import ALIVE, KeyParts, parse_key, parse_sender, topic_key
from cfot.protocol.messages import Header, Kind, Message, all_kinds, kind_info, kind_on_topic
from cfot.protocol.schema import (
    MAX_PAYLOAD_BYTES,
    MAX_STRING_LENGTH,
    SCHEMA_VERSION,
    check_field_names,
    quick_build,
    wire_fields,
)

PAYLOAD = "payload"  # the top-level field holding the payload map
_HEADER_NAMES = tuple(name for name, _ in wire_fields(Header))
_TOP_NAMES = _HEADER_NAMES + (PAYLOAD,)
_TOP_SET = frozenset(_TOP_NAMES)
_PAYLOAD_NAMES = {info.kind: tuple(name for name, _ in wire_fields(info.payload_type)) for info in all_kinds()}
_PAYLOAD_SETS = {kind: frozenset(names) for kind, names in _PAYLOAD_NAMES.items()}

_UNPACK_LIMITS = dict(
    max_str_len=4 * MAX_STRING_LENGTH,  # bytes of UTF-8
    max_bin_len=MAX_PAYLOAD_BYTES,
    max_array_len=64,  # the only lists are array shapes
    max_map_len=64,
)


def to_wire(message: Message) -> dict[str, Any]:
    """The msgpack-ready map of ``message``."""
    wire: dict[str, Any] = {
        name: doc.spec.to_wire(getattr(message.header, name))
        for name, doc in wire_fields(message.header)
    }
    wire[PAYLOAD] = {
        name: doc.spec.to_wire(getattr(message.payload, name))
        for name, doc in wire_fields(message.payload)
    }
    return wire


def _parse_key(key: str) -> KeyParts:
    try:
        parts = parse_key(str(key))
    except KeyFormatError as error:
        raise InvalidMessage(Reject.BAD_KEY, str(error)) from None
    if parts.topic == ALIVE:
        raise InvalidMessage(Reject.BAD_KEY, f"{key!r} is a liveliness key: it carries no messages")
    return parts


def message_key(message: Message) -> str:
    """The key ``message`` travels on: its run, its sender and its kind's topic."""
    role, index = parse_sender(message.header.sender)
    return topic_key(message.header.run, role, index, kind_info(message.kind).topic)


def check_key(message: Message, key: str) -> None:
    """Refuse ``message`` if it does not belong on ``key`` (run, sender and topic)."""
    _check_header(message.header, _parse_key(key))


def _check_header(header: Header, parts: KeyParts) -> None:
    if header.run != parts.run:
        raise InvalidMessage(
            Reject.RUN_MISMATCH, f"header.run is {header.run!r}, the key's run is {parts.run!r}"
        )
    if header.sender != parts.sender:
        raise InvalidMessage(
            Reject.SENDER_MISMATCH,
            f"header.sender is {header.sender!r}, the key belongs to {parts.sender!r}",
        )
    expected = kind_on_topic(parts.role, parts.topic)
    if header.kind is not expected:
        raise InvalidMessage(
            Reject.KIND_MISMATCH,
            f"a {header.kind.name} on {parts.sender}'s {parts.topic!r} topic, which carries "
            f"{expected.name if expected else 'nothing'}",
        )


def encode(message: Message, key: str | None = None) -> bytes:
    """The msgpack bytes of ``message``; with ``key``, also check it belongs there.

    Raises InvalidMessage if the message does not fit the key or the size limit.
    """
    if not isinstance(message, Message):
        raise InvalidMessage(
            Reject.WRONG_TYPE, f"encode takes a Message, not {type(message).__name__}"
        )
    if key is not None:
        check_key(message, key)
    data = msgpack.packb(to_wire(message), use_bin_type=True)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise InvalidMessage(
            Reject.TOO_LARGE, f"{len(data)} bytes encoded, over the limit {MAX_PAYLOAD_BYTES}"
        )
    return data


def decode(payload: bytes, key: str | None = None) -> Message:
    """The message in ``payload``, checked in full (and against ``key`` when given).

    Raises RejectedMessage, never anything else.
    """
    try:
        return _decode(payload, key)
    except RejectedMessage:
        raise
    except InvalidMessage as error:
        raise RejectedMessage(error.reason, error.detail) from None
    except Exception as error:  # a bug of ours on hostile input: still a rejection
        raise RejectedMessage(Reject.INTERNAL, f"{type(error).__name__}: {error}") from error


def _reject(reason: Reject, detail: str) -> RejectedMessage:
    return RejectedMessage(reason, detail)


def _unpack(payload: Any) -> Any:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise _reject(Reject.NOT_MSGPACK, f"payload is a {type(payload).__name__}, not bytes")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise _reject(Reject.TOO_LARGE, f"{len(payload)} bytes, over the limit {MAX_PAYLOAD_BYTES}")
    try:
        return msgpack.unpackb(payload, raw=False, strict_map_key=False, **_UNPACK_LIMITS)
    except ValueError as error:
        if "exceeds max" in str(error):
            raise _reject(Reject.TOO_LARGE, f"msgpack: {error}") from None
        raise _reject(Reject.NOT_MSGPACK, _unpack_failure(error, payload)) from None
    except Exception as error:
        raise _reject(Reject.NOT_MSGPACK, _unpack_failure(error, payload)) from None


def _unpack_failure(error: Exception, payload: bytes) -> str:
    head = bytes(payload[:8]).hex(" ")
    return f"{type(error).__name__}: {str(error) or 'malformed'} ({len(payload)} bytes: {head} ...)"


def _sender_hint(raw: dict) -> str:
    sender = raw.get("sender")
    return f" from {sender}" if isinstance(sender, str) and len(sender) <= 32 else ""


def _decode(payload: Any, key: str | None) -> Message:
    parts = None if key is None else _parse_key(key)
    raw = _unpack(payload)
    if not isinstance(raw, dict):
        raise _reject(Reject.NOT_A_MAP, f"message is of type {type(raw).__name__}, not a map")
    # The version first: a message of another version may differ in every other field.
    if "schema" not in raw:
        raise _reject(Reject.MISSING_FIELD, "message: missing schema")
    schema = raw["schema"]
    if type(schema) is not int:
        raise _reject(Reject.WRONG_TYPE, f"header.schema: expected an int, got {schema!r:.40}")
    if schema != SCHEMA_VERSION:
        raise _reject(
            Reject.WRONG_SCHEMA,
            f"header.schema: {schema}{_sender_hint(raw)}, this build speaks {SCHEMA_VERSION}",
        )
    if raw.keys() != _TOP_SET:
        check_field_names(raw, _TOP_NAMES, "message")
    header = quick_build(Header, raw, "header")
    if header is None:  # something is off (or unusual): the full checks say what
        header = Header(**{name: raw[name] for name in _HEADER_NAMES})
    if parts is not None:  # before the payload: a spoofed message costs little
        _check_header(header, parts)
    payload_raw = raw[PAYLOAD]
    if not isinstance(payload_raw, dict):
        raise _reject(
            Reject.NOT_A_MAP, f"payload is of type {type(payload_raw).__name__}, not a map"
        )
    info = kind_info(Kind(header.kind))
    fields = wire_fields(info.payload_type)
    if payload_raw.keys() != _PAYLOAD_SETS[info.kind]:
        check_field_names(payload_raw, _PAYLOAD_NAMES[info.kind], "payload")
    payload = quick_build(info.payload_type, payload_raw, "payload")
    if payload is None:  # something is off (or unusual): the full checks say what
        values = {
            name: doc.spec.from_wire(payload_raw[name], f"payload.{name}") for name, doc in fields
        }
        payload = info.payload_type(**values)
    return Message(header, payload)
