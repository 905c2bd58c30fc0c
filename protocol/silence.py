"""Who has gone quiet: each peer heard from, and the log of its silences and returns.

A participant hears its peers two ways: their messages (every one its inboxes accept)
and their liveliness tokens. A token lasts as long as Zenoh's session does, which on a
link that drops everything outlives the loss by the lease (10 s by default), so the
messages tell first: a peer heard from once and then not for more than ``threshold``
seconds of wall time is logged as silent (and so is one whose token came and that is not
heard within ``threshold`` of the first message from anyone: a link that carries nothing) (WARNING), and logged again when it is heard
from (INFO), with the simulated time (what the participant was last told) and the wall
time of both. A token gone is logged as the peer having left, and it is then no longer
watched for silence until it is heard from or joins again.

:class:`SilenceWatch` is the bookkeeping, with injectable clocks and no thread, so that
it runs in a test as it does in a process; :class:`SilenceWatch.start` gives it a thread
that looks every quarter of the threshold (the participant's subscriptions tell it what
they accept, from whichever thread reads them).
"""

from __future__ import annotations

import datetime
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

DEFAULT_THRESHOLD = 2.0  # s of wall time without a message before a peer is logged as silent
_log = logging.getLogger(__name__)


def wall_text(seconds_since_epoch: float) -> str:
    """``21:50:03.120 UTC``: a wall time in a log line."""
    moment = datetime.datetime.fromtimestamp(seconds_since_epoch, datetime.timezone.utc)
    return moment.strftime("%H:%M:%S.") + f"{moment.microsecond // 1000:03d} UTC"


@dataclass
class _Peer:
    heard: float  # monotonic s of the last message
    heard_t: float  # simulated s when it was heard
    heard_wall: float  # s since the epoch when it was heard
    silent: bool = False
    gone: bool = False  # its liveliness token is gone
    unheard: bool = False  # joined (its token came) and not heard from yet


class SilenceWatch:
    """The peers of one participant: when each was last heard from, and whether it is silent.

    Args:
        owner: The participant's name, for the log lines ("plant: agent/2 silent ...").
        threshold: Seconds of wall time without a message after which a peer is silent.
        sim_time: The participant's simulated time now (s).
        logger: Where silences and returns are logged.
        clock: Monotonic seconds (injectable for tests).
        wall: Seconds since the epoch (injectable for tests).
    """

    def __init__(
        self,
        owner: str,
        threshold: float = DEFAULT_THRESHOLD,
        sim_time: Callable[[], float] = lambda: 0.0,
        logger: logging.Logger | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        if not threshold > 0:
            raise ValueError(f"a silence threshold is a positive number of seconds, not {threshold!r}")
        self.owner = owner
        self.threshold = threshold
        self._sim_time = sim_time
        self._log = logger or _log
        self._clock = clock
        self._wall = wall
        self._lock = threading.Lock()
        self._peers: dict[str, _Peer] = {}
        self.silences: list[dict] = []
        """Every silence seen: ``peer``, ``from_t``, ``from_wall`` (s since the epoch), and once it ended ``to_t``, ``to_wall``."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._ended = False  # the run is over: the peers leave, and are not watched any more
        self._begun = False  # a message of some peer has come: one joined and unheard is watched from then

    def _when(self, t: float, wall: float) -> str:
        return f"t = {t:.1f} s (wall {wall_text(wall)})"

    def heard(self, sender: str) -> None:
        """A message of ``sender`` was accepted now (any thread; cheap unless it ends a silence)."""
        if sender == self.owner:
            return
        now = self._clock()
        with self._lock:
            if not self._begun:  # the run has begun: a peer that joined and is not heard is missed from now
                self._begun = True
                for other in self._peers.values():
                    if other.unheard:
                        other.heard, other.heard_t, other.heard_wall = now, self._sim_time(), self._wall()
            peer = self._peers.get(sender)
            if peer is not None and not peer.silent:
                peer.heard = now
                peer.heard_t, peer.heard_wall = self._sim_time(), self._wall()
                peer.gone = peer.unheard = False
                return
            t, wall = self._sim_time(), self._wall()
            self._peers[sender] = _Peer(now, t, wall)
            if peer is None:
                return
            record = next((s for s in reversed(self.silences) if s["peer"] == sender and "to_t" not in s), None)
            if record is not None:
                record |= {"to_t": t, "to_wall": wall}
            quiet = now - peer.heard
        self._log.info("%s: %s heard again at %s, silent %.1f s since %s", self.owner, sender, self._when(t, wall), quiet, self._when(peer.heard_t, peer.heard_wall))

    def presence(self, sender: str, alive: bool) -> None:
        """``sender``'s liveliness token appeared (``alive``) or went away."""
        if sender == self.owner:
            return
        t, wall = self._sim_time(), self._wall()
        with self._lock:
            peer = self._peers.get(sender)
            if alive and (peer is None or peer.gone) and not sender.startswith("monitor/"):  # monitors speak to no participant
                self._peers[sender] = _Peer(self._clock(), t, wall, unheard=True)  # (back:) missed from now if it says nothing
            elif peer is not None:
                peer.gone = not alive
        if alive:
            self._log.info("%s: %s joined (its liveliness token came) at %s", self.owner, sender, self._when(t, wall))
        elif self._ended:
            self._log.info("%s: %s left at the run's end, at %s", self.owner, sender, self._when(t, wall))
        else:
            self._log.warning("%s: %s left (its liveliness token went) at %s", self.owner, sender, self._when(t, wall))

    def end(self) -> None:
        """The run is over (the plant's last word): peers that leave now are not missed, and
        none is logged as silent any more."""
        self._ended = True

    def check(self) -> list[str]:
        """Log every peer that has just gone silent (heard from once, not for ``threshold`` s,
        its token not gone); return their names."""
        now = self._clock()
        started: list[tuple[str, _Peer]] = []
        if self._ended:
            return []
        with self._lock:
            for sender, peer in self._peers.items():
                if peer.unheard and not self._begun:
                    continue
                if not peer.silent and not peer.gone and now - peer.heard > self.threshold:
                    peer.silent = True
                    started.append((sender, peer))
                    self.silences.append({"peer": sender, "from_t": peer.heard_t, "from_wall": peer.heard_wall})
        for sender, peer in started:
            self._log.warning(
                "%s: %s silent: nothing heard from it for %.1f s, since %s (now t = %.1f s)%s",
                self.owner, sender, now - peer.heard, self._when(peer.heard_t, peer.heard_wall), self._sim_time(),
                "; never heard from since it joined" if peer.unheard else "",
            )
        return [sender for sender, _ in started]

    def silent(self) -> frozenset[str]:
        """The peers silent now."""
        with self._lock:
            return frozenset(s for s, p in self._peers.items() if p.silent)

    def start(self) -> SilenceWatch:
        """Look for silences every quarter of the threshold in a thread of its own, until :meth:`close`."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="cfot-silence", daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.threshold / 4):
            try:
                self.check()
            except Exception:  # the watch never takes its participant down
                _log.exception("the silence watch of %s failed", self.owner)

    def close(self) -> None:
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join()
