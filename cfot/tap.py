"""A read-only tap on a run: every sample on its keys and every liveliness change, as they come.

What the monitor and the recorder both listen with. It publishes nothing and declares
no liveliness token (a monitor in secure mode may do neither): one subscriber on
``cfot/<run>/**`` and one on the run's liveliness tokens. No Python runs on a zenoh
thread for a sample: the samples wait in a zenoh ring channel that the tap's own thread
reads (as a participant's queue subscriptions do, ``protocol.participant``), takes the
receive time (wall clock, ns), checks each as a participant's inbox would
(``protocol.inbox``: decoding, validation, a ``seq`` not above its stream's last is
``stale``) and hands it to the sinks with the message or the reason it was refused. The
channel never stalls the session: beyond ``RING`` samples not yet read it would drop the
oldest (a whole Rotterdam run is some 3,400). Liveliness changes, a few a run, are
handed over from zenoh's callback.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from typing import Protocol

import zenoh

from cfot.protocol.errors import Reject, SessionError
from cfot.protocol.inbox import Inbox
from cfot.protocol.keys import alive_selector, run_selector
from cfot.protocol.messages import Message
from cfot.protocol.participant import WAKE, wake_key

RING = 1 << 16  # samples the channel holds for the tap's thread
_log = logging.getLogger(__name__)
_quiet = logging.getLogger("cfot.tap.refusals")  # a refusal is counted and shown, not logged
_quiet.propagate = False
_quiet.addHandler(logging.NullHandler())


class Sink(Protocol):
    """What a tap feeds (called from the tap's thread only)."""

    def message(self, key: str, data: bytes, receive_ns: int, message: Message | None, refusal: Reject | None, detail: str) -> None: ...

    def liveliness(self, key: str, alive: bool, receive_ns: int) -> None: ...


class _Gate(Inbox):
    """An inbox that also says why it refused the sample it was just given."""

    def __init__(self) -> None:
        super().__init__("observer", logger=_quiet)
        self.refusal: tuple[Reject, str] | None = None

    def count_drop(self, reason: Reject, key: str, detail: str = "") -> None:
        self.refusal = (reason, detail)
        super().count_drop(reason, key, detail)

    def check(self, key: str, data: bytes) -> tuple[Message | None, Reject | None, str]:
        self.refusal = None
        message = self.accept(key, data)
        if message is not None:
            return message, None, ""
        reason, detail = self.refusal or (Reject.INTERNAL, "refused without a reason")
        return None, reason, detail


class Tap:
    """Subscribe ``session`` to ``run``'s keys and liveliness; feed ``sinks`` until :meth:`close`.

    Use as a context manager. ``sinks`` are called one at a time (under one lock), each
    sample's in the order the samples came.
    """

    def __init__(self, session: zenoh.Session, run: str, sinks: Sequence[Sink]) -> None:
        self.run = run
        self._session = session
        self._selector = run_selector(run)
        self._sinks = list(sinks)
        self._gate = _Gate()
        self._lock = threading.Lock()
        self.taken = 0  # samples handed to the sinks
        try:
            self._samples = session.declare_subscriber(self._selector, zenoh.handlers.RingChannel(RING))
            self._tokens = session.liveliness().declare_subscriber(alive_selector(run), self._on_token, history=True)
        except zenoh.ZError as error:
            raise SessionError(f"could not watch run {run!r}: {error}") from error
        self._thread = threading.Thread(target=self._read, name="cfot-tap", daemon=True)
        self._thread.start()

    def _feed(self, call) -> None:
        with self._lock:
            for sink in self._sinks:
                try:
                    call(sink)
                except Exception:  # a sink's bug must not end the tap
                    _log.exception("a sink of the tap of run %s failed", self.run)

    def _on_token(self, sample: zenoh.Sample) -> None:
        key, alive, now = str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time_ns()
        self._feed(lambda sink: sink.liveliness(key, alive, now))

    def _read(self) -> None:
        while True:
            try:
                sample = self._samples.recv()
            except zenoh.ZError:  # undeclared: nothing more comes
                return
            now = time.time_ns()
            attachment = sample.attachment
            if attachment is not None and attachment.to_bytes() == WAKE:
                return
            if sample.kind != zenoh.SampleKind.PUT:
                continue
            key, data = str(sample.key_expr), sample.payload.to_bytes()
            message, reason, detail = self._gate.check(key, data)
            self._feed(lambda sink: sink.message(key, data, now, message, reason, detail))
            self.taken += 1

    def close(self) -> None:
        """Hand over what came before now, then undeclare both subscribers (the sinks are then the caller's)."""
        if self._thread.is_alive():
            try:  # after every sample already in the channel: the thread takes those first
                self._session.put(wake_key(self._selector), b"", attachment=WAKE, allowed_destination=zenoh.Locality.SESSION_LOCAL)
            except zenoh.ZError:  # a closed session: its channel ends the thread
                pass
            self._thread.join()
        for subscriber in (self._samples, self._tokens):
            try:
                subscriber.undeclare()
            except Exception:  # a closed session: nothing more comes
                pass

    def __enter__(self) -> Tap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
