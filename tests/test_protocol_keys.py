"""Keys build and parse back; malformed keys, run ids and senders are refused.

Selectors are checked with zenoh's own key-expression matching.
"""

from __future__ import annotations

import pytest
import zenoh

from cfot.protocol import keys
from cfot.protocol.errors import KeyFormatError
from cfot.protocol.keys import KeyParts, parse_key, parse_sender

RUN = "run_7-b"


def every_key() -> list[tuple[str, KeyParts]]:
    built = [
        (keys.plant_state_key(RUN), KeyParts(RUN, "plant", None, "state")),
        (keys.coordinator_plan_key(RUN), KeyParts(RUN, "coordinator", None, "plan")),
        (keys.coordinator_command_key(RUN), KeyParts(RUN, "coordinator", None, "command")),
        (keys.coordinator_control_key(RUN), KeyParts(RUN, "coordinator", None, "control")),
    ]
    for i in (1, 9, keys.MAX_ASVS):
        built += [
            (keys.agent_prediction_key(RUN, i), KeyParts(RUN, "agent", i, "prediction")),
            (keys.agent_command_key(RUN, i), KeyParts(RUN, "agent", i, "command")),
        ]
    for role, index in (("plant", None), ("coordinator", None), ("agent", 3), ("monitor", 64)):
        built += [
            (keys.heartbeat_key(RUN, role, index), KeyParts(RUN, role, index, "heartbeat")),
            (keys.alive_key(RUN, role, index), KeyParts(RUN, role, index, "alive")),
        ]
    return built


@pytest.mark.parametrize("key, parts", every_key(), ids=lambda v: str(v))
def test_keys_parse_back_to_what_built_them(key, parts):
    assert parse_key(key) == parts
    assert keys.key_of(parts) == key
    run, role, index, topic = parse_key(key)  # a plain tuple too
    assert (run, role, index, topic) == tuple(parts)
    zenoh.KeyExpr(key)  # and zenoh takes it as a canonical key expression


def test_keys_have_the_documented_shapes():
    assert keys.plant_state_key("r") == "cfot/r/plant/state"
    assert keys.agent_prediction_key("r", 3) == "cfot/r/agent/3/prediction"
    assert keys.agent_command_key("r", 3) == "cfot/r/agent/3/command"
    assert keys.coordinator_plan_key("r") == "cfot/r/coordinator/plan"
    assert keys.coordinator_command_key("r") == "cfot/r/coordinator/command"
    assert keys.coordinator_control_key("r") == "cfot/r/coordinator/control"
    assert keys.heartbeat_key("r", "agent", 2) == "cfot/r/agent/2/heartbeat"
    assert keys.heartbeat_key("r", "plant") == "cfot/r/plant/heartbeat"
    assert keys.alive_key("r", "agent", 2) == "cfot/r/alive/agent/2"


@pytest.mark.parametrize(
    "selector, matches, misses",
    [
        (keys.prediction_selector(RUN),
         [keys.agent_prediction_key(RUN, 1), keys.agent_prediction_key(RUN, 16)],
         [keys.agent_command_key(RUN, 1), keys.agent_prediction_key("other", 1)]),
        (keys.agent_command_selector(RUN),
         [keys.agent_command_key(RUN, 4)],
         [keys.coordinator_command_key(RUN), keys.agent_prediction_key(RUN, 4)]),
        (keys.heartbeat_selector(RUN),
         [keys.heartbeat_key(RUN, "plant"), keys.heartbeat_key(RUN, "agent", 5)],
         [keys.plant_state_key(RUN)]),
        (keys.alive_selector(RUN),
         [keys.alive_key(RUN, "coordinator"), keys.alive_key(RUN, "agent", 2)],
         [keys.heartbeat_key(RUN, "agent", 2), keys.alive_key("other", "plant")]),
        (keys.run_selector(RUN),
         [key for key, _ in every_key()],
         [keys.plant_state_key("other")]),
    ],
)
def test_selectors_match_exactly_their_keys(selector, matches, misses):
    expression = zenoh.KeyExpr(selector)
    for key in matches:
        assert expression.intersects(key), key
    for key in misses:
        assert not expression.intersects(key), key


MALFORMED = [
    "", "cfot", "cfot/r", "cfot/r/plant", "cfot/r/plant/", "cfot//plant/state",
    "other/r/plant/state", "CFOT/r/plant/state", "cfot/r/plant/prediction",
    "cfot/r/plant/1/state", "cfot/r/agent/prediction", "cfot/r/agent/0/prediction",
    "cfot/r/agent/17/prediction", "cfot/r/agent/01/prediction", "cfot/r/agent/+1/prediction",
    "cfot/r/agent/-1/prediction", "cfot/r/agent/1.0/prediction", "cfot/r/agent/1/state",
    "cfot/r/agent/1/prediction/extra", "cfot/r/coordinator/plan/1", "cfot/r/monitor/heartbeat",
    "cfot/r/monitor/65/heartbeat", "cfot/r/monitor/1/state", "cfot/r/*/state",
    "cfot/*/plant/state", "cfot/**", "cfot/bad run/plant/state", "cfot/r$/plant/state",
    "cfot/" + "a" * 65 + "/plant/state", "cfot/r/alive", "cfot/r/alive/agent",
    "cfot/r/alive/plant/heartbeat", "cfot/r/alive/agent/2/x", "cfot/r/boss/state",
    "cfot/r/plant/state ", " cfot/r/plant/state",
]


@pytest.mark.parametrize("key", MALFORMED)
def test_malformed_keys_are_refused(key):
    with pytest.raises(KeyFormatError):
        parse_key(key)


def test_non_string_key_is_refused():
    with pytest.raises(KeyFormatError):
        parse_key(None)  # type: ignore[arg-type]


@pytest.mark.parametrize("run", ["", "a b", "a/b", "a*", "é", "x" * 65, None])
def test_bad_run_ids_are_refused_by_every_builder(run):
    for build in (keys.plant_state_key, keys.coordinator_plan_key, keys.run_selector,
                  keys.prediction_selector, keys.alive_selector):
        with pytest.raises(KeyFormatError):
            build(run)


@pytest.mark.parametrize("index", [0, 17, -1, None, 1.0, True, "3"])
def test_bad_agent_indices_are_refused(index):
    with pytest.raises(KeyFormatError):
        keys.agent_prediction_key(RUN, index)


def test_singletons_take_no_index_and_roles_publish_only_their_topics():
    with pytest.raises(KeyFormatError):
        keys.heartbeat_key(RUN, "plant", 1)
    with pytest.raises(KeyFormatError):
        keys.topic_key(RUN, "agent", 1, "plan")
    with pytest.raises(KeyFormatError):
        keys.topic_key(RUN, "monitor", 1, "command")


def test_senders_parse_and_refuse():
    assert parse_sender("plant") == ("plant", None)
    assert parse_sender("agent/16") == ("agent", 16)
    assert parse_sender("monitor/1") == ("monitor", 1)
    for bad in ("agent", "agent/", "agent/0", "agent/017", "plant/1", "Plant", "agent/1/x", ""):
        with pytest.raises(KeyFormatError):
            parse_sender(bad)


def test_the_role_enum_and_the_key_roles_agree():
    from cfot.protocol.messages import Role

    assert tuple(r.value for r in Role) == keys.ROLES
    assert set(keys.TOPICS) == set(keys.ROLES)
