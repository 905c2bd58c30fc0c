"""The receiving gate: decode, validate, drop what is bad or stale, count every drop.

Zenoh callbacks run on zenoh's threads, so an :class:`Inbox` is thread-safe, and it
never raises on bad input: a bad message is a count and (rate-limited) a log line.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from cfot.protocol.codec import decode
from cfot.protocol.errors import Reject, RejectedMessage
from cfot.protocol.messages import Kind, Message

LOG_INTERVAL = 5.0  # s, the least time between two log lines for one reason
SEQ_SKEW = 10.0  # s: a seq may run ahead of the receiver's clock by this much (clocks of hosts apart, NTP-synchronised)
MAX_TRACKED_KEYS = 1024  # keys with their own drop counters; the others share OTHER_KEYS
MAX_TRACKED_STREAMS = 4096  # (run, sender, kind) streams whose last seq is remembered
OTHER_KEYS = "<other keys>"
_KEY_SHOWN = 200  # characters of a key kept in counters and logs

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DropStats:
    """A snapshot of an inbox's counters."""

    accepted: int
    by_reason: Mapping[Reject, int]
    by_key: Mapping[str, Mapping[Reject, int]]

    @property
    def dropped(self) -> int:
        return sum(self.by_reason.values())


class Inbox:
    """Turns ``(key, payload bytes)`` into a checked Message, or drops it.

    A message is stale (dropped) unless its ``seq`` is above the last one accepted from
    the same sender for the same kind in the same run. A sender's seq is its wall clock
    in microseconds since the epoch at sending, so it never runs ahead of the clock: a
    seq more than ``seq_skew`` seconds ahead of the receiver's clock is refused
    (``seq_ahead``) rather than taken as the stream's last, which would have locked the
    real sender out. One ahead by less (a sender whose clock runs ahead, or a forgery:
    they look alike) is accepted, but kept apart: a stream remembers the last seq it
    accepted that was not ahead of the receiver's clock (its floor) and the last that was
    (its ceiling). A seq not ahead needs only to be above the floor, so a forged seq
    within the skew locks no real message out, not even one queued behind it; a seq
    ahead must be above both. The price: a duplicate or a straggler of a message that was
    ahead, read once the receiver's clock has passed it and before a later one of its
    stream, is taken again. A sender that restarts starts above its old seq. Streams are
    tracked per kind, not only per sender, so that a sender's messages on two keys (which
    zenoh may deliver in either order if their priorities differ) do not shadow each other.

    Args:
        name: Used in log lines ("coordinator inbox dropped ...").
        logger: Where drops are logged (WARNING, at most once per ``log_interval`` per
            reason, with the number of drops not logged since).
        log_interval: Seconds between two log lines for the same reason.
        clock: Monotonic clock for the rate limit (injectable for tests).
        wall_clock: Nanoseconds since the epoch, what a seq is measured against (injectable).
        seq_skew: Seconds a seq may run ahead of ``wall_clock``.
    """

    def __init__(
        self,
        name: str = "inbox",
        *,
        logger: logging.Logger | None = None,
        log_interval: float = LOG_INTERVAL,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], int] = time.time_ns,
        seq_skew: float = SEQ_SKEW,
    ) -> None:
        self.name = name
        self._logger = logger or _log
        self._log_interval = log_interval
        self._clock = clock
        self._wall_clock = wall_clock
        self._seq_skew_us = int(seq_skew * 1e6)
        self._lock = threading.Lock()
        self._accepted = 0
        self._by_reason: Counter[Reject] = Counter()
        self._by_key: dict[str, Counter[Reject]] = {}
        self._last_seq: OrderedDict[tuple[str, str, Kind], tuple[int, int]] = OrderedDict()  # (floor, ceiling), -1 for none
        self._last_logged: dict[Reject, float] = {}
        self._unlogged: Counter[Reject] = Counter()

    def accept(self, key: Any, payload: Any) -> Message | None:
        """The message in ``payload`` received on ``key``, or None if it was dropped."""
        try:
            key_text = str(key)
            try:
                message = decode(payload, key_text)
            except RejectedMessage as error:
                self.count_drop(error.reason, key_text, error.detail)
                return None
            header = message.header
            now_us = self._wall_clock() // 1000
            limit = now_us + self._seq_skew_us
            if header.seq > limit:
                self.count_drop(Reject.SEQ_AHEAD, key_text, f"seq {header.seq} from {header.sender}, over {limit} (the clock + {self._seq_skew_us / 1e6:g} s)")
                return None
            stream = (header.run, header.sender, header.kind)
            ahead = header.seq > now_us
            with self._lock:
                floor, ceiling = self._last_seq.get(stream, (-1, -1))
                last = max(floor, ceiling) if ahead else floor
                if header.seq <= last:
                    stale = f"seq {header.seq} from {header.sender}, last accepted {last}{' (ahead of the clock)' if ahead else ''}"
                else:
                    stale = None
                    self._last_seq[stream] = (floor, header.seq) if ahead else (header.seq, ceiling)
                    self._last_seq.move_to_end(stream)
                    if len(self._last_seq) > MAX_TRACKED_STREAMS:
                        self._last_seq.popitem(last=False)
                    self._accepted += 1
            if stale is not None:
                self.count_drop(Reject.STALE, key_text, stale)
                return None
            return message
        except Exception as error:  # never raise into a zenoh callback
            self._logger.exception("%s: failed on a message on %.200s", self.name, key)
            try:
                self.count_drop(Reject.INTERNAL, str(key), f"{type(error).__name__}: {error}")
            except Exception:  # pragma: no cover - counting itself failed
                pass
            return None

    def count_drop(self, reason: Reject, key: str, detail: str = "") -> None:
        """Count (and maybe log) a drop; also used by subscriptions for queue overflow."""
        key = key[:_KEY_SHOWN]
        now = self._clock()
        with self._lock:
            self._by_reason[reason] += 1
            if key not in self._by_key and len(self._by_key) >= MAX_TRACKED_KEYS:
                key = OTHER_KEYS
            self._by_key.setdefault(key, Counter())[reason] += 1
            last = self._last_logged.get(reason)
            if last is not None and now - last < self._log_interval:
                self._unlogged[reason] += 1
                return
            self._last_logged[reason] = now
            unlogged = self._unlogged.pop(reason, 0)
        more = f" ({unlogged} more {reason.value} drops not logged)" if unlogged else ""
        self._logger.warning(
            "%s dropped a message on %s: %s: %.300s%s", self.name, key, reason.value, detail, more
        )

    def forget(self, sender: str, run: str | None = None) -> None:
        """Forget the last seq of ``sender`` (it restarted: its seq starts again)."""
        with self._lock:
            for stream in [s for s in self._last_seq if s[1] == sender and run in (None, s[0])]:
                del self._last_seq[stream]

    def stats(self) -> DropStats:
        """A snapshot of the counters."""
        with self._lock:
            return DropStats(
                accepted=self._accepted,
                by_reason=dict(self._by_reason),
                by_key={key: dict(counts) for key, counts in self._by_key.items()},
            )

    @property
    def accepted(self) -> int:
        with self._lock:
            return self._accepted

    @property
    def dropped(self) -> int:
        with self._lock:
            return sum(self._by_reason.values())


__all__ = ["DropStats", "Inbox"]
