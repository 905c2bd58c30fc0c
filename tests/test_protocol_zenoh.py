"""Messages and liveliness between real zenoh sessions on loopback (no mocks).

Each test opens its own sessions on free ports with multicast scouting off, so tests
do not hear each other. Every wait is bounded.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time

import pytest

from cfot.protocol import keys
from cfot.protocol.codec import encode, message_key
from cfot.protocol.errors import InvalidMessage, ReceiveTimeout, Reject, SessionError
from cfot.protocol.loopback import free_tcp_port, loopback_config, loopback_sessions
from cfot.protocol.messages import (
    AsvPrediction,
    Kind,
    Message,
    PlantState,
    StepControl,
    kind_info,
    with_header,
)
from cfot.protocol.participant import Participant, wake_key
from cfot.protocol.samples import SENDERS, sample_payloads
from cfot.protocol.session import open_session

RUN = "zenoh-test"
TIMEOUT = 5.0  # s, the bound of every wait (they take milliseconds when things work)


@pytest.fixture
def sessions():
    with loopback_sessions(2) as pair:
        yield pair


def participant(session, sender: str) -> Participant:
    role, index = keys.parse_sender(sender)
    return Participant(session, RUN, role, index)


def test_every_kind_crosses_between_two_sessions_unchanged(sessions):
    near, far = sessions
    payloads = sample_payloads()
    with Participant(near, RUN, "monitor", 1) as monitor:
        everything = monitor.subscribe(keys.run_selector(RUN))
        senders = {name: participant(far, name) for name in set(SENDERS.values())}
        sent = {}
        for kind, payload in payloads.items():
            me = senders[SENDERS[kind]]
            me.wait_matching(type(payload), TIMEOUT)
            sent[kind] = me.publish(payload, step=4, iteration=2)
        received = {}
        while len(received) < len(sent):
            message = everything.receive(TIMEOUT)
            received[message.kind] = message
        for kind in Kind:
            assert received[kind] == sent[kind], kind
            assert received[kind].header.sender == SENDERS[kind]
        assert everything.inbox.stats().dropped == 0
        for me in senders.values():
            me.close()


def test_spoofed_garbage_and_repeated_messages_are_dropped_over_the_wire(sessions):
    near, far = sessions
    prediction = sample_payloads()[Kind.ASV_PREDICTION]  # asv 2
    with Participant(near, RUN, "coordinator") as coordinator, \
            Participant(far, RUN, "agent", 2) as agent:
        predictions = coordinator.subscribe(keys.prediction_selector(RUN))
        agent.wait_matching(AsvPrediction, TIMEOUT)
        genuine = agent.publish(prediction, step=1, iteration=1)
        assert predictions.receive(TIMEOUT) == genuine
        # agent/2 pretending to be agent/1, bytes that are not msgpack, and a replay:
        spoofed = with_header(genuine, seq=genuine.header.seq + 1)
        far.put(keys.agent_prediction_key(RUN, 1), encode(spoofed))
        far.put(keys.agent_prediction_key(RUN, 2), b"\xc1\x00garbage")
        far.put(keys.agent_prediction_key(RUN, 2), encode(genuine))
        later = agent.publish(prediction, step=1, iteration=2)  # and the real next one
        assert predictions.receive(TIMEOUT) == later
        stats = predictions.inbox.stats()
        assert stats.accepted == 2
        assert stats.by_reason == {
            Reject.SENDER_MISMATCH: 1, Reject.NOT_MSGPACK: 1, Reject.STALE: 1,
        }
        assert stats.by_key[keys.agent_prediction_key(RUN, 1)] == {Reject.SENDER_MISMATCH: 1}


def test_seq_increases_with_every_message_of_a_sender(sessions):
    near, _ = sessions
    with Participant(near, RUN, "coordinator", first_seq=0) as coordinator:
        sent = [
            coordinator.publish(StepControl(action=action), step=3, iteration=s)
            for s, action in enumerate(("begin", "iterate", "end"))
        ]
    assert [m.header.seq for m in sent] == [0, 1, 2]
    assert [m.payload.action for m in sent] == ["begin", "iterate", "end"]


def test_seq_follows_the_clock_by_default(sessions):
    """In microseconds since the epoch at sending, one above the last at least."""
    near, _ = sessions
    with Participant(near, RUN, "coordinator") as coordinator:
        before = time.time_ns() // 1000
        sent = [coordinator.publish(StepControl(action="begin"), step=0) for _ in range(50)]
        after = time.time_ns() // 1000
    seqs = [m.header.seq for m in sent]
    assert all(b > a for a, b in zip(seqs, seqs[1:]))
    assert before <= seqs[0] and seqs[-1] <= after + len(seqs)
    time.sleep(0.01)
    with Participant(near, RUN, "coordinator") as restarted:
        assert restarted.publish(StepControl(action="begin"), step=0).header.seq > seqs[-1] + 5_000


def test_a_role_cannot_publish_another_roles_kind(sessions):
    near, _ = sessions
    state = sample_payloads()[Kind.PLANT_STATE]
    with Participant(near, RUN, "agent", 1) as agent:
        with pytest.raises(InvalidMessage) as caught:
            agent.publish(state, step=0)
    assert caught.value.reason is Reject.KIND_MISMATCH


def test_liveliness_join_and_leave_are_seen_with_the_participants_key(sessions):
    near, far = sessions
    changes: queue.Queue[tuple[str, bool]] = queue.Queue()
    with Participant(near, RUN, "coordinator") as coordinator:
        coordinator.declare_alive()
        presence = coordinator.watch(lambda key, alive: changes.put((key, alive)))
        assert changes.get(timeout=TIMEOUT) == (keys.alive_key(RUN, "coordinator"), True)
        agent = Participant(far, RUN, "agent", 3)
        assert agent.declare_alive() == keys.alive_key(RUN, "agent", 3)
        assert changes.get(timeout=TIMEOUT) == (keys.alive_key(RUN, "agent", 3), True)
        presence.wait_for(["agent/3", "coordinator"], TIMEOUT)
        assert presence.alive() == {"agent/3", "coordinator"}
        agent.close()
        assert changes.get(timeout=TIMEOUT) == (keys.alive_key(RUN, "agent", 3), False)
        presence.wait_for(["agent/3"], TIMEOUT, alive=False)
        assert presence.alive() == {"coordinator"}


def test_a_participant_whose_session_closes_is_seen_leaving():
    # As when a process exits without undeclaring anything: only its session closes.
    near_port, far_port = free_tcp_port(), free_tcp_port()
    with open_session(loopback_config(near_port)) as near:
        with Participant(near, RUN, "monitor", 1) as monitor:
            presence = monitor.watch()
            with open_session(loopback_config(far_port, [near_port])) as far:
                agent = Participant(far, RUN, "agent", 7)  # keep it: a dropped token is undeclared
                agent.declare_alive()
                presence.wait_for(["agent/7"], TIMEOUT)
            presence.wait_for(["agent/7"], TIMEOUT, alive=False)
            with pytest.raises(ReceiveTimeout, match="agent/7 not alive .* within 0.050 s"):
                presence.wait_for(["agent/7"], 0.05)


def test_receive_times_out_with_a_message_naming_the_selector(sessions):
    near, _ = sessions
    with Participant(near, RUN, "plant") as plant:
        commands = plant.subscribe(keys.agent_command_selector(RUN))
        with pytest.raises(ReceiveTimeout, match="agent/\\*/command within 0.050 s"):
            commands.receive(0.05)


def test_receive_keeps_its_deadline_under_a_stream_of_samples_that_do_not_match(sessions):
    """Samples that keep coming but never match (here: stale copies) must not hold receive() past its timeout."""
    near, _ = sessions
    with Participant(near, RUN, "plant") as plant:
        commands = plant.subscribe(keys.agent_command_selector(RUN))
        message = Message.create(sample_payloads()[Kind.ASV_COMMAND], run=RUN, sender="agent/2", step=1, seq=5)
        sample = (message_key(message), encode(message))
        stop = threading.Event()
        fed: list[int] = []  # batches put in the queue: the test means nothing without them

        def flood() -> None:  # faster than the reader can check them, for at most 3 s
            end = time.monotonic() + 3.0
            while not stop.is_set() and time.monotonic() < end:
                commands._pending.extend([sample] * 2000)
                fed.append(2000)
                time.sleep(0.001)

        feeder = threading.Thread(target=flood, daemon=True)
        feeder.start()
        started = time.monotonic()
        try:
            with pytest.raises(ReceiveTimeout):
                commands.receive(0.05, where=lambda m: m.header.step == 2)
        finally:
            stop.set()
            feeder.join()
        assert time.monotonic() - started < 1.0
        assert fed, "the flood never reached the subscription's queue"


def test_a_full_queue_drops_the_oldest_and_counts_it(sessions):
    near, far = sessions
    with Participant(near, RUN, "agent", 1) as agent, \
            Participant(far, RUN, "coordinator") as coordinator:
        controls = agent.subscribe(keys.coordinator_control_key(RUN), capacity=2)
        witness = agent.subscribe(keys.coordinator_control_key(RUN))  # tells when all five are in
        coordinator.wait_matching(StepControl, TIMEOUT)
        for s in range(5):
            coordinator.publish(StepControl(action="iterate"), step=0, iteration=s)
        assert [witness.receive(TIMEOUT).header.iteration for _ in range(5)] == [0, 1, 2, 3, 4]
        time.sleep(0.05)  # zenoh delivers to the two subscribers one after the other
        assert [m.header.iteration for m in controls.drain()] == [3, 4]
        assert controls.inbox.stats().by_reason == {Reject.OVERFLOW: 3}


def test_callbacks_receive_messages_and_a_failing_callback_does_not_stop_delivery(sessions):
    near, far = sessions
    seen: queue.Queue[int] = queue.Queue()

    def on_state(message: Message) -> None:
        seen.put(message.header.step)
        if message.header.step == 0:
            raise RuntimeError("a bug in the receiving process")

    with Participant(near, RUN, "coordinator") as coordinator, \
            Participant(far, RUN, "plant") as plant:
        coordinator.subscribe(keys.plant_state_key(RUN), on_state)
        plant.wait_matching(PlantState, TIMEOUT)
        state = sample_payloads()[Kind.PLANT_STATE]
        for step in range(3):
            plant.publish(state, step=step)
        assert [seen.get(timeout=TIMEOUT) for _ in range(3)] == [0, 1, 2]


def test_publishers_are_declared_once_per_key(sessions):
    near, _ = sessions
    with Participant(near, RUN, "agent", 4) as agent:
        command = sample_payloads()[Kind.ASV_COMMAND]
        command = dataclasses.replace(command, asv=4)
        for step in range(3):
            agent.publish(command, step=step)
        agent.heartbeat("running")
        assert sorted(agent._publishers) == [
            keys.agent_command_key(RUN, 4), keys.heartbeat_key(RUN, "agent", 4),
        ]
        assert message_key(agent.heartbeat("stopping")) == keys.heartbeat_key(RUN, "agent", 4)
        assert kind_info(Kind.HEARTBEAT).topic == "heartbeat"


def test_publishing_from_several_threads_keeps_seq_unique(sessions):
    near, far = sessions
    with Participant(near, RUN, "monitor", 2) as monitor, \
            Participant(far, RUN, "coordinator") as coordinator:
        controls = monitor.subscribe(keys.coordinator_control_key(RUN), capacity=1000)
        coordinator.wait_matching(StepControl, TIMEOUT)
        sent: list[Message] = []
        lock = threading.Lock()

        def burst() -> None:
            for s in range(50):
                message = coordinator.publish(StepControl(action="iterate"), step=1, iteration=s)
                with lock:
                    sent.append(message)

        workers = [threading.Thread(target=burst) for _ in range(4)]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join(TIMEOUT)
        received = [controls.receive(TIMEOUT) for _ in range(len(sent))]
        assert len({m.header.seq for m in sent}) == 200
        # put in seq order under the lock, so zenoh delivers them in seq order: none stale
        assert [m.header.seq for m in received] == sorted(m.header.seq for m in sent)
        assert controls.inbox.stats().dropped == 0


def test_receive_keeps_each_timeout_a_shorter_one_after_a_longer_one_too(sessions):
    """The channel's receive has no timeout: the participant's alarm ends each wait at its deadline."""
    near, _ = sessions
    with Participant(near, RUN, "plant") as plant:
        commands = plant.subscribe(keys.agent_command_selector(RUN))
        for timeout in (0.2, 0.05, 0.3, 0.02, 0.02):
            started = time.monotonic()
            with pytest.raises(ReceiveTimeout):
                commands.receive(timeout)
            waited = time.monotonic() - started
            assert timeout <= waited < timeout + 0.1, (timeout, waited)


def test_the_alarm_samples_stay_in_their_session_and_out_of_callbacks(sessions):
    near, far = sessions
    heard_far: list[object] = []
    heard_near: list[Message] = []
    with Participant(near, RUN, "coordinator") as coordinator:
        far_listener = far.declare_subscriber(keys.run_selector(RUN), heard_far.append)
        everything = coordinator.subscribe(keys.run_selector(RUN), callback=heard_near.append)
        predictions = coordinator.subscribe(keys.prediction_selector(RUN))
        coordinator.wait_matching(StepControl, TIMEOUT)  # the far listener is declared there
        for _ in range(3):
            with pytest.raises(ReceiveTimeout):
                predictions.receive(0.02)
        time.sleep(0.1)
        far_listener.undeclare()
        assert heard_far == [] and heard_near == []
        assert everything.inbox.stats().dropped == 0 and predictions.inbox.stats().dropped == 0


def test_closing_a_subscription_ends_a_wait_on_it():
    with loopback_sessions(1) as (session,), Participant(session, RUN, "plant") as plant:
        commands = plant.subscribe(keys.agent_command_selector(RUN))
        outcome: queue.SimpleQueue = queue.SimpleQueue()

        def wait() -> None:
            try:
                commands.receive(TIMEOUT)
                outcome.put("received")
            except Exception as error:
                outcome.put(error)

        reader = threading.Thread(target=wait)
        reader.start()
        time.sleep(0.1)  # in recv() by now, most likely: before it, the wait ends the same way
        started = time.monotonic()
        commands.close()
        reader.join(TIMEOUT)
        assert not reader.is_alive()
        assert time.monotonic() - started < 1.0
        assert isinstance(outcome.get_nowait(), SessionError)
        with pytest.raises(SessionError, match="closed"):
            commands.receive(0.01)
        with pytest.raises(SessionError, match="closed"):
            commands.drain()


def test_a_far_deadline_leaves_the_alarm_working_for_the_next_waits(sessions):
    """A wait of 1e11 s once made the alarm thread's Condition.wait overflow: every later wait hung."""
    near, far = sessions
    with Participant(near, RUN, "plant") as plant, Participant(far, RUN, "agent", 1) as agent:
        commands = plant.subscribe(keys.agent_command_selector(RUN))
        states = plant.subscribe(keys.plant_state_key(RUN))  # nobody sends it
        got: queue.SimpleQueue = queue.SimpleQueue()
        reader = threading.Thread(target=lambda: got.put(commands.receive(1e11)), daemon=True)
        reader.start()
        payload = dataclasses.replace(sample_payloads()[Kind.ASV_COMMAND], asv=1)
        agent.wait_matching(type(payload), TIMEOUT)
        time.sleep(0.05)  # the alarm thread has slept on the far deadline
        agent.publish(payload, step=1)
        assert got.get(timeout=TIMEOUT).header.sender == "agent/1"
        ended: queue.SimpleQueue = queue.SimpleQueue()

        def short_wait() -> None:
            try:
                states.receive(0.05)
            except Exception as error:
                ended.put(error)

        started = time.monotonic()
        waiter = threading.Thread(target=short_wait, daemon=True)  # a broken alarm never ends it
        waiter.start()
        assert isinstance(ended.get(timeout=2.0), ReceiveTimeout)
        assert time.monotonic() - started < 0.5
        with pytest.raises(ValueError, match="finite"):
            states.receive(float("inf"))


@pytest.mark.parametrize(
    "selector, key",
    [
        ("cfot/r/plant/state", "cfot/r/plant/state"),
        ("cfot/r/agent/*/prediction", "cfot/r/agent/_alarm/prediction"),
        ("cfot/r/**", "cfot/r/_alarm"),
        ("cfot/r/agent/a$*/command", "cfot/r/agent/a_alarm/command"),
    ],
)
def test_the_alarm_key_is_one_the_selector_matches(selector, key):
    assert wake_key(selector) == key


@pytest.mark.parametrize("mode", ["queue", "callback"])
def test_a_subscription_without_its_own_messages_hears_the_others(sessions, mode):
    """Same session and another one: only the participant's own messages are left out."""
    near, far = sessions
    heard: list[Message] = []
    payload = sample_payloads()[Kind.ASV_COMMAND]
    with Participant(near, RUN, "agent", 1) as one, Participant(near, RUN, "agent", 2) as two, \
            Participant(far, RUN, "agent", 3) as three, Participant(far, RUN, "agent", 10) as ten:
        witness = three.subscribe(keys.agent_command_selector(RUN))
        one.wait_matching(type(payload), TIMEOUT)  # the far witness: nothing else subscribes yet
        commands = one.subscribe(keys.agent_command_selector(RUN), callback=heard.append if mode == "callback" else None, include_own=False)
        deadline = time.monotonic() + TIMEOUT
        while len({m.header.sender for m in heard}) < 3 and time.monotonic() < deadline:
            for sender in (one, two, three, ten):  # until the far side knows of the subscription
                sender.publish(dataclasses.replace(payload, asv=sender.index), step=3)
            while witness.receive(TIMEOUT).header.sender != "agent/3":
                pass
            time.sleep(0.02)
            if mode == "queue":
                heard.extend(commands.drain())
        assert {m.header.sender for m in heard} == {"agent/2", "agent/3", "agent/10"}  # agent/10 is not agent/1's
        assert commands.inbox.stats().dropped == 0
