"""Foxglove: ``cfot monitor --foxglove`` serves a live run over the Foxglove WebSocket protocol,
and ``cfot export FILE.mcap --foxglove OUT.mcap`` makes a recording into a file Foxglove reads.

One real ``cfot run`` (Rotterdam, lockstep, peer to peer on loopback) is joined by the
monitor (a process, as a user starts it) and by this test's own session, which keeps every
sample with its receive time, as the recorder (``cfot record``) does. A Foxglove WebSocket
client (``websockets`` speaking github:foxglove/ws-protocol) subscribes to the scene and
checks that what comes decodes under the schema advertised and shows the vessels where the
plant's own state put them. The samples kept are written in the recording's layout
(protocol/README.md: topic the key, msgpack bytes, receive time, ``cfot.scenario`` and
``cfot.settings`` metadata, liveliness and refusals on channels of their own), exported,
and every channel of the export is checked against its schema: Foxglove's (protobuf,
decoded with the descriptors the file carries) and the plots' JSON Schemas.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import signal
import struct
import subprocess
import threading
import time
from collections import Counter
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import websockets
import zenoh
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from mcap.reader import make_reader
from mcap.writer import Writer

from cfot import cli
from cfot.config import load_config
from cfot.plant.scenario import BUILTIN_DIR
from cfot.protocol.codec import decode
from cfot.protocol.messages import CoordinatorPlan, ObjectCommand, PlantState
from cfot.protocol.session import ConnectionSettings, zenoh_config
from cfot.world import build_world
from cfot.launch import router_config
from cfot.protocol.loopback import free_tcp_port
from live_run import CLI

pytestmark = pytest.mark.slow

RUN = "foxglove"
PARTICIPANTS = ("plant", "coordinator", "agent/1", "agent/2", "agent/3")
SUBPROTOCOL = "foxglove.sdk.v1"  # what the Foxglove SDK's server speaks (ws-protocol v1 with the SDK's additions)
WAIT_S = 30.0
RUN_S = 120.0  # s the whole run may take (about 10 s on a quiet machine)


class Recorder:
    """Every sample of the run and every liveliness change, with its receive time (ns)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.samples: list[tuple[str, bytes, int]] = []
        self.liveliness: list[tuple[str, str, int]] = []
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(f"cfot/{RUN}/**", self._sample)
        self._alive = session.liveliness().declare_subscriber(f"cfot/{RUN}/alive/**", self._token, history=True)

    def _sample(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def _token(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.liveliness.append((str(sample.key_expr), "put" if sample.kind == zenoh.SampleKind.PUT else "delete", time.time_ns()))


def write_recording(path: Path, samples, liveliness, refused, scenario_text: str, settings: dict[str, str]) -> None:
    """A recording in the layout of protocol/README.md ("Recordings"), from samples as received."""
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="tests/test_foxglove.py")
        writer.add_metadata("cfot.scenario", {"toml": scenario_text})
        writer.add_metadata("cfot.settings", settings)
        schemas, channels = {}, {}

        def channel(topic: str, encoding: str, schema: str) -> int:
            if schema not in schemas:
                schemas[schema] = writer.register_schema(schema, "jsonschema", json.dumps({"title": schema, "type": "object"}).encode())
            if topic not in channels:
                channels[topic] = writer.register_channel(topic, encoding, schemas[schema])
            return channels[topic]

        rows = [(ns, key, "msgpack", f"cfot.{decode(data, key).kind.name.title().replace('_', '')}" if ok else "cfot.PlantState", data)
                for key, data, ns, ok in samples]
        rows += [(ns, f"cfot/{RUN}/@liveliness", "json", "cfot.Liveliness", json.dumps({"key": key, "kind": kind}).encode())
                 for key, kind, ns in liveliness]
        rows += [(ns, f"cfot/{RUN}/@refused", "json", "cfot.Refused", json.dumps(record).encode()) for ns, record in refused]
        for ns, topic, encoding, schema, data in sorted(rows, key=lambda row: row[0]):
            writer.add_message(channel(topic, encoding, schema), log_time=ns, data=data, publish_time=ns)
        writer.finish()


def _protobuf_class(name: str, descriptor_set: bytes):
    """The message class of ``name`` from a serialized FileDescriptorSet (what a protobuf channel's schema is)."""
    files = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


async def _watch(port: int, topics: set[str]) -> dict[str, list]:
    """Subscribe to ``topics`` as a Foxglove client; the decoded messages received on each."""
    received: dict[str, list] = {topic: [] for topic in topics}
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        info = json.loads(await asyncio.wait_for(ws.recv(), WAIT_S))
        assert info["op"] == "serverInfo", info
        advertised: dict[str, dict] = {}
        while not topics <= set(advertised):
            message = json.loads(await asyncio.wait_for(ws.recv(), WAIT_S))
            if message["op"] == "advertise":
                advertised |= {c["topic"]: c for c in message["channels"]}
        by_subscription = {}
        for number, topic in enumerate(sorted(topics)):
            channel = advertised[topic]
            assert channel["encoding"] == "protobuf" and channel["schemaName"].startswith("foxglove."), channel
            by_subscription[number] = (topic, _protobuf_class(channel["schemaName"], base64.b64decode(channel["schema"])))
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": n, "channelId": advertised[t]["id"]}
                                                                       for n, (t, _) in by_subscription.items()]}))
        deadline = time.monotonic() + RUN_S
        while time.monotonic() < deadline:  # until the monitor ends with the run
            try:
                frame = await asyncio.wait_for(ws.recv(), WAIT_S)
            except websockets.ConnectionClosedOK:  # the monitor ends with the run
                break
            if isinstance(frame, bytes):
                opcode, subscription, _ = struct.unpack_from("<BIQ", frame)
                assert opcode == 1, f"binary opcode {opcode}"
                topic, cls = by_subscription[subscription]
                received[topic].append(cls.FromString(frame[13:]))
    return received


def _participant(name: str, endpoint: str, out: Path) -> subprocess.Popen:
    """One participant of the run as its own process, a client of the test's router."""
    role, _, index = name.partition("/")
    argv = [*CLI, role, "--run", RUN, "--mode", "client", "--connect", endpoint, "--no-multicast-scouting"]
    argv += ["--id", index] if index else []
    argv += ["--out", str(out)] if role == "plant" else []
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


@pytest.fixture(scope="module")
def live(tmp_path_factory) -> dict:
    """A Rotterdam run around a router of the test's own (a Python session in router mode), watched
    by ``cfot monitor --foxglove 0`` and by this test's recorder, both joined before the run starts."""
    out = tmp_path_factory.mktemp("foxglove") / "run"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    processes: list[subprocess.Popen] = []
    try:
        with zenoh.open(router_config([endpoint])):
            monitor = subprocess.Popen([*CLI, "monitor", "--foxglove", "0", "--run", RUN, "--mode", "client", "--connect", endpoint,
                                        "--no-multicast-scouting"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                       start_new_session=True)
            processes.append(monitor)
            line = monitor.stdout.readline()  # printed once its session is open and its subscribers declared
            assert line.startswith("foxglove: ws://127.0.0.1:"), (line, monitor.stderr.read() if monitor.poll() is not None else "")
            port = int(line.split("ws://127.0.0.1:", 1)[1].split()[0])
            config = zenoh_config(ConnectionSettings(mode="client", connect=(endpoint,), multicast_scouting=False))
            with zenoh.open(config) as session:
                recorder = Recorder(session)
                received: dict = {}

                def watch() -> None:
                    try:
                        received.update(asyncio.run(_watch(port, {"/cfot/scene", "/cfot/harbour"})))
                    except BaseException as err:  # reported by the test, not lost in the thread
                        received["error"] = err

                client = threading.Thread(target=watch, daemon=True)
                client.start()
                time.sleep(0.5)  # the client subscribed before the run starts
                participants = {name: _participant(name, endpoint, out) for name in PARTICIPANTS}
                processes += participants.values()
                plant = participants["plant"]
                stdout, stderr = plant.communicate(timeout=RUN_S)
                assert plant.returncode == 0, stderr[-3000:]
                monitor_out, monitor_err = monitor.communicate(timeout=WAIT_S)
                assert monitor.returncode == 0, monitor_err[-3000:]
                client.join(WAIT_S)
                time.sleep(0.2)  # the last samples in flight to the recorder
                samples, alive = list(recorder.samples), list(recorder.liveliness)
        if "error" in received:
            raise received["error"]
        results = dict(np.load(out / "results.npz"))
        return {"received": received, "samples": samples, "liveliness": alive, "results": results, "monitor_out": monitor_out}
    finally:
        for p in processes:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def _plant_states(samples) -> dict[int, PlantState]:
    states = {}
    for key, data, _ in samples:
        if key.endswith("/plant/state"):
            message = decode(data, key)
            states[message.header.step] = message.payload
    return states


def _entities(update) -> dict:
    return {entity.id: entity for entity in update.entities}


def test_a_foxglove_client_gets_the_scene_where_the_plant_put_the_vessels(live):
    """Each scene message decodes as foxglove.SceneUpdate; there is one for every state the plant
    published, its hulls, in the map frame (x east, y north), centred where that state (its step
    in the label) puts each vessel, its towlines running from the object's ties to the ASVs; the
    harbour comes on subscribing, with the reference path the run planned."""
    states = _plant_states(live["samples"])
    steps = int(live["results"]["t"].size)
    assert set(states) == set(range(steps)), "the recorder missed a state: the run is not all there to compare with"
    seen = set()
    for update in live["received"]["/cfot/scene"]:
        entities = _entities(update)
        if "time" not in entities:
            assert set(entities) == {"object_plan"}, set(entities)  # a plan's predicted path
            continue
        step = int(entities["time"].texts[0].text.rsplit("step ", 1)[1])
        state = states[step]
        for name, pose in [("object", state.object_state)] + [(f"asv/{i + 1}", s) for i, s in enumerate(state.asv_states)]:
            corners = np.array([(p.x, p.y) for p in entities[name].lines[0].points])
            assert len(entities[name].triangles[0].points) == 9  # the pointed hull: three triangles
            np.testing.assert_allclose(corners.mean(axis=0)[[1, 0]], pose[:2], atol=0.2, err_msg=f"{name} at step {step}")
        lines = entities["towlines"].lines
        assert len(lines) == 5
        for j, line in enumerate(lines):
            far_end = np.array([line.points[1].y, line.points[1].x])
            np.testing.assert_allclose(far_end, state.asv_states[(0, 0, 1, 1, 2)[j], :2], atol=1e-9)
        np.testing.assert_allclose([c.pose.position.x for c in entities["moving_obstacles"].cylinders], state.obstacle_positions[:, 1])
        seen.add(step)
    assert seen == set(range(steps)), f"steps never shown: {sorted(set(range(steps)) - seen)[:10]}"
    harbour = live["received"]["/cfot/harbour"]
    assert len(harbour) == 1
    reference = _entities(harbour[0])["reference_path"].lines[0].points
    planned = build_world(load_config("rotterdam")).reference.position
    np.testing.assert_allclose([(p.y, p.x) for p in reference], planned, atol=1e-12)
    assert "(the run ended)" in live["monitor_out"]


@pytest.fixture(scope="module")
def exported(live, tmp_path_factory) -> dict:
    """The run's samples (and one malformed sample, one refusal) recorded, then exported."""
    root = tmp_path_factory.mktemp("export")
    samples = [(key, data, ns, True) for key, data, ns in live["samples"]]
    garbage_ns = samples[len(samples) // 2][2]
    samples.append((f"cfot/{RUN}/agent/2/prediction", b"\x92\x01not a message", garbage_ns, False))
    refused = [(garbage_ns + 1, {"key": f"cfot/{RUN}/agent/1/command", "reason": "stale", "bytes_hex": "00"})]
    settings = {"run": json.dumps(RUN), "configuration": json.dumps("constant"), "plant": json.dumps("ideal")}
    recording, out = root / "run.mcap", root / "foxglove.mcap"
    write_recording(recording, samples, live["liveliness"], refused, (BUILTIN_DIR / "rotterdam.toml").read_text(), settings)
    assert cli.main(["export", str(recording), "--foxglove", str(out)]) == 0
    return {"out": out, "samples": live["samples"]}


def test_the_export_uses_foxglove_schemas_and_every_message_validates(exported):
    """Every channel of the export: a foxglove.* protobuf schema under which each message decodes,
    or a cfot.plot.* JSON Schema each message validates against; one scene message per plant
    state and plan, one negotiation message per ObjectCommand with its iterations, and the
    malformed sample and the recorded refusal as warnings of the log."""
    with exported["out"].open("rb") as stream:
        reader = make_reader(stream)
        metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
        per_topic: dict[str, list] = {}
        decoders: dict[int, object] = {}  # per schema: the protobuf class, or the JSON Schema's validator
        for schema, channel, message in reader.iter_messages():
            if schema.id not in decoders:
                if schema.encoding == "protobuf":
                    assert schema.name.startswith("foxglove."), (channel.topic, schema.name)
                    decoders[schema.id] = _protobuf_class(schema.name, schema.data)
                else:
                    assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json"), channel.topic
                    assert schema.name.startswith("cfot.plot."), schema.name
                    json_schema = json.loads(schema.data)
                    jsonschema.Draft202012Validator.check_schema(json_schema)
                    decoders[schema.id] = jsonschema.Draft202012Validator(json_schema)
            decoder = decoders[schema.id]
            if isinstance(decoder, jsonschema.Draft202012Validator):
                decoded = json.loads(message.data)
                decoder.validate(decoded)
            else:
                decoded = decoder.FromString(message.data)
            per_topic.setdefault(channel.topic, []).append((schema.name, decoded))
    assert "rotterdam" in metadata["cfot.scenario"]["toml"] and json.loads(metadata["cfot.settings"]["configuration"]) == "constant"
    names = {topic: {name for name, _ in rows} for topic, rows in per_topic.items()}
    assert names["/cfot/scene"] == {"foxglove.SceneUpdate"} and names["/cfot/harbour"] == {"foxglove.SceneUpdate"}
    assert names["/tf"] == {"foxglove.FrameTransforms"} and names["/cfot/pose/asv2"] == {"foxglove.PoseInFrame"}
    assert names["/cfot/log"] == {"foxglove.Log"} and names["/cfot/negotiation"] == {"cfot.plot.Negotiation"}
    assert names["/cfot/towlines"] == {"cfot.plot.Towlines"} and names["/cfot/agent/1/residuals"] == {"cfot.plot.AgentResiduals"}
    kinds = Counter()
    iterations = {}
    for key, data, _ in exported["samples"]:
        message = decode(data, key)
        kinds[type(message.payload)] += 1
        if isinstance(message.payload, ObjectCommand):
            iterations[message.header.step] = message.payload.iterations
    assert len(per_topic["/cfot/scene"]) == kinds[PlantState] + kinds[CoordinatorPlan]
    assert len(per_topic["/tf"]) == kinds[PlantState]
    assert {row["step"]: row["iterations"] for _, row in per_topic["/cfot/negotiation"]} == iterations
    warnings = [log.message for _, log in per_topic["/cfot/log"] if log.level == 3]  # foxglove.LogLevel WARNING
    assert any("agent/2/prediction" in w for w in warnings) and any("agent/1/command: stale" in w for w in warnings), warnings


def test_a_file_that_is_not_a_recording_is_refused_before_anything_is_written(tmp_path, capsys):
    out = tmp_path / "out.mcap"
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    bare = tmp_path / "bare.mcap"
    with bare.open("wb") as stream:  # an MCAP file, but not a run's: no cfot.scenario
        writer = Writer(stream)
        writer.start()
        writer.finish()
    bad_scenario = tmp_path / "bad.mcap"
    write_recording(bad_scenario, [], [], [], "name = 'x'\ndt = -1.0\n", {})
    for path, named in ((tmp_path / "gone.mcap", "no such file"), (text, "not an MCAP file"), (bare, "cfot.scenario"),
                        (bad_scenario, "cfot.scenario")):
        assert cli.main(["export", str(path), "--foxglove", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("cfot: export: ") and named in err and "\n" not in err, err
        assert not out.exists()
    assert cli.main(["export", str(bare), "--foxglove", str(tmp_path)]) == 2
    assert "is not a file" in capsys.readouterr().err
