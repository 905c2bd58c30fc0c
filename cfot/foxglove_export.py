"""``cfot export FILE.mcap --foxglove OUT.mcap``: a recording made into a file Foxglove reads.

A recording (``cfot record``, ``cfot run --record``) keeps the wire's msgpack bytes, which
Foxglove does not decode. This reads it with the ``mcap`` library, decodes every message
with the protocol's own codec, builds the scene (``cfot.foxglove_scene``) and writes it with
the Foxglove SDK's MCAP writer, each message at its recorded log time: Foxglove's schemas
(protobuf) for the scene, the poses, the frames and the log, JSON Schemas for the plots.
The harbour (the reference path, the obstacles) comes from the recording's own scenario
(metadata ``cfot.scenario``) and configuration (``cfot.settings``), which are copied over.

:class:`Channels`, which logs what the builder returns onto a Foxglove context, serves the
live server (``cfot.foxglove_server``) too.
"""

from __future__ import annotations

import json
import tomllib
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import foxglove
import foxglove.channels

from cfot.foxglove_scene import Harbour, SceneBuilder
from cfot.protocol.codec import decode
from cfot.protocol.errors import RejectedMessage

SCENARIO, SETTINGS = "cfot.scenario", "cfot.settings"  # the recording's metadata (protocol/README.md, "Recordings")
LIVELINESS, REFUSED = "@liveliness", "@refused"  # the last segment of the recording's two topics of its own
MCAP_MAGIC = b"\x89MCAP0\r\n"


class ExportError(Exception):
    """A recording that cannot be exported, or an output that cannot be written: the file and what is wrong."""


class Channels:
    """A Foxglove channel per topic on ``context``, made as its first message comes: the SDK's typed
    channel for a Foxglove message, a JSON channel with the schema ``schema_of(topic)`` for a dict."""

    def __init__(self, context: foxglove.Context, schema_of: Callable[[str], dict]) -> None:
        self.context = context
        self._schema_of = schema_of
        self._channels: dict[str, Any] = {}
        self.logged: Counter[str] = Counter()

    def channel(self, topic: str, payload: Any) -> Any:
        found = self._channels.get(topic)
        if found is None:
            if isinstance(payload, dict):
                schema = self._schema_of(topic)
                found = foxglove.Channel(topic, schema=foxglove.Schema(name=schema["title"], encoding="jsonschema",
                                                                       data=json.dumps(schema).encode()),
                                         message_encoding="json", context=self.context)
            else:
                found = getattr(foxglove.channels, f"{type(payload).__name__}Channel")(topic, context=self.context)
            self._channels[topic] = found
        return found

    def log(self, items: Iterable[tuple[str, Any]], ns: int, sink_id: int | None = None) -> None:
        for topic, payload in items:
            channel = self.channel(topic, payload)
            if sink_id is None:
                channel.log(payload, log_time=ns)
            else:
                channel.log(payload, log_time=ns, sink_id=sink_id)
            self.logged[topic] += 1


@dataclass
class ExportCounts:
    """What an export read and wrote."""

    read: int = 0
    decoded: int = 0
    refused: Counter[str] = field(default_factory=Counter)  # reasons: those the recorder refused and those the codec refuses now
    written: Counter[str] = field(default_factory=Counter)  # per Foxglove topic


def _metadata(reader, path: Path) -> tuple[str, dict[str, str]]:
    scenario, settings = None, {}
    for record in reader.iter_metadata():
        if record.name == SCENARIO:
            scenario = record.metadata.get("toml")
        elif record.name == SETTINGS:
            settings = dict(record.metadata)
    if not isinstance(scenario, str):
        raise ExportError(f"{path}: no {SCENARIO} metadata with the scenario's toml: not a recording of a cfot run")
    return scenario, settings


def _setting(settings: dict[str, str], name: str, default: str, path: Path) -> str:
    text = settings.get(name)
    if text is None:
        return default
    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        raise ExportError(f"{path}: {SETTINGS} {name} is not JSON: {text[:60]!r}") from None
    if not isinstance(value, str):
        raise ExportError(f"{path}: {SETTINGS} {name} is not a string: {value!r}")
    return value


def open_recording(path: Path):
    """The recording's harbour (from its scenario and settings), its metadata, and a reader (ExportError if unusable)."""
    from mcap.reader import make_reader

    from cfot.config import config_from_scenario
    from cfot.plant.scenario import ScenarioError, parse_scenario
    from cfot.world import build_world

    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such file")
    try:
        with path.open("rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise ExportError(f"{path}: not an MCAP file")
    except OSError as err:
        raise ExportError(f"{path}: cannot be read ({err.strerror or err})") from None
    stream = path.open("rb")
    try:
        reader = make_reader(stream)
        scenario_text, settings = _metadata(reader, path)
        source = f"{path}: {SCENARIO}"
        try:
            scenario = parse_scenario(tomllib.loads(scenario_text), source)
            config = config_from_scenario(scenario, _setting(settings, "configuration", "constant", path),
                                          _setting(settings, "plant", "ideal", path))
        except tomllib.TOMLDecodeError as err:
            raise ExportError(f"{source}: TOML syntax error: {err}") from None
        except (ScenarioError, ValueError) as err:
            raise ExportError(str(err) if str(err).startswith(str(path)) else f"{source}: {err}") from None
        return Harbour.of(build_world(config)), {SCENARIO: {"toml": scenario_text}, SETTINGS: settings}, reader, stream
    except ExportError:
        stream.close()
        raise
    except Exception as err:  # the mcap library's own errors on a damaged file
        stream.close()
        raise ExportError(f"{path}: not a readable MCAP recording ({type(err).__name__}: {err})") from None


def feed(builder: SceneBuilder, topic: str, encoding: str, data: bytes, ns: int, counts: ExportCounts) -> list[tuple[str, Any]]:
    """What one recorded message becomes (a refused one is counted by its reason and logged)."""
    counts.read += 1
    name = topic.rsplit("/", 1)[-1]
    if name == LIVELINESS:
        return builder.liveliness(_json(data), ns)
    if name == REFUSED:
        record = _json(data)
        reason = str(record.get("reason", "?"))
        counts.refused[reason] += 1
        return builder.refused(str(record.get("key", topic)), reason, ns)
    if encoding != "msgpack":
        counts.refused[f"encoding {encoding}"] += 1
        return builder.refused(topic, f"message encoding {encoding!r}, not msgpack", ns)
    try:
        message = decode(data, topic)
    except RejectedMessage as err:
        counts.refused[err.reason.value] += 1
        return builder.refused(topic, err.reason.value, ns)
    counts.decoded += 1
    return builder.message(message, ns)


def _json(data: bytes) -> dict:
    try:
        record = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return record if isinstance(record, dict) else {}


def export(recording: Path, out: Path) -> ExportCounts:
    """Write the Foxglove file ``out`` of ``recording``; raises ExportError, before ``out`` is created, if either is unusable."""
    recording, out = Path(recording), Path(out)
    if out.resolve() == recording.resolve():
        raise ExportError(f"--foxglove {out}: is the recording itself")
    if out.exists() and not out.is_file():
        raise ExportError(f"--foxglove {out}: exists and is not a file")
    if not out.parent.is_dir():
        raise ExportError(f"--foxglove {out}: {out.parent} is not a directory")
    harbour, metadata, reader, stream = open_recording(recording)
    counts = ExportCounts()
    try:
        context = foxglove.Context()
        builder = SceneBuilder(harbour)
        channels = Channels(context, builder.schema_of)
        try:
            writer = foxglove.open_mcap(out, allow_overwrite=True, context=context)
        except Exception as err:  # the SDK's error for a path it cannot create
            raise ExportError(f"--foxglove {out}: cannot be written ({err})") from None
        with writer:
            for name, values in metadata.items():
                writer.write_metadata(name, values)
            first = True
            try:
                for _schema, channel, message in reader.iter_messages(log_time_order=True):
                    if first:
                        channels.log(builder.harbour_update(message.log_time), message.log_time)
                        first = False
                    channels.log(feed(builder, channel.topic, channel.message_encoding, message.data, message.log_time, counts),
                                 message.log_time)
            except ExportError:
                raise
            except Exception as err:  # a recording cut short (its recorder killed): what was read is written
                counts.refused[f"unreadable after message {counts.read}: {type(err).__name__}"] += 1
        counts.written = channels.logged
    finally:
        stream.close()
    return counts
