"""How late a link's messages come: the one-way latency its receiver has seen, for its waits.

A lockstep wait of ``--deadline`` seconds for a message counts it lost if it has not come
by then. On a link that takes longer than the deadline to deliver (a radio link, a
delay injected with ``--delay``) every message would count as lost, and every round
fall back on stand-ins. So each subscription measures, for every message it accepts,
how long it took: the receiver's wall clock at reading minus the sender's ``sent_at``
(the same clock on one host; across hosts the clocks' offset adds to it, a few ms
under NTP). A participant waits its deadline *beyond* the latency it expects, the
median of the last ``WINDOW`` messages, each counted at most ``MAX_SAMPLE`` seconds
(a forged or a clock-skewed ``sent_at`` cannot stretch the waits further). Messages
that came too late for their round are measured too: a link that has turned slow is
learnt from the very messages it was too slow for.

The time a message waited in its queue while the reader was busy (computing, or
stopped by SIGSTOP) counts as latency; the median keeps a few such messages from
moving the estimate.
"""

from __future__ import annotations

import threading
from collections import deque

WINDOW = 32  # messages the estimate is the median of
MAX_SAMPLE = 2.0  # s, the most one message adds to the estimate


class LinkLatency:
    """The latency of one subscription's messages: ``add`` each as it is read, ``estimate()`` for a wait."""

    def __init__(self, window: int = WINDOW) -> None:
        if window < 1:
            raise ValueError(f"a latency window holds at least one message, not {window}")
        self._samples: deque[float] = deque(maxlen=window)
        self._lock = threading.Lock()

    def add(self, sent_at: float, received_at: float) -> None:
        """One message sent at ``sent_at`` and read at ``received_at`` (s, wall clocks)."""
        lag = received_at - sent_at
        if lag != lag:  # NaN: nothing to learn
            return
        with self._lock:
            self._samples.append(min(max(lag, 0.0), MAX_SAMPLE))

    def estimate(self) -> float:
        """The median latency of the last messages (s); 0 before any."""
        with self._lock:
            samples = sorted(self._samples)
        if not samples:
            return 0.0
        n = len(samples)
        return samples[n // 2] if n % 2 else 0.5 * (samples[n // 2 - 1] + samples[n // 2])

    def __len__(self) -> int:
        with self._lock:
            return len(self._samples)
