"""Round trips through the codec, and the wire format it writes."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from cfot.protocol import keys
from cfot.protocol.codec import decode, encode, message_key, to_wire
from cfot.protocol.errors import InvalidMessage, Reject
from cfot.protocol.messages import (
    AsvPrediction,
    CoordinatorPlan,
    Kind,
    Message,
    PlantState,
    all_kinds,
    with_header,
)
from cfot.protocol.samples import SampleSizes, sample_messages, sample_payloads
from cfot.protocol.schema import DIMENSIONS, SCHEMA_VERSION

MESSAGES = sample_messages()


def test_every_kind_has_a_sample():
    assert set(MESSAGES) == set(Kind) == {info.kind for info in all_kinds()}


@pytest.mark.parametrize("kind", list(Kind), ids=lambda k: k.name)
def test_round_trip_of_every_kind_preserves_every_field(kind):
    message = MESSAGES[kind]
    key = message_key(message)
    decoded = decode(encode(message, key), key)
    assert decoded == message
    assert decoded.header == message.header
    for name in vars(message.payload):
        mine, theirs = getattr(message.payload, name), getattr(decoded.payload, name)
        if isinstance(mine, np.ndarray):
            assert theirs.dtype == np.float64 and theirs.shape == mine.shape
            assert np.array_equal(mine, theirs)  # bit-exact: float64 in, float64 out
            assert not theirs.flags.writeable
        else:
            assert type(theirs) is type(mine) and theirs == mine


@pytest.mark.parametrize("kind", list(Kind), ids=lambda k: k.name)
def test_round_trip_without_key(kind):
    assert decode(encode(MESSAGES[kind])) == MESSAGES[kind]


def test_arrays_are_explicit_little_endian_float64_maps():
    message = MESSAGES[Kind.ASV_PREDICTION]
    raw = msgpack.unpackb(encode(message), raw=False)
    assert raw["schema"] == SCHEMA_VERSION and raw["kind"] == int(Kind.ASV_PREDICTION)
    states = raw["payload"]["states"]
    assert set(states) == {"dtype", "shape", "data"}
    assert states["dtype"] == "<f8" and states["shape"] == [11, 6]
    expected = message.payload.states.astype("<f8").tobytes()
    assert states["data"] == expected and len(expected) == 11 * 6 * 8


def test_wire_map_has_header_fields_at_top_and_payload_nested():
    raw = to_wire(MESSAGES[Kind.STEP_CONTROL])
    assert list(raw) == [
        "schema", "kind", "run", "sender", "step", "iteration", "seq", "sent_at", "payload",
    ]
    assert raw["payload"] == {"action": "iterate"}


def test_big_endian_or_integer_input_arrays_are_stored_as_float64():
    payload = PlantState(
        time=1,  # an int is a valid float
        object_state=np.arange(6, dtype=">i4"),
        asv_states=np.ones((2, 6), dtype=">f8"),
        obstacle_positions=[[1.5, 2.5]],
        done=True,
    )
    assert payload.object_state.dtype == np.dtype("<f8") and isinstance(payload.time, float)
    message = Message.create(payload, run="r", sender="plant", step=0, seq=0)
    assert decode(encode(message)) == message


def test_payload_arrays_are_copies_that_cannot_be_changed():
    source = np.zeros(6)
    payload = PlantState(
        time=0.0, object_state=source, asv_states=np.zeros((1, 6)),
        obstacle_positions=np.zeros((0, 2)), done=False,
    )
    source[0] = 99.0
    assert payload.object_state[0] == 0.0
    with pytest.raises(ValueError):
        payload.object_state[0] = 1.0


def test_sizes_at_their_caps_round_trip_within_the_payload_limit():
    sizes = SampleSizes(
        asvs=DIMENSIONS["N"].maximum, horizon=DIMENSIONS["H"].maximum,
        towlines=DIMENSIONS["M"].maximum, obstacles=DIMENSIONS["Q"].maximum,
    )
    for message in sample_messages(sizes=sizes).values():
        assert decode(encode(message)) == message


def test_empty_optional_dimensions_round_trip():
    sizes = SampleSizes(towlines=0, obstacles=0)
    for message in sample_messages(sizes=sizes).values():
        assert decode(encode(message)) == message


def test_construction_refuses_inconsistent_horizon_naming_the_field():
    payload = sample_payloads()[Kind.ASV_PREDICTION]
    with pytest.raises(InvalidMessage) as caught:
        AsvPrediction(**{**vars(payload), "inputs": np.zeros((9, 3))})
    assert caught.value.reason is Reject.SHAPE_MISMATCH
    assert "payload.inputs" in caught.value.detail and "H = 9" in caught.value.detail


def test_construction_refuses_inconsistent_asv_count():
    payload = sample_payloads()[Kind.COORDINATOR_PLAN]
    with pytest.raises(InvalidMessage) as caught:
        CoordinatorPlan(**{**vars(payload), "tow_forces": np.zeros((2, 10, 3))})
    assert caught.value.reason is Reject.SHAPE_MISMATCH and "N = 2" in caught.value.detail


def test_encode_refuses_a_message_on_another_participants_key():
    message = MESSAGES[Kind.ASV_PREDICTION]  # from agent/2
    with pytest.raises(InvalidMessage) as caught:
        encode(message, keys.agent_prediction_key("run-1", 1))
    assert caught.value.reason is Reject.SENDER_MISMATCH


def test_a_role_cannot_be_the_sender_of_another_roles_kind():
    with pytest.raises(InvalidMessage) as caught:
        with_header(MESSAGES[Kind.PLANT_STATE], sender="agent/1")
    assert caught.value.reason is Reject.KIND_MISMATCH


@pytest.mark.parametrize("kind", list(Kind), ids=lambda k: k.name)
def test_the_quick_path_builds_what_the_full_checks_build(kind):
    # decode() tries schema.quick_build first; it must agree with the constructors' checks.
    from cfot.protocol.messages import Header, kind_info
    from cfot.protocol.schema import quick_build, wire_fields

    raw = msgpack.unpackb(encode(MESSAGES[kind]), raw=False)
    payload_type = kind_info(kind).payload_type
    full_header = Header(**{name: raw[name] for name, _ in wire_fields(Header)})
    full_payload = payload_type(**{name: doc.spec.from_wire(raw["payload"][name], name) for name, doc in wire_fields(payload_type)})
    quick_header = quick_build(Header, raw, "header")
    quick_payload = quick_build(payload_type, raw["payload"], "payload")
    assert quick_header is not None and quick_payload is not None, "a plain sample should take the quick path"
    assert quick_header == full_header and quick_payload == full_payload
    for name, _ in wire_fields(payload_type):
        assert type(getattr(quick_payload, name)) is type(getattr(full_payload, name))


def test_what_the_quick_path_leaves_to_the_full_checks_is_still_accepted():
    # An int where a float is declared, and empty towline arrays (M = 0): valid, if unusual.
    message = MESSAGES[Kind.OBJECT_COMMAND]
    raw = msgpack.unpackb(encode(message), raw=False)
    raw["sent_at"] = 1_700_000_000
    raw["payload"]["step_seconds"] = 0
    for name in ("towline_tension", "towline_span", "towline_angle"):
        raw["payload"][name] = {"dtype": "<f8", "shape": [0], "data": b""}
    decoded = decode(msgpack.packb(raw, use_bin_type=True), message_key(message))
    assert decoded.header.sent_at == 1.7e9 and type(decoded.header.sent_at) is float
    assert decoded.payload.step_seconds == 0.0 and type(decoded.payload.step_seconds) is float
    assert decoded.payload.towline_tension.shape == (0,)
