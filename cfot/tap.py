"""A read-only tap on a run: every sample on its keys and every liveliness change, as they come.

What the monitor and the recorder both listen with. It publishes nothing and declares
no liveliness token (a monitor in secure mode may do neither): one subscriber on
``cfot/<run>/**`` and one on the run's liveliness tokens. Zenoh's callbacks only queue
what came, with its receive time (wall clock, ns); one thread of the tap checks each
sample as a participant's inbox would (``protocol.inbox``: decoding, validation, a
``seq`` not above its stream's last is ``stale``) and hands it to the sinks with the
message or the reason it was refused. The queue is unbounded: a tap never drops what
it was given, nor stalls the session (a slow sink only makes it fall behind).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Sequence
from typing import Protocol

import zenoh

from cfot.protocol.errors import Reject, SessionError
from cfot.protocol.inbox import Inbox
from cfot.protocol.keys import alive_selector, run_selector
from cfot.protocol.messages import Message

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


_STOP = object()


class Tap:
    """Subscribe ``session`` to ``run``'s keys and liveliness; feed ``sinks`` until :meth:`close`.

    Use as a context manager. ``sinks`` are called from the tap's thread, in the order
    the samples came.
    """

    def __init__(self, session: zenoh.Session, run: str, sinks: Sequence[Sink]) -> None:
        self.run = run
        self._sinks = list(sinks)
        self._gate = _Gate()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self.taken = 0  # samples handed to the sinks
        self._thread = threading.Thread(target=self._work, name="cfot-tap", daemon=True)
        self._thread.start()
        try:
            self._tokens = session.liveliness().declare_subscriber(alive_selector(run), self._on_token, history=True)
            self._samples = session.declare_subscriber(run_selector(run), self._on_sample)
        except zenoh.ZError as error:
            self._queue.put(_STOP)
            raise SessionError(f"could not watch run {run!r}: {error}") from error

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._queue.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def _on_token(self, sample: zenoh.Sample) -> None:
        self._queue.put((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, time.time_ns()))

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            key, what, receive_ns = item
            if not isinstance(what, bool):
                message, reason, detail = self._gate.check(key, what)
            for sink in self._sinks:
                try:
                    if isinstance(what, bool):
                        sink.liveliness(key, what, receive_ns)
                    else:
                        sink.message(key, what, receive_ns, message, reason, detail)
                except Exception:  # a sink's bug must not end the tap
                    _log.exception("a sink of the tap failed on a sample on %.200s", key)
            self.taken += 1

    def pending(self) -> int:
        """Samples and changes queued, not yet handed to the sinks."""
        return self._queue.qsize()

    def close(self, drain_timeout: float = 10.0) -> None:
        """Undeclare both subscribers, hand over what is queued (at most ``drain_timeout`` s), stop the thread."""
        for subscriber in (getattr(self, "_samples", None), getattr(self, "_tokens", None)):
            if subscriber is not None:
                try:
                    subscriber.undeclare()
                except Exception:  # a closed session: nothing more comes
                    pass
        self._queue.put(_STOP)
        self._thread.join(drain_timeout)

    def __enter__(self) -> Tap:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
