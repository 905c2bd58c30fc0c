"""The Inbox accepts good messages once, counts every drop by reason and key, never raises."""

from __future__ import annotations

import logging
import random
import threading

import msgpack
import pytest

import cfot.protocol.inbox as inbox_module
from cfot.protocol.codec import encode, message_key, to_wire
from cfot.protocol.errors import Reject
from cfot.protocol.inbox import Inbox
from cfot.protocol.messages import Kind, with_header
from cfot.protocol.samples import sample_messages

MESSAGES = sample_messages()
PREDICTION = MESSAGES[Kind.ASV_PREDICTION]
KEY = message_key(PREDICTION)


def with_seq(message, seq):
    return encode(with_header(message, seq=seq))


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_accepts_each_kind_and_counts_it():
    inbox = Inbox()
    for message in MESSAGES.values():
        assert inbox.accept(message_key(message), encode(message)) == message
    stats = inbox.stats()
    assert stats.accepted == len(MESSAGES) and stats.dropped == 0


def test_duplicate_and_out_of_order_messages_are_stale():
    inbox = Inbox()
    assert inbox.accept(KEY, with_seq(PREDICTION, 10)) is not None
    assert inbox.accept(KEY, with_seq(PREDICTION, 10)) is None  # duplicate
    assert inbox.accept(KEY, with_seq(PREDICTION, 9)) is None  # older
    assert inbox.accept(KEY, with_seq(PREDICTION, 12)) is not None  # a gap is fine
    stats = inbox.stats()
    assert stats.accepted == 2 and stats.by_reason == {Reject.STALE: 2}
    assert stats.by_key == {KEY: {Reject.STALE: 2}}


def test_a_seq_far_ahead_of_the_clock_is_refused_and_does_not_lock_the_real_sender_out():
    """A forged message with seq 10^18 (a valid one otherwise) is refused; the real sender, whose
    seq follows its clock in microseconds, goes on being accepted; one that restarts too."""
    now_ns = 1_800_000_000 * 10**9
    inbox = Inbox(wall_clock=lambda: now_ns)
    started_us = now_ns // 1000 - 5_000_000  # started 5 s ago
    assert inbox.accept(KEY, with_seq(PREDICTION, started_us)) is not None
    assert inbox.accept(KEY, with_seq(PREDICTION, 10**18)) is None
    assert inbox.accept(KEY, with_seq(PREDICTION, started_us + 1)) is not None, "the real sender was locked out"
    assert inbox.accept(KEY, with_seq(PREDICTION, now_ns // 1000 + 9_000_000)) is not None  # within the skew: a clock a little ahead
    restarted = now_ns // 1000 + 9_500_000  # a sender that restarts counts from its new start time
    assert inbox.accept(KEY, with_seq(PREDICTION, restarted)) is not None
    stats = inbox.stats()
    assert stats.by_reason == {Reject.SEQ_AHEAD: 1} and stats.accepted == 4


def test_a_seq_forged_within_the_skew_does_not_lock_the_real_sender_out():
    """A forged seq 9 s ahead of the clock (under SEQ_SKEW) cannot be told from a sender whose
    clock runs ahead: it is taken, but the real sender's seqs, its clock at sending, are taken
    too, even one sent before the forgery was read; duplicates of either are still stale."""
    now_us = [1_800_000_000 * 10**6]
    inbox = Inbox(wall_clock=lambda: now_us[0] * 1000)
    assert inbox.accept(KEY, with_seq(PREDICTION, now_us[0] - 100)) is not None  # the real sender
    forged = now_us[0] + 9_000_000
    assert inbox.accept(KEY, with_seq(PREDICTION, forged)) is not None
    assert inbox.accept(KEY, with_seq(PREDICTION, forged)) is None
    now_us[0] += 5
    queued = now_us[0] - 50  # sent before the forgery was read, queued behind it
    assert inbox.accept(KEY, with_seq(PREDICTION, queued)) is not None, "the real sender was locked out"
    assert inbox.accept(KEY, with_seq(PREDICTION, queued)) is None
    assert inbox.accept(KEY, with_seq(PREDICTION, now_us[0] - 1)) is not None
    assert inbox.stats().by_reason == {Reject.STALE: 2}


def test_a_sender_whose_clock_runs_ahead_is_still_kept_in_order():
    now_us = 1_800_000_000 * 10**6
    inbox = Inbox(wall_clock=lambda: now_us * 1000)
    ahead = [now_us + 2_000 + i for i in range(3)]  # 2 ms ahead of ours
    assert inbox.accept(KEY, with_seq(PREDICTION, ahead[0])) is not None
    assert inbox.accept(KEY, with_seq(PREDICTION, ahead[2])) is not None
    assert inbox.accept(KEY, with_seq(PREDICTION, ahead[2])) is None  # duplicate
    assert inbox.accept(KEY, with_seq(PREDICTION, ahead[1])) is None  # older
    assert inbox.stats().by_reason == {Reject.STALE: 2}


def test_seq_is_tracked_per_sender_and_kind_and_run():
    inbox = Inbox()
    heartbeat = MESSAGES[Kind.HEARTBEAT]  # also from agent/2
    other_run = with_header(PREDICTION, run="run-2")
    assert inbox.accept(KEY, with_seq(PREDICTION, 50)) is not None
    # A lower seq of another kind from the same sender is not stale: zenoh may deliver
    # a sender's keys out of order relative to each other.
    assert inbox.accept(message_key(heartbeat), with_seq(heartbeat, 49)) is not None
    assert inbox.accept(message_key(other_run), with_seq(other_run, 1)) is not None
    assert inbox.stats().dropped == 0


def test_forget_lets_a_restarted_sender_count_from_zero_again():
    inbox = Inbox()
    assert inbox.accept(KEY, with_seq(PREDICTION, 500)) is not None
    assert inbox.accept(KEY, with_seq(PREDICTION, 0)) is None
    inbox.forget("agent/2")
    assert inbox.accept(KEY, with_seq(PREDICTION, 0)) is not None


def test_drops_are_counted_per_reason_and_per_key():
    inbox = Inbox()
    other_key = "cfot/run-1/agent/1/prediction"
    assert inbox.accept(KEY, b"\xc1") is None
    assert inbox.accept(KEY, msgpack.packb([1])) is None
    assert inbox.accept(other_key, encode(PREDICTION)) is None  # agent/2 on agent/1's key
    assert inbox.accept("not/a/key", encode(PREDICTION)) is None
    stats = inbox.stats()
    assert stats.by_reason == {
        Reject.NOT_MSGPACK: 1, Reject.NOT_A_MAP: 1, Reject.SENDER_MISMATCH: 1, Reject.BAD_KEY: 1,
    }
    assert stats.by_key[KEY] == {Reject.NOT_MSGPACK: 1, Reject.NOT_A_MAP: 1}
    assert stats.by_key[other_key] == {Reject.SENDER_MISMATCH: 1}


def test_non_bytes_input_and_odd_keys_do_not_raise():
    inbox = Inbox()
    for payload in (None, 3, "text", [b"x"], object()):
        assert inbox.accept(KEY, payload) is None
    for key in (None, 5, "", "cfot/**"):
        assert inbox.accept(key, encode(PREDICTION)) is None
    assert inbox.stats().accepted == 0 and inbox.stats().dropped == 9


def test_a_failure_inside_the_inbox_is_counted_as_internal_not_raised(monkeypatch):
    def broken(payload, key):
        raise ZeroDivisionError("bug")

    monkeypatch.setattr(inbox_module, "decode", broken)
    inbox = Inbox()
    assert inbox.accept(KEY, encode(PREDICTION)) is None
    assert inbox.stats().by_reason == {Reject.INTERNAL: 1}


def test_drops_are_logged_once_per_interval_per_reason(caplog):
    clock = FakeClock()
    inbox = Inbox("test inbox", log_interval=5.0, clock=clock)
    with caplog.at_level(logging.WARNING, logger="cfot.protocol.inbox"):
        for _ in range(10):
            inbox.accept(KEY, b"\xc1")
        inbox.accept(KEY, msgpack.packb([1]))  # another reason: logged at once
        clock.now = 6.0
        inbox.accept(KEY, b"\xc1")
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 3
    assert "not_msgpack" in lines[0] and KEY in lines[0] and "test inbox" in lines[0]
    assert "not_a_map" in lines[1]
    assert "not_msgpack" in lines[2] and "9 more not_msgpack drops" in lines[2]
    assert inbox.stats().by_reason[Reject.NOT_MSGPACK] == 11


def mutations(rng: random.Random, data: bytes) -> bytes:
    data = bytearray(data)
    for _ in range(rng.randint(1, 4)):
        choice = rng.randrange(4)
        position = rng.randrange(len(data)) if data else 0
        if choice == 0 and data:
            data[position] = rng.randrange(256)
        elif choice == 1:
            del data[position:position + rng.randint(1, 8)]
        elif choice == 2:
            data[position:position] = rng.randbytes(rng.randint(1, 8))
        else:
            data = data[: rng.randint(0, len(data))]
    return bytes(data)


def random_value(rng: random.Random):
    return rng.choice([
        None, True, -1, 0, 2**40, 1e308, float("nan"), "", "x" * rng.randint(1, 300),
        b"\x00" * rng.randint(0, 64), [], [1, 2], {}, {"dtype": "<f8"},
        {"dtype": "<f8", "shape": [2**31, 2**31], "data": b""},
        {"dtype": "<f8", "shape": [3], "data": b"\x00" * 24},
    ])


def structural_mutation(rng: random.Random, message) -> bytes:
    wire = to_wire(message)
    target = wire if rng.random() < 0.4 else wire["payload"]
    name = rng.choice(list(target))
    if rng.random() < 0.2:
        del target[name]
    else:
        target[name] = random_value(rng)
    return msgpack.packb(wire, use_bin_type=True)


def test_fuzz_never_raises_and_every_input_is_accounted_for():
    rng = random.Random(20240601)
    inbox = Inbox()
    valid = [(message_key(m), encode(m), m) for m in MESSAGES.values()]
    fed = 0
    for _ in range(300):
        inbox.accept(KEY, rng.randbytes(rng.randint(0, 200)))
        fed += 1
    for _ in range(300):
        key, data, _ = rng.choice(valid)
        inbox.accept(key, mutations(rng, data))
        fed += 1
    for _ in range(300):
        key, _, message = rng.choice(valid)
        inbox.accept(key, structural_mutation(rng, message))
        fed += 1
    stats = inbox.stats()
    assert stats.accepted + stats.dropped == fed
    assert stats.by_reason.get(Reject.INTERNAL, 0) == 0, "the validator crashed on some input"
    assert len(stats.by_reason) >= 8  # the fuzz reached many different checks


@pytest.mark.parametrize("threads", [8])
def test_concurrent_accepts_lose_no_count(threads):
    inbox = Inbox()
    per_thread = 200
    prediction = MESSAGES[Kind.ASV_PREDICTION]

    def feed(asv: int) -> None:
        from cfot.protocol.messages import AsvPrediction, Message

        payload = AsvPrediction(**{**vars(prediction.payload), "asv": asv})
        for seq in range(per_thread):
            message = Message.create(payload, run="run-1", sender=f"agent/{asv}", step=0, seq=seq)
            inbox.accept(message_key(message), encode(message))
            inbox.accept(message_key(message), encode(message))  # a duplicate: stale

    workers = [threading.Thread(target=feed, args=(i + 1,)) for i in range(threads)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join(timeout=20.0)
        assert not worker.is_alive()
    stats = inbox.stats()
    assert stats.accepted == threads * per_thread
    assert stats.by_reason == {Reject.STALE: threads * per_thread}
