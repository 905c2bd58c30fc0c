"""Who went silent, and the link counts a process reports while it runs (protocol/silence.py, cfot/link_record.py)."""

from __future__ import annotations

import dataclasses
import json
import logging
import time

import pytest

from cfot.link_record import LinkReport, counts_line, record_of, totals, write_link_record
from cfot.protocol.errors import ReceiveTimeout
from cfot.protocol.loopback import loopback_sessions
from cfot.protocol.messages import AsvPrediction, Kind
from cfot.protocol.participant import Participant
from cfot.protocol.samples import sample_payloads
from cfot.protocol.silence import SilenceWatch, wall_text

RUN = "silence-test"
TIMEOUT = 5.0  # s, the bound of every wait that should succeed


class Clocks:
    """A monotonic, a wall and a simulated clock, moved by hand."""

    def __init__(self) -> None:
        self.now, self.sim = 100.0, 0.0
        self.epoch = 1_800_000_000.0

    def monotonic(self) -> float:
        return self.now

    def wall(self) -> float:
        return self.epoch + self.now

    def tick(self, seconds: float, sim: float | None = None) -> None:
        self.now += seconds
        if sim is not None:
            self.sim = sim


def watch(clocks: Clocks, logger: logging.Logger, threshold: float = 2.0) -> SilenceWatch:
    return SilenceWatch("coordinator", threshold, lambda: clocks.sim, logger, clock=clocks.monotonic, wall=clocks.wall)


def test_a_peer_heard_then_quiet_past_the_threshold_is_logged_silent_once_and_its_return_with_both_times(caplog):
    clocks, logger = Clocks(), logging.getLogger("test.silence")
    w = watch(clocks, logger)
    w.heard("agent/2")
    w.heard("plant")
    w.heard("coordinator")  # its own messages are not a peer's
    with caplog.at_level(logging.INFO, logger="test.silence"):
        clocks.tick(1.5, sim=63.0)
        w.heard("plant")
        assert w.check() == []
        clocks.tick(1.0, sim=64.0)  # agent/2 quiet 2.5 s, the plant 1.0 s
        assert w.check() == ["agent/2"] and w.check() == [] and w.silent() == {"agent/2"}
        clocks.tick(3.0, sim=67.0)
        assert w.check() == ["plant"]
        w.heard("agent/2")
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == f"coordinator: agent/2 silent: nothing heard from it for 2.5 s, since t = 0.0 s (wall {wall_text(clocks.epoch + 100.0)}) (now t = 64.0 s)"
    assert caplog.records[0].levelno == logging.WARNING
    assert lines[2] == (f"coordinator: agent/2 heard again at t = 67.0 s (wall {wall_text(clocks.epoch + 105.5)}), "
                        f"silent 5.5 s since t = 0.0 s (wall {wall_text(clocks.epoch + 100.0)})")
    assert caplog.records[2].levelno == logging.INFO
    assert w.silent() == {"plant"}
    assert w.silences[0] == {"peer": "agent/2", "from_t": 0.0, "from_wall": clocks.epoch + 100.0, "to_t": 67.0, "to_wall": clocks.epoch + 105.5}
    assert w.silences[1]["peer"] == "plant" and "to_t" not in w.silences[1]


def test_a_peer_gone_is_not_silent_one_joined_and_never_heard_is_once_the_run_has_begun_and_at_the_end_leaving_is_no_warning(caplog):
    clocks, logger = Clocks(), logging.getLogger("test.silence")
    w = watch(clocks, logger)
    with caplog.at_level(logging.INFO, logger="test.silence"):
        w.presence("agent/1", True)  # joined, not heard: not missed before anyone speaks
        w.presence("monitor/1", True)  # a monitor speaks to no participant: never missed
        clocks.tick(10.0)
        assert w.check() == []
        w.heard("agent/3")  # the run has begun
        w.presence("agent/3", False)  # left: said once, as a warning, and not silent after
        clocks.tick(3.0, sim=5.0)
        assert w.check() == ["agent/1"]  # a link that carries nothing
        w.heard("agent/1")
        w.end()
        clocks.tick(10.0)
        assert w.check() == []
        w.presence("agent/1", False)
    levels = [(r.levelno, r.getMessage().split(" (")[0]) for r in caplog.records]
    assert levels == [
        (logging.INFO, "coordinator: agent/1 joined"),
        (logging.INFO, "coordinator: monitor/1 joined"),
        (logging.WARNING, "coordinator: agent/3 left"),
        (logging.WARNING, "coordinator: agent/1 silent: nothing heard from it for 3.0 s, since t = 0.0 s"),
        (logging.INFO, "coordinator: agent/1 heard again at t = 5.0 s"),
        (logging.INFO, "coordinator: agent/1 left at the run's end, at t = 5.0 s"),
    ]
    assert caplog.records[3].getMessage().endswith("; never heard from since it joined")
    with pytest.raises(ValueError, match="positive"):
        SilenceWatch("plant", 0.0)


def test_a_participants_watch_hears_its_subscriptions_and_its_link_counts_go_to_the_log_and_the_record(tmp_path, caplog):
    """Live, on loopback: the coordinator's watch logs agent/2 silent once it stops and back when it
    speaks again; its link report every 2 steps logs the refusals by reason and key and writes
    coordinator.link.json as it stands; cfot run's totals carry the silences and the keys."""
    log = logging.getLogger("test.silence.live")
    with loopback_sessions(2) as (a, b), Participant(a, RUN, "coordinator", silence=0.3) as me, Participant(b, RUN, "agent", 2) as agent:
        predictions = me.subscribe(f"cfot/{RUN}/agent/*/prediction")
        payload = dataclasses.replace(sample_payloads()[Kind.ASV_PREDICTION], asv=2)
        agent.wait_matching(AsvPrediction, TIMEOUT)
        first = agent.publish(payload, step=0, iteration=1)
        assert predictions.receive(TIMEOUT).header.seq == first.header.seq
        with caplog.at_level(logging.INFO):
            deadline = time.monotonic() + TIMEOUT
            while me.silence.silent() != {"agent/2"} and time.monotonic() < deadline:
                time.sleep(0.05)
            assert me.silence.silent() == {"agent/2"}
            me.set_time(7.0)
            key = f"cfot/{RUN}/agent/2/prediction"
            a.put(key, b"not msgpack")
            agent.publish(payload, step=1, iteration=1)
            with pytest.raises(ReceiveTimeout):
                predictions.receive(0.5, where=lambda m: m.header.step == 99)  # reads both: one refused, one heard
            report = LinkReport(me, str(tmp_path), log, every=2)
            report.step(1, 6.0)  # not yet
            report.step(2, 7.0)
        record = json.loads((tmp_path / "coordinator.link.json").read_text())
        assert record == record_of(me)
        write_link_record(me, str(tmp_path), log)
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "coordinator: agent/2 silent: nothing heard from it for" in text and "coordinator: agent/2 heard again at t = 7.0 s" in text
    assert f"link at step 2 (t = 7 s): faults injected: drop 0, delay 0, duplicate 0, reorder 0; inboxes accepted 2, refused or dropped not_msgpack 1 ({key} 1)" in text
    assert "link at step 1" not in text
    inbox = record["inbox"][f"cfot/{RUN}/agent/*/prediction"]
    assert inbox["by_reason"] == {"not_msgpack": 1} and inbox["by_key"] == {key: {"not_msgpack": 1}}
    silence = record["silences"][0]  # (then silent again while the test waits)
    assert silence["peer"] == "agent/2" and silence["from_t"] == 0.0 and silence["to_t"] == 7.0
    assert counts_line(record).endswith(f"not_msgpack 1 ({key} 1)")
    summed = totals(tmp_path)
    assert summed["refused_by_key"] == {key: {"not_msgpack": 1}} and summed["silences"][0] == {"participant": "coordinator"} | silence
    assert summed["by_participant"]["coordinator"]["refused_by_key"] == {key: {"not_msgpack": 1}}
