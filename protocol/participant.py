"""A process's presence on the bus: who it is, what it publishes, what it listens to.

:class:`Participant` wraps an open zenoh session (which the caller owns and closes):
it numbers and stamps outgoing messages, puts each on its key through a publisher
declared once and kept (a dropped publisher is undeclared), feeds subscriptions through
an :class:`~protocol.inbox.Inbox`, and declares and watches liveliness tokens.

Zenoh runs callbacks on its own threads and queues them: a slow callback stalls the
session. Subscriptions without a callback therefore put the raw samples in a bounded
queue that the process drains with :meth:`Subscription.receive`, which has a timeout
and decodes and checks each sample in the caller's thread (no second thread holds the
GIL for it; a bad sample is counted when it is read). Subscriptions with a callback
check each sample before the callback sees it.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable

import zenoh

from protocol.codec import encode, message_key
from protocol.errors import ReceiveTimeout, Reject, SessionError
from protocol.inbox import Inbox
from protocol.keys import alive_key, alive_selector, check_run_id, parse_key, sender_name, topic_key
from protocol.messages import Heartbeat, Kind, Message, Payload, Role, kind_info

DEFAULT_CAPACITY = 256  # messages a subscription queue holds before dropping the oldest
MATCHING_POLL = 0.005  # s, how often wait_matching looks at the matching status
ENCODING = zenoh.Encoding("application/msgpack").with_schema("cfot")

_log = logging.getLogger(__name__)


class Subscription:
    """A zenoh subscriber whose samples go through an Inbox, then to a callback or a queue."""

    def __init__(
        self,
        session: zenoh.Session,
        selector: str,
        *,
        inbox: Inbox,
        callback: Callable[[Message], None] | None = None,
        capacity: int = DEFAULT_CAPACITY,
    ) -> None:
        self.selector = selector
        self.inbox = inbox
        self._callback = callback
        # Raw samples, decoded by receive(). A SimpleQueue (C, one lock) wakes the reader
        # sooner than a Condition: ~0.05 ms less per message measured.
        self._queue: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self._capacity = capacity
        try:
            self._subscriber = session.declare_subscriber(selector, self._on_sample)
        except zenoh.ZError as error:
            raise SessionError(f"could not subscribe to {selector!r}: {error}") from error

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.PUT:
            return
        key = str(sample.key_expr)
        if self._callback is not None:
            message = self.inbox.accept(key, sample.payload.to_bytes())
            if message is None:
                return
            try:
                self._callback(message)
            except Exception:
                _log.exception("callback on %s failed on a %s", self.selector, message.kind.name)
            return
        self._queue.put((key, sample.payload.to_bytes()))
        # Over the capacity by one per thread putting at the same time, at most.
        if self._queue.qsize() > self._capacity:
            try:
                dropped, _ = self._queue.get_nowait()  # the oldest
            except queue.Empty:  # the reader took it first
                return
            self.inbox.count_drop(Reject.OVERFLOW, dropped, f"queue of {self._capacity} full")

    def receive(self, timeout: float, where: Callable[[Message], bool] | None = None) -> Message:
        """The next queued message (matching ``where``, if given; others are discarded).

        Samples are decoded and checked here, in the caller's thread (one reader per
        subscription); a bad one is dropped and counted by the inbox. The queue holds
        samples before they are checked, so bad ones take room in it too. Raises
        ReceiveTimeout if no (matching) message comes within ``timeout`` seconds.
        """
        deadline = time.monotonic() + timeout
        while True:
            try:
                key, data = self._queue.get(timeout=max(deadline - time.monotonic(), 0.0))
            except queue.Empty:
                raise ReceiveTimeout(
                    f"no {'matching ' if where else ''}message on {self.selector} "
                    f"within {timeout:.3f} s"
                ) from None
            message = self.inbox.accept(key, data)
            if message is not None and (where is None or where(message)):
                return message
            if time.monotonic() >= deadline:  # a stream of samples that do not match
                raise ReceiveTimeout(
                    f"no {'matching ' if where else ''}message on {self.selector} "
                    f"within {timeout:.3f} s"
                )

    def receive_latest(self, timeout: float) -> Message:
        """The newest message: waits up to ``timeout`` for one, then skips any older ones queued.

        For a receiver that may have fallen behind (stopped, or slow) and must act on
        the latest state only. Raises ReceiveTimeout if none comes.
        """
        message = self.receive(timeout)
        newer = self.drain()
        return newer[-1] if newer else message

    def drain(self) -> list[Message]:
        """Every queued message that passes the inbox, oldest first, without waiting."""
        samples = []
        while True:
            try:
                samples.append(self._queue.get_nowait())
            except queue.Empty:
                break
        return [m for m in (self.inbox.accept(key, data) for key, data in samples) if m is not None]

    def close(self) -> None:
        self._subscriber.undeclare()


class Presence:
    """Who is alive in a run, as told by liveliness tokens ``cfot/<run>/alive/**``.

    ``on_change(key, alive)`` is called on every join (True) and leave (False) with the
    token's key; keep it quick, it runs on a zenoh thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        on_change: Callable[[str, bool], None] | None = None,
    ) -> None:
        self.run = check_run_id(run)
        self._on_change = on_change
        self._alive: set[str] = set()
        self._changed = threading.Condition()
        try:
            self._subscriber = session.liveliness().declare_subscriber(
                alive_selector(run), self._on_sample, history=True
            )
        except zenoh.ZError as error:
            raise SessionError(f"could not watch liveliness of run {run!r}: {error}") from error

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            sender = parse_key(key).sender
        except Exception:
            _log.warning("ignoring a liveliness token with a malformed key %.200s", key)
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._changed:
            (self._alive.add if alive else self._alive.discard)(sender)
            self._changed.notify_all()
        if self._on_change is not None:
            try:
                self._on_change(key, alive)
            except Exception:
                _log.exception("liveliness callback failed on %s", key)

    def alive(self) -> frozenset[str]:
        """The sender names (``agent/3``) whose tokens are present."""
        with self._changed:
            return frozenset(self._alive)

    def wait_for(self, senders: Iterable[str], timeout: float, *, alive: bool = True) -> None:
        """Wait until all ``senders`` are alive (or, with ``alive=False``, all gone)."""
        wanted = set(senders)
        deadline = time.monotonic() + timeout
        with self._changed:
            while True:
                missing = wanted - self._alive if alive else wanted & self._alive
                if not missing:
                    return
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    state = "alive" if alive else "gone"
                    raise ReceiveTimeout(
                        f"{', '.join(sorted(missing))} not {state} in run {self.run!r} "
                        f"within {timeout:.3f} s"
                    )
                self._changed.wait(remaining)

    def close(self) -> None:
        self._subscriber.undeclare()


class Participant:
    """One participant (``plant``, ``coordinator``, ``agent/<i>``, ``monitor/<i>``) of a run.

    Args:
        session: An open zenoh session; the caller closes it.
        run: The run id.
        role, index: Who this participant is (index for agents and monitors).
        first_seq: The first sequence number. By default the start time in microseconds
            since the epoch, so that a restarted process keeps counting upwards and is
            not mistaken by receivers for a stale one.
        clock: Wall clock for ``sent_at`` (s since the epoch).
    """

    def __init__(
        self,
        session: zenoh.Session,
        run: str,
        role: str,
        index: int | None = None,
        *,
        first_seq: int | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.session = session
        self.run = check_run_id(run)
        self.role = role
        self.index = index
        self.sender = sender_name(role, index)
        self._clock = clock
        self._seq = time.time_ns() // 1000 if first_seq is None else first_seq
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._keys: dict[Kind, str] = {}  # the key of each kind this participant has published
        self._subscriptions: list[Subscription] = []
        self._presences: list[Presence] = []
        self._token: zenoh.LivelinessToken | None = None
        self._closed = False

    def key(self, topic: str) -> str:
        """The key on which this participant publishes ``topic``."""
        return topic_key(self.run, self.role, self.index, topic)

    def _publisher(self, key: str, heartbeat: bool) -> zenoh.Publisher:
        """The publisher of ``key``, declared on first use (call with the lock held)."""
        publisher = self._publishers.get(key)
        if publisher is None:
            try:
                publisher = self.session.declare_publisher(
                    key,
                    encoding=ENCODING,
                    congestion_control=(
                        zenoh.CongestionControl.DROP if heartbeat else zenoh.CongestionControl.BLOCK
                    ),
                    express=not heartbeat,  # no batching: ADMM rounds are latency-bound
                )
            except zenoh.ZError as error:
                raise SessionError(f"could not declare a publisher on {key!r}: {error}") from error
            self._publishers[key] = publisher
        return publisher

    def publish(self, payload: Payload, *, step: int, iteration: int = 0) -> Message:
        """Stamp ``payload`` (next seq, now) and put it on this participant's key for its kind.

        Returns the message sent. Raises InvalidMessage if this role does not publish
        that kind, or the message breaks the schema.
        """
        with self._lock:
            message = Message.create(
                payload, run=self.run, sender=self.sender, step=step, iteration=iteration,
                seq=self._seq, sent_at=self._clock(),
            )  # refuses a kind this role does not publish
            key = self._keys.get(message.kind)
            if key is None:
                key = self._keys[message.kind] = message_key(message)
            if self._closed:
                raise SessionError(f"{self.sender} is closed: cannot publish on {key!r}")
            data = encode(message)  # the key is the message's own (run, sender, kind): no check

            self._seq += 1
            publisher = self._publisher(key, isinstance(payload, Heartbeat))
            try:
                publisher.put(data)
            except zenoh.ZError as error:
                raise SessionError(f"could not put on {key!r}: {error}") from error
        # put() hands the message to zenoh's transmit thread, which the kernel tends to wake
        # on this CPU: a caller that computes on at once delays the send by up to a
        # scheduler tick (~1 ms measured). Yielding lets the transmit thread run first.
        os.sched_yield()
        return message

    def wait_matching(self, payload_type: type[Payload], timeout: float) -> None:
        """Wait until some subscriber matches the key this participant publishes
        ``payload_type`` on (declaring its publisher); raise ReceiveTimeout otherwise."""
        key = self.key(kind_info(payload_type.KIND).topic)
        with self._lock:
            publisher = self._publisher(key, payload_type is Heartbeat)
        deadline = time.monotonic() + timeout
        while not publisher.matching_status.matching:
            if time.monotonic() >= deadline:
                raise ReceiveTimeout(f"no subscriber matched {key} within {timeout:.3f} s")
            time.sleep(MATCHING_POLL)

    def heartbeat(self, status: str, *, step: int = 0) -> Message:
        """Publish a Heartbeat with ``status``."""
        return self.publish(Heartbeat(role=Role(self.role), status=status), step=step)

    def subscribe(
        self,
        selector: str,
        callback: Callable[[Message], None] | None = None,
        *,
        capacity: int = DEFAULT_CAPACITY,
        inbox: Inbox | None = None,
    ) -> Subscription:
        """Subscribe to ``selector``; messages go to ``callback``, or to the queue if None."""
        inbox = inbox or Inbox(f"{self.sender} on {selector}")
        subscription = Subscription(
            self.session, selector, inbox=inbox, callback=callback, capacity=capacity
        )
        with self._lock:
            self._subscriptions.append(subscription)
        return subscription

    def declare_alive(self) -> str:
        """Declare this participant's liveliness token (once); return its key."""
        key = alive_key(self.run, self.role, self.index)
        with self._lock:
            if self._token is None:
                try:
                    self._token = self.session.liveliness().declare_token(key)
                except zenoh.ZError as error:
                    raise SessionError(
                        f"could not declare liveliness token {key!r}: {error}"
                    ) from error
        return key

    def watch(self, on_change: Callable[[str, bool], None] | None = None) -> Presence:
        """Watch the run's liveliness tokens; a participant that leaves is forgotten by
        this participant's inboxes (its seq may start again if it comes back)."""

        def changed(key: str, alive: bool) -> None:
            if not alive:
                sender = parse_key(key).sender
                with self._lock:
                    subscriptions = list(self._subscriptions)
                for subscription in subscriptions:
                    subscription.inbox.forget(sender, self.run)
            if on_change is not None:
                on_change(key, alive)

        presence = Presence(self.session, self.run, changed)
        with self._lock:
            self._presences.append(presence)
        return presence

    def close(self) -> None:
        """Undeclare everything this participant declared (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities = [*self._subscriptions, *self._presences]
            publishers = list(self._publishers.values())
            token, self._token = self._token, None
        for entity in entities:
            entity.close()
        for publisher in publishers:
            publisher.undeclare()
        if token is not None:
            token.undeclare()

    def __enter__(self) -> Participant:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
