"""Message faults injected where a participant receives (issue "It keeps towing through a bad network").

Real zenoh sessions on loopback, no mocks: senders publish on one session, receivers
with a fault plan take the samples on another, and the claims are about what the
receiving reader gets, what its inbox refuses, and what its fault log says.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import pytest

from cfot.cli import main
from cfot.protocol import keys
from cfot.protocol.errors import ReceiveTimeout, Reject
from cfot.protocol.faults import Fault, FaultError, FaultPlan, FaultRule, load_rules, parse_delay
from cfot.protocol.loopback import loopback_sessions
from cfot.protocol.messages import AsvPrediction, Kind
from cfot.protocol.participant import Participant
from cfot.protocol.samples import sample_payloads

RUN = "faults-test"
TIMEOUT = 5.0  # s, the bound of every wait that should succeed
QUIET = 0.3  # s, how long nothing more must come once everything sent has


def prediction(asv: int) -> AsvPrediction:
    return dataclasses.replace(sample_payloads()[Kind.ASV_PREDICTION], asv=asv)


def plan(*rules: FaultRule, seed: int = 0) -> FaultPlan:
    return FaultPlan(rules=rules, seed=seed)


def everything(subscription, expected: int) -> list:
    """The messages the subscription gets: ``expected`` of them at most, then nothing for QUIET s."""
    got = []
    while True:
        try:
            got.append(subscription.receive(TIMEOUT if len(got) < expected else QUIET))
        except ReceiveTimeout:
            return got


def publish_all(senders: dict[int, Participant], count: int) -> None:
    """``count`` predictions from each sender (steps 0..count-1), in turns."""
    for sender in senders.values():
        sender.wait_matching(AsvPrediction, TIMEOUT)
    for step in range(count):
        for asv, sender in senders.items():
            sender.publish(prediction(asv), step=step, iteration=1)


def test_drop_one_on_a_link_drops_everything_on_it_and_nothing_else():
    """drop 1.0 from agent/1 to the coordinator: the coordinator hears every prediction of agent/2 and
    none of agent/1's (each counted as an injected drop, not as an inbox refusal); a monitor with the
    same plan hears all of both."""
    rule = FaultRule(Fault(drop=1.0), sender="agent/1", receiver="coordinator", topic="prediction")
    with loopback_sessions(2) as (near, far), \
            Participant(near, RUN, "coordinator", faults=plan(rule)) as coordinator, \
            Participant(near, RUN, "monitor", 1, faults=plan(rule)) as monitor, \
            Participant(far, RUN, "agent", 1) as one, Participant(far, RUN, "agent", 2) as two:
        heard = coordinator.subscribe(keys.prediction_selector(RUN))
        watched = monitor.subscribe(keys.prediction_selector(RUN))
        publish_all({1: one, 2: two}, 20)
        by_coordinator = everything(heard, 20)
        by_monitor = everything(watched, 40)
    assert [m.header.sender for m in by_coordinator] == ["agent/2"] * 20
    assert sorted(m.header.sender for m in by_monitor) == ["agent/1"] * 20 + ["agent/2"] * 20
    assert coordinator.faults.totals() == {"drop": 20, "delay": 0, "duplicate": 0, "reorder": 0}
    assert {e["sender"] for e in coordinator.faults.events} == {"agent/1"}
    assert monitor.faults.totals()["drop"] == 0
    assert heard.inbox.stats().dropped == 0  # lost on the link: the inbox never saw them


def dropped_steps(seed: int, count: int = 60) -> tuple[list[int], list[int]]:
    """The steps of agent/1's predictions that a coordinator with drop 0.3 on them did not get, and its
    log's ordinals (agent/2's last word, not dropped, tells when everything has come)."""
    rule = FaultRule(Fault(drop=0.3), sender="agent/1")
    with loopback_sessions(2) as (near, far), \
            Participant(near, RUN, "coordinator", faults=plan(rule, seed=seed)) as coordinator, \
            Participant(far, RUN, "agent", 1) as one, Participant(far, RUN, "agent", 2) as two:
        heard = coordinator.subscribe(keys.prediction_selector(RUN))
        publish_all({1: one}, count)
        publish_all({2: two}, 1)
        got = set()
        while (message := heard.receive(TIMEOUT)).header.sender == "agent/1":
            got.add(message.header.step)
        got |= {m.header.step for m in everything(heard, 0)}  # none, unless agent/2's word overtook some
    return [k for k in range(count) if k not in got], [e["n"] for e in coordinator.faults.events]


def test_a_seeded_drop_loses_the_same_samples_on_every_run():
    """drop 0.3, seed 7, twice on fresh sessions: the same steps are lost (about 30 % of them), and the
    fault log names them by their ordinal; another seed loses others."""
    first, logged = dropped_steps(7)
    again, _ = dropped_steps(7)
    other, _ = dropped_steps(8)
    assert first == again == logged
    assert 5 <= len(first) <= 35
    assert other != first


def test_a_delay_holds_a_sample_and_releases_it_while_the_reader_waits():
    """delay 0.4 s: a receive() that waits up to 5 s returns the sample no sooner than 0.4 s after it was
    sent, and well before its own timeout (the alarm ends the wait when the sample is due)."""
    with loopback_sessions(2) as (near, far), \
            Participant(near, RUN, "coordinator", faults=plan(FaultRule(Fault(delay=0.4)))) as coordinator, \
            Participant(far, RUN, "agent", 1) as one:
        heard = coordinator.subscribe(keys.prediction_selector(RUN))
        one.wait_matching(AsvPrediction, TIMEOUT)
        sent = time.monotonic()
        one.publish(prediction(1), step=3, iteration=1)
        message = heard.receive(TIMEOUT)
        waited = time.monotonic() - sent
    assert message.header.step == 3
    assert 0.4 <= waited < 1.5, waited
    assert [(e["fault"], e["seconds"]) for e in coordinator.faults.events] == [("delay", 0.4)]


def test_a_delayed_sample_reaches_a_callback_from_the_alarm_not_a_blocked_zenoh_thread():
    """delay 0.3 s on a callback subscription: the callback gets the sample after 0.3 s; meanwhile an
    undelayed sample on another subscription of the same session comes at once."""
    rule = FaultRule(Fault(delay=0.3), topic="prediction")
    got: list[tuple[str, float]] = []
    arrived = threading.Event()
    with loopback_sessions(2) as (near, far), \
            Participant(near, RUN, "coordinator", faults=plan(rule)) as coordinator, \
            Participant(far, RUN, "agent", 1) as one:
        def on_message(message):
            got.append((message.kind.name, time.monotonic()))
            if message.kind is Kind.ASV_PREDICTION:
                arrived.set()

        coordinator.subscribe(keys.prediction_selector(RUN), on_message)
        commands = coordinator.subscribe(keys.agent_command_selector(RUN))
        one.wait_matching(AsvPrediction, TIMEOUT)
        payloads = sample_payloads()
        command = dataclasses.replace(payloads[Kind.ASV_COMMAND], asv=1)
        one.wait_matching(type(command), TIMEOUT)
        sent = time.monotonic()
        one.publish(prediction(1), step=0, iteration=1)
        one.publish(command, step=0)
        commands.receive(TIMEOUT)
        command_after = time.monotonic() - sent
        assert arrived.wait(TIMEOUT)
    (kind, at), = got
    assert kind == "ASV_PREDICTION" and at - sent >= 0.3
    assert command_after < 0.3, "a delayed sample held up the session"


def test_a_duplicate_is_refused_by_the_inbox_as_a_replay():
    """duplicate 1.0: every sample arrives twice; the reader gets each message once, and the inbox
    counts each copy as stale (the replay protection the duplicate exercises)."""
    with loopback_sessions(2) as (near, far), \
            Participant(near, RUN, "coordinator", faults=plan(FaultRule(Fault(duplicate=1.0)))) as coordinator, \
            Participant(far, RUN, "agent", 1) as one:
        heard = coordinator.subscribe(keys.prediction_selector(RUN))
        publish_all({1: one}, 10)
        got = everything(heard, 10)
        stats = heard.inbox.stats()
    assert [m.header.step for m in got] == list(range(10))
    assert stats.accepted == 10 and stats.by_reason == {Reject.STALE: 10}
    assert coordinator.faults.totals()["duplicate"] == 10


def test_reorder_swaps_a_sample_with_the_next():
    """reorder 1.0: each sample is passed by the next one. Between two senders the reader gets them
    swapped (both accepted); on one key the older of a swapped pair comes second and is refused stale."""
    with loopback_sessions(2) as (near, far), \
            Participant(near, RUN, "coordinator", faults=plan(FaultRule(Fault(reorder=1.0)))) as coordinator, \
            Participant(far, RUN, "agent", 1) as one, Participant(far, RUN, "agent", 2) as two:
        heard = coordinator.subscribe(keys.prediction_selector(RUN))
        publish_all({1: one, 2: two}, 2)  # agent/1 step 0, agent/2 step 0, agent/1 step 1, agent/2 step 1
        got = everything(heard, 4)
        assert [(m.header.sender, m.header.step) for m in got] == [("agent/2", 0), ("agent/1", 0), ("agent/2", 1), ("agent/1", 1)]
        same_key = coordinator.subscribe(keys.agent_prediction_key(RUN, 1))
        publish_all({1: one}, 2)  # steps 0, 1 again, newer seq
        got = everything(same_key, 1)
    assert [m.header.step for m in got] == [1]
    assert same_key.inbox.stats().by_reason == {Reject.STALE: 1}


def test_a_rule_applies_only_in_its_window_of_simulated_time():
    """drop 1.0 in [10, 20) s: samples before 10 s and from 20 s on arrive, those in between do not."""
    rule = FaultRule(Fault(drop=1.0), start=10.0, until=20.0)
    with loopback_sessions(2) as (near, far), \
            Participant(near, RUN, "coordinator", faults=plan(rule)) as coordinator, \
            Participant(far, RUN, "agent", 1) as one:
        heard = coordinator.subscribe(keys.prediction_selector(RUN))
        one.wait_matching(AsvPrediction, TIMEOUT)
        steps = []
        for t in (0.0, 9.0, 10.0, 15.0, 19.0, 20.0, 25.0):
            coordinator.set_time(t)
            one.publish(prediction(1), step=int(t), iteration=1)
            try:
                steps.append(heard.receive(QUIET).header.step)
            except ReceiveTimeout:
                pass
    assert steps == [0, 9, 20, 25]
    assert [e["t"] for e in coordinator.faults.events] == [10.0, 15.0, 19.0]


def test_a_faults_file_reads_into_rules(tmp_path):
    path = tmp_path / "link.toml"
    path.write_text(
        '[[rule]]\nsender = "agent/*"\nreceiver = "coordinator"\ntopic = "prediction"\nfrom = 20.0\nuntil = 40.0\ndrop = 0.5\ndelay = "0.1:0.05"\n'
        "[[rule]]\nreorder = 0.2\n"
    )
    first, second = load_rules(path)
    assert first == FaultRule(Fault(drop=0.5, delay=0.1, jitter=0.05), sender="agent/*", receiver="coordinator", topic="prediction", start=20.0, until=40.0)
    assert second == FaultRule(Fault(reorder=0.2))
    assert parse_delay("0.25") == (0.25, 0.0)
    assert not math.isinf(first.until)


BAD_FILES = [
    ("unknown key", "[[rule]]\ndrop = 0.1\ncolour = 1\n", "rule[0].colour: unknown key; valid keys are sender, receiver, topic"),
    ("probability above one", "[[rule]]\ndrop = 1.5\n", "rule[0].drop: expected a probability in [0, 1]"),
    ("delay text", '[[rule]]\ndelay = "soon"\n', "rule[0].delay: expected SECONDS or SECONDS:JITTER"),
    ("empty window", "[[rule]]\ndrop = 0.1\nfrom = 5.0\nuntil = 5.0\n", "rule[0].until: the window [from, until) is empty"),
    ("no fault", '[[rule]]\nsender = "plant"\n', "rule[0]: no fault"),
    ("pattern not a string", "[[rule]]\ndrop = 0.1\nsender = 3\n", "rule[0].sender: expected a non-empty pattern string"),
    ("second rule", "[[rule]]\ndrop = 0.1\n[[rule]]\nreorder = -1\n", "rule[1].reorder: expected a probability"),
    ("top-level key", "seed = 3\n", "seed: unknown key"),
    ("not TOML", "[[rule]\n", "TOML syntax error"),
]


@pytest.mark.parametrize("text,named", [(t, n) for _, t, n in BAD_FILES], ids=[i for i, _, _ in BAD_FILES])
def test_a_bad_faults_file_is_refused_in_one_line_naming_the_file_and_the_key(tmp_path, capsys, text, named):
    path = tmp_path / "link.toml"
    path.write_text(text)
    with pytest.raises(FaultError, match="link.toml"):
        load_rules(path)
    out = tmp_path / "out"
    for argv in (["run", "--faults", str(path), "--out", str(out)], ["agent", "--id", "1", "--faults", str(path)]):
        assert main(argv) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"cfot: {path}: ") and named in lines[0], lines
    assert not out.exists(), "something was created"


@pytest.mark.parametrize("flag,value", [("--drop", "1.5"), ("--duplicate", "-0.1"), ("--reorder", "x"), ("--delay", "0.1:-1"), ("--delay", "a:b"), ("--seed", "one")])
def test_a_bad_fault_flag_is_refused_in_one_line_naming_it(capsys, flag, value):
    assert main(["run", flag, value]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cfot: run: ") and flag in lines[0], lines


def test_a_subscription_learns_its_links_latency_from_what_it_reads_even_too_late():
    """delay 0.25 s on every sample: the subscription's latency estimate comes to 0.25 s (the median of what it
    read), from samples a reader with a shorter wait gave up on too, so that a wait can add it to its deadline."""
    with loopback_sessions(2) as (near, far), \
            Participant(near, RUN, "coordinator", faults=plan(FaultRule(Fault(delay=0.25)))) as coordinator, \
            Participant(far, RUN, "agent", 1) as one:
        heard = coordinator.subscribe(keys.prediction_selector(RUN))
        one.wait_matching(AsvPrediction, TIMEOUT)
        assert heard.latency.estimate() == 0.0  # nothing read yet
        one.publish(prediction(1), step=0, iteration=1)
        with pytest.raises(ReceiveTimeout):
            heard.receive(0.05)  # a deadline shorter than the link: it is given up on
        time.sleep(0.3)
        for step in (1, 2):
            one.publish(prediction(1), step=step, iteration=1)
        got = everything(heard, 3)
        # The late sample of step 0 is read (and measured) before the others.
        assert [m.header.step for m in got] == [0, 1, 2]
        assert 0.25 <= heard.latency.estimate() < 0.25 + 0.3 + 0.2


def test_the_latency_estimate_is_a_median_of_bounded_samples():
    from cfot.protocol.latency import MAX_SAMPLE, LinkLatency

    latency = LinkLatency(window=5)
    for lag in (0.1, 0.1, 0.1, 5000.0, -3.0):  # a forged sent_at far in the past, a skewed clock ahead
        latency.add(100.0 - lag, 100.0)
    assert latency.estimate() == pytest.approx(0.1) and len(latency) == 5
    for _ in range(5):
        latency.add(0.0, 1e9)
    assert latency.estimate() == MAX_SAMPLE  # the window moved on; each sample bounded
    latency.add(math.nan, 1.0)
    assert len(latency) == 5
    with pytest.raises(ValueError, match="at least one"):
        LinkLatency(window=0)
