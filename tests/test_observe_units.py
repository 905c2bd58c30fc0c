"""The monitor's and the recorder's parts without a run: the JSON Schemas against the decoder,
the account of what came (messages lost, refusals, latency), the live view, and the refusal of
bad input before anything opens (issue 13)."""

from __future__ import annotations

import copy
import io
import json

import jsonschema
import msgpack
import pytest
from mcap.writer import Writer
from rich.console import Console

from cfot.cli import main
from cfot.monitor_view import render
from cfot.protocol.codec import decode, encode, to_wire
from cfot.protocol.errors import RejectedMessage
from cfot.protocol.json_schema import LIVELINESS_SCHEMA, REFUSED_SCHEMA, all_schemas, json_view, kind_schema, schema_name
from cfot.protocol.messages import Kind, Message, header_fields, payload_fields
from cfot.protocol.samples import sample_messages
from cfot.protocol.schema import Array, Bool, Exactly, Float, Int, IntChoice, Str
from cfot.traffic import Traffic, gaps_between

SAMPLES = sample_messages()
KEYS = {
    Kind.PLANT_STATE: "cfot/run-1/plant/state", Kind.ASV_PREDICTION: "cfot/run-1/agent/2/prediction",
    Kind.COORDINATOR_PLAN: "cfot/run-1/coordinator/plan", Kind.ASV_COMMAND: "cfot/run-1/agent/2/command",
    Kind.OBJECT_COMMAND: "cfot/run-1/coordinator/command", Kind.STEP_CONTROL: "cfot/run-1/coordinator/control",
    Kind.HEARTBEAT: "cfot/run-1/agent/2/heartbeat",
}


def _validator(kind: Kind) -> jsonschema.Draft202012Validator:
    return jsonschema.Draft202012Validator(kind_schema(kind))


def test_every_schema_is_a_json_schema_named_after_its_kind_and_every_sample_validates():
    for kind, schema in all_schemas().items():
        jsonschema.Draft202012Validator.check_schema(schema)
        assert schema["title"] == schema_name(kind) == f"cfot.{type(SAMPLES[kind].payload).__name__}"
        _validator(kind).validate(json_view(msgpack.unpackb(encode(SAMPLES[kind]))))
    for schema in (LIVELINESS_SCHEMA, REFUSED_SCHEMA):
        jsonschema.Draft202012Validator.check_schema(schema)


def _wrong(spec):
    """A value of the wrong JSON type for a field of ``spec``."""
    if isinstance(spec, (Int, Exactly, IntChoice, Float, Bool, Array)):
        return "a string"
    if isinstance(spec, Str):
        return 7
    raise AssertionError(spec)


def _refused_by_both(kind: Kind, raw: dict) -> None:
    with pytest.raises(RejectedMessage):
        decode(msgpack.packb(raw), KEYS[kind])
    assert not _validator(kind).is_valid(json_view(raw)), raw


@pytest.mark.parametrize("kind", list(Kind), ids=[k.name for k in Kind])
def test_what_the_decoder_refuses_for_a_field_of_the_wrong_type_a_missing_or_an_unknown_field_the_schema_refuses(kind):
    good = to_wire(SAMPLES[kind])
    for name, spec in header_fields():
        raw = copy.deepcopy(good)
        raw[name] = _wrong(spec)
        _refused_by_both(kind, raw)
    for name, spec in payload_fields(kind):
        raw = copy.deepcopy(good)
        raw["payload"][name] = _wrong(spec)
        _refused_by_both(kind, raw)
        raw = copy.deepcopy(good)
        del raw["payload"][name]
        _refused_by_both(kind, raw)
        if isinstance(spec, Array):
            raw = copy.deepcopy(good)
            raw["payload"][name]["dtype"] = "<f4"
            _refused_by_both(kind, raw)
            raw = copy.deepcopy(good)
            raw["payload"][name]["shape"] = raw["payload"][name]["shape"] + [1]
            _refused_by_both(kind, raw)
    raw = copy.deepcopy(good)
    raw["payload"]["surplus"] = 1
    _refused_by_both(kind, raw)
    raw = copy.deepcopy(good)
    raw["schema"] += 1
    _refused_by_both(kind, raw)


def _message(kind: Kind, step: int, iteration: int, sent_at: float = 100.0, seq: int = 1) -> Message:
    sample = SAMPLES[kind]
    return Message.create(sample.payload, run="run-1", sender=sample.header.sender, step=step, iteration=iteration, seq=seq, sent_at=sent_at)


def test_messages_lost_are_counted_from_the_negotiations_numbering_and_a_repeat_is_none():
    assert [gaps_between("state", last, now) for last, now in (((4, 0), (5, 0)), ((4, 0), (7, 0)), ((7, 0), (7, 0)), ((7, 0), (3, 0)))] == [0, 2, 0, 0]
    assert gaps_between("plan", (2, 1), (2, 2)) == 0 and gaps_between("plan", (2, 1), (2, 4)) == 2
    assert gaps_between("plan", (2, 3), (3, 0)) == 0 and gaps_between("plan", (2, 3), (3, 2)) == 2  # iterations 0 and 1 of step 3
    assert gaps_between("prediction", (2, 3), (3, 1)) == 0 and gaps_between("prediction", (2, 3), (5, 1)) == 2  # steps 3 and 4: one at least each
    traffic = Traffic("run-1")
    came = [(0, 0), (0, 1), (1, 0), (1, 2), (3, 1), (3, 1)]  # lost: (1, 1); step 2; (3, 0)
    for n, (step, iteration) in enumerate(came):
        message = _message(Kind.COORDINATOR_PLAN, step, iteration, seq=n + 1)
        traffic.message(KEYS[Kind.COORDINATOR_PLAN], encode(message), 100_010_000_000 + n, message)
    entry = traffic.snapshot()["keys"][KEYS[Kind.COORDINATOR_PLAN]]
    assert entry["gaps"] == 3 and entry["count"] == 6
    assert entry["latency_ms"]["median"] == pytest.approx(10.0, abs=1e-3)  # received 10 ms after its sent_at


def test_refusals_are_counted_by_key_and_reason_and_the_negotiation_by_step():
    traffic = Traffic("run-1")
    traffic.message("cfot/run-1/plant/state", b"\xc1", 1, None, "not_msgpack")
    traffic.message("cfot/run-1/plant/state", b"\xc1", 2, None, "not_msgpack")
    traffic.message("cfot/run-1/plant/weather", b"{}", 3, None, "bad_key")
    command = _message(Kind.OBJECT_COMMAND, 4, 2)
    traffic.message(KEYS[Kind.OBJECT_COMMAND], encode(command), 100_000_000_000, command)
    traffic.liveliness("cfot/run-1/alive/coordinator", True, 5)
    snapshot = traffic.snapshot()
    assert snapshot["refused"] == {"total": 3, "by_reason": {"bad_key": 1, "not_msgpack": 2}}
    assert snapshot["keys"]["cfot/run-1/plant/state"]["refused"] == {"not_msgpack": 2}
    payload = command.payload
    assert snapshot["steps"]["step"] == [4] and snapshot["steps"]["iterations"] == [payload.iterations]
    assert snapshot["steps"]["primal_residual"] == [payload.primal_residuals[-1]]
    assert snapshot["participants"]["coordinator"]["alive"] and snapshot["participants"]["coordinator"]["messages"] == 1
    json.dumps(snapshot)
    text = io.StringIO()
    Console(file=text, width=200).print(render(snapshot))
    shown = text.getvalue()
    assert "coordinator/command" in shown and "not_msgpack 2" in shown and "coordinator" in shown and "ADMM iterations" in shown


def _write(path, metadata: dict[str, dict[str, str]]) -> None:
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start()
        for name, data in metadata.items():
            writer.add_metadata(name, data)
        writer.finish()


BAD = [
    (["replay", "{file}"], "not a readable MCAP"),
    (["inspect", "{missing}"], "no such file"),
    (["replay", "{bare}"], "cfot.scenario"),
    (["replay", "{nosettings}"], "cfot.settings"),
    (["run", "--record", "{dir}"], "--record"),
    (["run", "--record", "{dir}/run.txt"], ".mcap"),
    (["run", "--listen", "nonsense"], "--listen"),
    (["run", "--listen", "tcp/127.0.0.1:99999"], "99999"),
    (["run", "--secure", "{dir}", "--listen", "tls/127.0.0.1:7447"], "--router"),
    (["monitor", "--connect", "nonsense"], "--connect"),
    (["monitor", "--duration", "0"], "--duration"),
    (["record", "{dir}/run.txt"], ".mcap"),
    (["record", "{dir}/no-such-dir/run.mcap"], "not a directory"),
]


@pytest.mark.parametrize("argv,named", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_input_is_one_line_naming_it_before_anything_opens(argv, named, tmp_path, capsys, nothing_starts):
    (tmp_path / "a-file").write_bytes(b"not an MCAP file")
    _write(tmp_path / "bare.mcap", {})
    _write(tmp_path / "nosettings.mcap", {"cfot.scenario": {"toml": "name = 'x'"}})
    paths = {"file": tmp_path / "a-file", "missing": tmp_path / "missing.mcap", "bare": tmp_path / "bare.mcap",
             "nosettings": tmp_path / "nosettings.mcap", "dir": tmp_path}
    argv = [a.format(**paths) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cfot: ") and "\n" not in err and named in err, err
