"""Each way a received message can be wrong is refused with its own reason.

The bad bytes are built by hand (msgpack of literal maps), not through the codec, so
these tests also pin the wire format down.
"""

from __future__ import annotations

import copy
import math

import msgpack
import numpy as np
import pytest

import cfot.protocol.codec as codec
from cfot.protocol.codec import decode
from cfot.protocol.errors import Reject, RejectedMessage
from cfot.protocol.schema import MAX_PAYLOAD_BYTES, SCHEMA_VERSION

RUN = "run-1"
STATE_KEY = f"cfot/{RUN}/plant/state"
PREDICTION_KEY = f"cfot/{RUN}/agent/2/prediction"
PLAN_KEY = f"cfot/{RUN}/coordinator/plan"
HEARTBEAT_KEY = f"cfot/{RUN}/agent/2/heartbeat"


def array(values) -> dict:
    values = np.asarray(values, dtype="<f8")
    return {"dtype": "<f8", "shape": list(values.shape), "data": values.tobytes()}


def header(kind: int, sender: str) -> dict:
    return {
        "schema": SCHEMA_VERSION, "kind": kind, "run": RUN, "sender": sender,
        "step": 3, "iteration": 1, "seq": 7, "sent_at": 1.7e9,
    }


def plant_state() -> dict:
    return {
        **header(1, "plant"),
        "payload": {
            "time": 3.0,
            "object_state": array(np.arange(6.0)),
            "asv_states": array(np.ones((3, 6))),
            "obstacle_positions": array(np.zeros((1, 2))),
            "done": False,
        },
    }


def prediction(horizon: int = 4) -> dict:
    return {
        **header(2, "agent/2"),
        "payload": {
            "asv": 2,
            "states": array(np.zeros((horizon + 1, 6))),
            "inputs": array(np.zeros((horizon, 3))),
            "dual": array(np.zeros((horizon, 3))),
            "primal_residual": 0.5, "dual_residual": 0.25,
            "primal_tolerance": 0.01, "dual_tolerance": 0.01,
            "converged": False,
        },
    }


def plan(asvs: int = 3, horizon: int = 4) -> dict:
    return {
        **header(3, "coordinator"),
        "payload": {
            "object_states": array(np.zeros((horizon + 1, 6))),
            "expected": array(np.zeros((asvs, horizon, 3))),
            "tow_forces": array(np.zeros((asvs, horizon, 3))),
            "formation_offsets": array(np.zeros((asvs, horizon, 2))),
            "stop": False,
        },
    }


def heartbeat(status: str = "running") -> dict:
    return {**header(7, "agent/2"), "payload": {"role": "agent", "status": status}}


def pack(message: dict) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


def edit(message: dict, path: str, value=None, *, delete: bool = False) -> dict:
    """A copy of ``message`` with ``path`` ("payload.states.shape") set or deleted."""
    message = copy.deepcopy(message)
    *parents, last = path.split(".")
    target = message
    for name in parents:
        target = target[name]
    if delete:
        del target[last]
    else:
        target[last] = value
    return message


def refused(data: bytes, key: str | None) -> RejectedMessage:
    with pytest.raises(RejectedMessage) as caught:
        decode(data, key)
    return caught.value


def test_the_hand_built_messages_are_valid():
    for message, key in (
        (plant_state(), STATE_KEY), (prediction(), PREDICTION_KEY),
        (plan(), PLAN_KEY), (heartbeat(), HEARTBEAT_KEY),
    ):
        assert decode(pack(message), key).header.seq == 7


CASES: dict[Reject, list[tuple[str, bytes, str | None]]] = {
    Reject.TOO_LARGE: [
        ("payload over 1 MiB", b"\x00" * (MAX_PAYLOAD_BYTES + 1), STATE_KEY),
        ("horizon over its cap", pack(prediction(horizon=65)), PREDICTION_KEY),
        ("more ASVs than 16", pack(plan(asvs=17)), PLAN_KEY),
        ("status string too long", pack(heartbeat("x" * 300)), HEARTBEAT_KEY),
        ("string over the msgpack bound", pack(heartbeat("x" * 5000)), HEARTBEAT_KEY),
        ("array with too many elements", pack(edit(plant_state(), "payload.asv_states",
            {"dtype": "<f8", "shape": [100000, 6], "data": b""})), STATE_KEY),
        ("list over the msgpack bound", pack(edit(plant_state(), "payload.done",
            list(range(100)))), STATE_KEY),
    ],
    Reject.NOT_MSGPACK: [
        ("reserved byte 0xc1", b"\xc1", STATE_KEY),
        ("truncated", pack(plant_state())[:-5], STATE_KEY),
        ("trailing bytes", pack(plant_state()) + b"\x00", STATE_KEY),
        ("empty", b"", STATE_KEY),
        ("invalid UTF-8 string", b"\xa2\xff\xfe", STATE_KEY),
    ],
    Reject.NOT_A_MAP: [
        ("a list", pack([1, 2, 3]), STATE_KEY),
        ("an int", pack(5), STATE_KEY),
        ("payload is a list", pack(edit(plant_state(), "payload", [1])), STATE_KEY),
    ],
    Reject.MISSING_FIELD: [
        ("no seq", pack(edit(plant_state(), "seq", delete=True)), STATE_KEY),
        ("no schema", pack(edit(plant_state(), "schema", delete=True)), STATE_KEY),
        ("no payload", pack(edit(plant_state(), "payload", delete=True)), STATE_KEY),
        ("no payload.done", pack(edit(plant_state(), "payload.done", delete=True)), STATE_KEY),
        ("array without data",
            pack(edit(plant_state(), "payload.object_state.data", delete=True)), STATE_KEY),
    ],
    Reject.UNKNOWN_FIELD: [
        ("extra header field", pack(edit(plant_state(), "priority", 1)), STATE_KEY),
        ("extra payload field", pack(edit(plant_state(), "payload.wind", 3.0)), STATE_KEY),
        ("non-string key", pack(edit(plant_state(), "payload.7", 3.0) | {7: 1}), STATE_KEY),
        ("extra array key",
            pack(edit(plant_state(), "payload.object_state.order", "C")), STATE_KEY),
    ],
    Reject.WRONG_SCHEMA: [
        ("the next version", pack(edit(plant_state(), "schema", SCHEMA_VERSION + 1)), STATE_KEY),
        ("version 0", pack(edit(plant_state(), "schema", 0)), STATE_KEY),
    ],
    Reject.UNKNOWN_KIND: [
        ("kind 99", pack(edit(plant_state(), "kind", 99)), STATE_KEY),
        ("kind 0", pack(edit(plant_state(), "kind", 0)), STATE_KEY),
    ],
    Reject.WRONG_TYPE: [
        ("step as a string", pack(edit(plant_state(), "step", "3")), STATE_KEY),
        ("schema as a float", pack(edit(plant_state(), "schema", float(SCHEMA_VERSION))), STATE_KEY),
        ("time as a string", pack(edit(plant_state(), "payload.time", "now")), STATE_KEY),
        ("done as 1", pack(edit(plant_state(), "payload.done", 1)), STATE_KEY),
        ("seq as a bool", pack(edit(plant_state(), "seq", True)), STATE_KEY),
        ("array as a list",
            pack(edit(plant_state(), "payload.object_state", [0.0] * 6)), STATE_KEY),
        ("array data as a string",
            pack(edit(plant_state(), "payload.object_state.data", "abc")), STATE_KEY),
        ("array shape with a negative size",
            pack(edit(plant_state(), "payload.object_state.shape", [-6])), STATE_KEY),
    ],
    Reject.BAD_DTYPE: [
        ("float32", pack(edit(plant_state(), "payload.object_state",
            {"dtype": "<f4", "shape": [6], "data": np.zeros(6, "<f4").tobytes()})), STATE_KEY),
        ("big-endian float64", pack(edit(plant_state(), "payload.object_state",
            {"dtype": ">f8", "shape": [6], "data": np.zeros(6, ">f8").tobytes()})), STATE_KEY),
        ("int64", pack(edit(plant_state(), "payload.object_state",
            {"dtype": "<i8", "shape": [6], "data": np.zeros(6, "<i8").tobytes()})), STATE_KEY),
    ],
    Reject.SHAPE_MISMATCH: [
        ("object_state of 5", pack(edit(plant_state(), "payload.object_state",
            array(np.zeros(5)))), STATE_KEY),
        ("wrong rank", pack(edit(plant_state(), "payload.asv_states",
            array(np.zeros(18)))), STATE_KEY),
        ("data shorter than the shape", pack(edit(plant_state(), "payload.object_state.data",
            np.zeros(5).tobytes())), STATE_KEY),
        ("H disagrees between states and inputs", pack(edit(prediction(horizon=4),
            "payload.inputs", array(np.zeros((5, 3))))), PREDICTION_KEY),
        ("N disagrees between a plan's arrays", pack(edit(plan(asvs=3),
            "payload.tow_forces", array(np.zeros((2, 4, 3))))), PLAN_KEY),
        ("no ASV at all", pack(plan(asvs=0)), PLAN_KEY),
    ],
    Reject.NON_FINITE: [
        ("NaN in an array", pack(edit(plant_state(), "payload.object_state",
            array([0.0, math.nan, 0.0, 0.0, 0.0, 0.0]))), STATE_KEY),
        ("infinite time", pack(edit(plant_state(), "payload.time", math.inf)), STATE_KEY),
        ("NaN sent_at", pack(edit(plant_state(), "sent_at", math.nan)), STATE_KEY),
    ],
    Reject.NEGATIVE: [
        ("step -1", pack(edit(plant_state(), "step", -1)), STATE_KEY),
        ("seq -1", pack(edit(plant_state(), "seq", -1)), STATE_KEY),
        ("iteration -1", pack(edit(plant_state(), "iteration", -1)), STATE_KEY),
        ("negative residual", pack(edit(prediction(), "payload.primal_residual", -0.1)),
            PREDICTION_KEY),
    ],
    Reject.BAD_VALUE: [
        ("run id with a space", pack(edit(plant_state(), "run", "run 1")), None),
        ("sender agent/17", pack(edit(prediction(), "sender", "agent/17")), None),
        ("sender nobody", pack(edit(plant_state(), "sender", "nobody")), None),
        ("asv 0", pack(edit(prediction(), "payload.asv", 0)), None),
        ("heartbeat role not a role", pack(edit(heartbeat(), "payload.role", "boss")),
            HEARTBEAT_KEY),
        ("unknown step action", pack({**header(6, "coordinator"),
            "payload": {"action": "pause"}}), f"cfot/{RUN}/coordinator/control"),
    ],
    Reject.BAD_KEY: [
        ("misspelt topic", pack(plant_state()), f"cfot/{RUN}/plant/stat"),
        ("a liveliness key", pack(plant_state()), f"cfot/{RUN}/alive/plant"),
        ("a wildcard", pack(plant_state()), f"cfot/{RUN}/*/state"),
    ],
    Reject.RUN_MISMATCH: [
        ("another run's key", pack(plant_state()), "cfot/run-2/plant/state"),
    ],
    Reject.SENDER_MISMATCH: [
        ("agent/2 on agent/1's key", pack(prediction()), f"cfot/{RUN}/agent/1/prediction"),
        ("plant on agent/2's key", pack(edit(edit(prediction(), "sender", "plant"),
            "kind", 1)), PREDICTION_KEY),
        ("asv 3 from agent/2", pack(edit(prediction(), "payload.asv", 3)), PREDICTION_KEY),
        ("heartbeat role plant from agent/2", pack(edit(heartbeat(), "payload.role", "plant")),
            HEARTBEAT_KEY),
    ],
    Reject.KIND_MISMATCH: [
        ("a plan on the prediction topic", pack(edit(plan(), "sender", "agent/2")),
            PREDICTION_KEY),
        ("a command kind on the prediction topic",
            pack({**header(4, "agent/2"), "payload": {"asv": 2, "tau": array(np.zeros(3)),
                  "tow": array(np.zeros(3))}}), PREDICTION_KEY),
        ("plant state from an agent (no key)", pack(edit(plant_state(), "sender", "agent/1")),
            None),
    ],
}

INBOX_ONLY = {Reject.STALE, Reject.SEQ_AHEAD, Reject.OVERFLOW, Reject.INTERNAL}  # tested in the inbox tests
PLANT_ONLY = {Reject.OVER_LIMITS}  # tested in tests/test_plant_limits.py and tests/test_forged.py


def test_every_reason_has_cases():
    assert set(CASES) | INBOX_ONLY | PLANT_ONLY == set(Reject)


@pytest.mark.parametrize(
    "reason, data, key",
    [pytest.param(r, d, k, id=f"{r.value}: {name}") for r, cases in CASES.items()
     for name, d, k in cases],
)
def test_bad_message_is_refused_with_its_reason(reason, data, key):
    error = refused(data, key)
    assert error.reason is reason, error.detail
    assert error.detail  # says what was found


def test_wrong_schema_names_the_version_and_the_sender():
    error = refused(pack(edit(prediction(), "schema", SCHEMA_VERSION + 1)), PREDICTION_KEY)
    assert str(SCHEMA_VERSION + 1) in error.detail and "agent/2" in error.detail


def test_spoofed_sender_is_refused_before_its_payload_is_read():
    # The payload is broken too, but the key check comes first.
    spoofed = edit(prediction(), "payload.states", "garbage")
    error = refused(pack(spoofed), f"cfot/{RUN}/agent/5/prediction")
    assert error.reason is Reject.SENDER_MISMATCH


def test_shape_mismatch_detail_names_both_fields():
    data = pack(edit(prediction(horizon=4), "payload.dual", array(np.zeros((6, 3)))))
    error = refused(data, PREDICTION_KEY)
    assert "payload.dual" in error.detail and "payload.states" in error.detail


def test_unexpected_failure_inside_the_validator_is_an_internal_rejection(monkeypatch):
    def broken(_payload):
        raise KeyError("bug")

    monkeypatch.setattr(codec, "_unpack", broken)
    error = refused(pack(plant_state()), STATE_KEY)
    assert error.reason is Reject.INTERNAL and "KeyError" in error.detail
