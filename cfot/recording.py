"""A run on disk: an MCAP file of every sample on its keys, written and read with the ``mcap`` library.

The layout (``protocol/README.md``, "Recordings"):

- one channel per key, its topic the full key the sample came on (``cfot/<run>/plant/state``),
  message encoding ``msgpack``, and the schema of its kind;
- a message's data are the exact bytes on the wire; ``log_time`` is the receive time
  (ns since the epoch, the recorder's wall clock); ``publish_time`` is the message's
  ``sent_at`` (ns); ``sequence`` counts the channel's messages from 1 (mod 2^32);
- one schema per message kind, named ``cfot.<Kind>`` (``cfot.PlantState``), encoding
  ``jsonschema``: generated from the protocol's schema (``protocol.json_schema``);
- liveliness changes on ``cfot/<run>/@liveliness`` and refused samples on
  ``cfot/<run>/@refused``, both JSON (schemas ``cfot.Liveliness`` and ``cfot.Refused``):
  ``{"key", "kind": "put"|"delete"}`` and ``{"key", "reason", "bytes_hex"}`` (a refused
  sample's publish_time is its log_time);
- metadata ``cfot.scenario`` (``toml``: the scenario file's text) and ``cfot.settings``
  (the run's settings, each a JSON text: ``run``, ``scenario``, ``configuration``,
  ``plant``, ``clock``, the settings tables ``run``..``passage`` under ``table.<name>``).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any, BinaryIO

from mcap.reader import make_reader
from mcap.writer import Writer

from cfot.protocol.errors import Reject
from cfot.protocol.json_schema import LIVELINESS_SCHEMA, REFUSED_SCHEMA, kind_schema, schema_bytes, schema_name
from cfot.protocol.messages import Message

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
JSON = "json"
SCENARIO = "cfot.scenario"
SETTINGS = "cfot.settings"
LIVELINESS = "@liveliness"
REFUSED = "@refused"
FLUSH_NS = 1_000_000_000  # ns of log time between two chunks finished and written out


class RecordingError(Exception):
    """A file that is not a recording of a run (the message names the file and what is wrong)."""


def special_topic(run: str, name: str) -> str:
    """``cfot/<run>/@liveliness`` or ``cfot/<run>/@refused``."""
    return f"cfot/{run}/{name}"


def settings_of(config, options: Mapping[str, Any]) -> dict[str, str]:
    """``cfot.settings``: the run's choices (``options``) and every settings table of ``config``, each a JSON text."""
    out = {name: json.dumps(value) for name, value in options.items()}
    for table in ("run", "asv", "object", "admm", "allocation", "reference", "passage"):
        out[f"table.{table}"] = json.dumps(dataclasses.asdict(getattr(config, table)), default=str)
    return out


class McapSink:
    """Writes what a tap hands it into an MCAP file (a sink of ``cfot.tap.Tap``); :meth:`close` finishes the file."""

    def __init__(self, stream: BinaryIO, run: str, scenario_text: str, settings: Mapping[str, str]) -> None:
        self.run = run
        self._stream = stream
        self._writer = Writer(stream)
        self._writer.start(profile="", library=f"cfot {version('cfot')}")
        self._writer.add_metadata(SCENARIO, {"toml": scenario_text})
        self._writer.add_metadata(SETTINGS, dict(settings))
        self._schemas: dict[int, int] = {}
        self._flushed = 0  # log time of the last chunk finished
        self._channels: dict[str, list[int]] = {}  # topic -> [channel id, messages written]
        self.written = 0
        self.refused = 0
        self._liveliness = self._json_channel(LIVELINESS, LIVELINESS_SCHEMA)
        self._refused = self._json_channel(REFUSED, REFUSED_SCHEMA)

    def _json_channel(self, name: str, schema: dict) -> list[int]:
        schema_id = self._writer.register_schema(schema["title"], SCHEMA_ENCODING, schema_bytes(schema))
        topic = special_topic(self.run, name)
        channel = [self._writer.register_channel(topic, JSON, schema_id), 0]
        self._channels[topic] = channel
        return channel

    def _add(self, channel: list[int], log_time: int, data: bytes, publish_time: int) -> None:
        channel[1] += 1
        self._writer.add_message(channel[0], log_time=log_time, data=data, publish_time=publish_time, sequence=channel[1] & 0xFFFFFFFF)
        if log_time - self._flushed >= FLUSH_NS:  # a recorder killed loses at most the last second
            self._writer.flush()
            self._flushed = log_time

    def message(self, key: str, data: bytes, receive_ns: int, message: Message | None, refusal: Reject | None, detail: str = "") -> None:
        if message is None:
            reason = getattr(refusal, "value", str(refusal))
            self._add(self._refused, receive_ns, json.dumps({"key": key, "reason": reason, "bytes_hex": data.hex()}).encode(), receive_ns)
            self.refused += 1
            return
        channel = self._channels.get(key)
        if channel is None:
            kind = message.kind
            schema_id = self._schemas.get(kind)
            if schema_id is None:
                schema_id = self._schemas[kind] = self._writer.register_schema(schema_name(kind), SCHEMA_ENCODING, schema_bytes(kind_schema(kind)))
            channel = self._channels[key] = [self._writer.register_channel(key, MESSAGE_ENCODING, schema_id), 0]
        self._add(channel, receive_ns, data, int(message.header.sent_at * 1e9))
        self.written += 1

    def liveliness(self, key: str, alive: bool, receive_ns: int) -> None:
        self._add(self._liveliness, receive_ns, json.dumps({"key": key, "kind": "put" if alive else "delete"}).encode(), receive_ns)

    def close(self) -> None:
        self._writer.finish()
        self._stream.flush()


@dataclass(frozen=True)
class Entry:
    """One message of a recording, in the order of its log time."""

    topic: str
    schema: str  # the schema's name (cfot.PlantState, cfot.Liveliness, ...)
    encoding: str  # the channel's message encoding
    log_time: int  # ns
    publish_time: int  # ns
    data: bytes


@dataclass(frozen=True)
class Recording:
    """What a recording holds: its metadata and its messages."""

    path: Path
    scenario_text: str
    settings: dict[str, Any]  # each JSON text read
    entries: tuple[Entry, ...]
    complete: bool = True  # False: cut short (read up to its last whole chunk)

    @property
    def run(self) -> str:
        return str(self.settings.get("run", ""))


def open_recording(path: str | Path) -> Recording:
    """Read a recording (RecordingError naming the file if it is not one: not MCAP, no metadata).

    A file cut short (its recorder killed) is read as far as its last whole chunk
    (``complete`` false)."""
    path = Path(path)
    complete = True
    try:
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            entries = tuple(
                Entry(channel.topic, schema.name if schema else "", channel.message_encoding, message.log_time, message.publish_time, bytes(message.data))
                for schema, channel, message in reader.iter_messages(log_time_order=True)
            )
    except OSError as err:
        raise RecordingError(f"{path}: cannot be read ({err.strerror or err})") from None
    except Exception as err:  # the mcap library's errors: not MCAP, a bad record, cut short
        metadata, entries = _read_what_is_whole(path, err)
        complete = False
    if SCENARIO not in metadata or "toml" not in metadata[SCENARIO] or SETTINGS not in metadata:
        raise RecordingError(f"{path}: no {SCENARIO} and {SETTINGS} metadata: not a recording of a cfot run")
    try:
        settings = {name: json.loads(text) for name, text in metadata[SETTINGS].items()}
    except ValueError as err:
        raise RecordingError(f"{path}: {SETTINGS}: a value is not JSON ({err})") from None
    for name in ("run", "configuration", "plant"):
        if not isinstance(settings.get(name), str):
            raise RecordingError(f"{path}: {SETTINGS}: no {name!r}")
    return Recording(path, metadata[SCENARIO]["toml"], settings, entries, complete)


def _read_what_is_whole(path: Path, error: Exception) -> tuple[dict, tuple[Entry, ...]]:
    """The metadata and the messages of a file without its summary, read in order up to
    where it is cut short; RecordingError if it does not even start as MCAP."""
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    metadata: dict[str, dict[str, str]] = {}
    entries: list[Entry] = []
    started = False
    try:
        with open(path, "rb") as stream:
            for record in StreamReader(stream).records:
                started = True
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
                elif isinstance(record, Message) and record.channel_id in channels:
                    channel = channels[record.channel_id]
                    schema = schemas.get(channel.schema_id)
                    entries.append(Entry(channel.topic, schema.name if schema else "", channel.message_encoding, record.log_time, record.publish_time, bytes(record.data)))
    except Exception:  # where it is cut short
        pass
    if not started:
        raise RecordingError(f"{path}: not a readable MCAP file ({type(error).__name__}: {error})") from None
    entries.sort(key=lambda e: e.log_time)
    return metadata, tuple(entries)



