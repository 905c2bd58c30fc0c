"""A process's presence on the bus: who it is, what it publishes, what it listens to.

:class:`Participant` wraps an open zenoh session (which the caller owns and closes):
it numbers and stamps outgoing messages, puts each on its key through a publisher
declared once and kept (a dropped publisher is undeclared), feeds subscriptions through
an :class:`~protocol.inbox.Inbox`, and declares and watches liveliness tokens.

Zenoh runs callbacks on its own threads and queues them: a slow callback stalls the
session. Subscriptions without a callback therefore leave the raw samples in a zenoh
ring channel (which drops the oldest when full, never stalling the session) that the
process reads with :meth:`Subscription.receive`, which has a timeout and decodes and
checks each sample in the caller's thread (no zenoh thread runs Python for it; a bad
sample is counted when it is read). Subscriptions with a callback check each sample
before the callback sees it.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable

import zenoh

from cfot.protocol.codec import encode, message_key
from cfot.protocol.errors import Interrupted, ReceiveTimeout, Reject, SessionError
from cfot.protocol.faults import FaultInjector, FaultLink, FaultPlan
from cfot.protocol.inbox import DropStats, Inbox
from cfot.protocol.latency import LinkLatency
from cfot.protocol.keys import ROOT, alive_key, alive_selector, check_run_id, parse_key, sender_name, topic_key
from cfot.protocol.messages import Heartbeat, Kind, Message, Payload, Role, kind_info
from cfot.protocol.silence import SilenceWatch

DEFAULT_CAPACITY = 256  # messages a subscription queue holds before dropping the oldest
CHANNEL_FACTOR = 4  # the zenoh channel behind a queue holds this many times its capacity
WAKE = b"cfot/alarm"  # the attachment of a session-local sample that ends a wait (never sent)
WAKE_CHUNK = "_alarm"  # stands for wildcards in the key of such a sample
ALARM_IDLE = 1.0  # s, the longest an alarm thread sleeps with no wait armed
ALARM_MIN_IDLE = 0.01  # s, the shortest
CLOSE_TRIES = 100  # undeclaring a subscription a reader still waits on: tries, 10 ms apart
MATCHING_POLL = 0.005  # s, how often wait_matching looks at the matching status
INTERRUPT_POLL = 0.1  # s, how often a wait for liveliness looks whether the participant was interrupted
ENCODING = zenoh.Encoding("application/msgpack").with_schema("cfot")

_log = logging.getLogger(__name__)


class Subscription:
    """A zenoh subscriber whose samples go through an Inbox, then to a callback or a queue.

    Without a callback the samples wait in a zenoh ring channel that the reader takes
    them from in its own thread (:meth:`receive`): one thread wakes per message, not
    two, and no zenoh thread holds the GIL for Python code (a lockstep step ~5 % faster
    than with a Python callback feeding a queue, measured). The channel's receive has no
    timeout, so ``alarm`` ends a wait at its deadline with a session-local sample.
    """

    def __init__(
        self,
        session: zenoh.Session,
        selector: str,
        *,
        inbox: Inbox,
        alarm: _Alarm,
        callback: Callable[[Message], None] | None = None,
        capacity: int = DEFAULT_CAPACITY,
        skip_prefix: str | None = None,
        faults: FaultLink | None = None,
        heard: Callable[[str], None] | None = None,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"a subscription holds at least one message, not {capacity}")
        self.selector = selector
        self.inbox = inbox
        self._callback = callback
        self._alarm = alarm
        self._capacity = capacity
        # Samples taken from the channel and not yet read: at most ``capacity``, the
        # oldest dropped (and counted) first. The channel holds a few times as many
        # (beyond that zenoh drops the oldest uncounted, and never stalls the session).
        self._pending: deque[tuple[str, bytes]] = deque()
        self._wake_key = wake_key(selector)
        self._skip = skip_prefix  # samples on keys that start so are dropped unread (not counted)
        self._faults = faults  # the injected faults every sample taken passes through (None: none)
        self._heard = heard  # told the sender of every message accepted (the silence watch)
        self.latency = LinkLatency()
        """How late this subscription's messages come (``protocol.latency``): a lockstep wait adds it to its deadline."""
        self._closed = False
        handler = self._on_sample if callback is not None else zenoh.handlers.RingChannel(CHANNEL_FACTOR * capacity)
        try:
            self._subscriber = session.declare_subscriber(selector, handler)
        except zenoh.ZError as error:
            raise SessionError(f"could not subscribe to {selector!r}: {error}") from error

    def _wanted(self, sample: zenoh.Sample) -> str | None:
        """The key of a sample to read; None for alarms, deletions and skipped keys."""
        if sample.kind != zenoh.SampleKind.PUT or _is_wake(sample):
            return None
        key = str(sample.key_expr)
        if self._skip is not None and key.startswith(self._skip):
            return None
        return key

    def _on_sample(self, sample: zenoh.Sample) -> None:
        faults = self._faults
        if faults is not None and _is_wake(sample):  # the alarm: held samples are due
            self._deliver(faults.due())
            return
        key = self._wanted(sample)
        if key is None:
            return
        if faults is None:
            self._deliver([(key, sample.payload.to_bytes())])
        else:
            self._deliver(faults.admit(key, sample.payload.to_bytes()))

    def _deliver(self, samples: list[tuple[str, bytes]]) -> None:
        """Check samples and hand the good ones to the callback (on a zenoh thread)."""
        for key, data in samples:
            message = self.inbox.accept(key, data)
            if message is None:
                continue
            if self._heard is not None:
                self._heard(message.header.sender)
            self.latency.add(message.header.sent_at, time.time())
            try:
                self._callback(message)
            except Exception:
                _log.exception("callback on %s failed on a %s", self.selector, message.kind.name)
        faults = self._faults
        if faults is not None:  # a held sample is delivered by the alarm's wake when due
            due = faults.next_due()
            if due < math.inf:
                try:
                    self._alarm.arm(self, due)
                except SessionError:  # closed or interrupted: held samples are lost with it
                    pass

    def _take(self, sample: zenoh.Sample) -> None:
        """Keep a sample from the channel for reading (if it is one to read)."""
        key = self._wanted(sample)
        if key is None:
            return
        if self._faults is None:
            self._keep(key, sample.payload.to_bytes())
        else:
            for key, data in self._faults.admit(key, sample.payload.to_bytes()):
                self._keep(key, data)

    def _keep(self, key: str, data: bytes) -> None:
        self._pending.append((key, data))
        if len(self._pending) > self._capacity:
            dropped, _ = self._pending.popleft()  # the oldest
            self.inbox.count_drop(Reject.OVERFLOW, dropped, f"queue of {self._capacity} full")

    def _pull(self) -> None:
        """Take the samples the channel holds now, without waiting (at most as many as it
        holds when full: a flood that refills it as fast cannot keep the reader here);
        first the held samples whose time has come."""
        if self._faults is not None:
            for key, data in self._faults.due():
                self._keep(key, data)
        for _ in range(CHANNEL_FACTOR * self._capacity):
            try:
                sample = self._subscriber.try_recv()
            except zenoh.ZError as error:
                raise SessionError(f"subscription to {self.selector!r} ended: {error}") from error
            if sample is None:
                return
            self._take(sample)

    def _wait(self, deadline: float) -> bool:
        """Block until a sample comes (taken, maybe held by the faults) or ``deadline`` passes (False)."""
        self._alarm.arm(self, deadline)
        try:
            while True:
                try:
                    sample = self._subscriber.recv()
                except zenoh.ZError as error:
                    raise SessionError(f"subscription to {self.selector!r} ended: {error}") from error
                if self._closed:
                    raise SessionError(f"subscription to {self.selector!r} is closed")
                self._alarm.check()
                if not _is_wake(sample):
                    self._take(sample)
                    return True
                if time.monotonic() >= deadline:
                    return False
                # an alarm of an earlier wait, or of another subscription: wait on
        finally:
            self._alarm.disarm(self)

    def wake(self) -> None:
        """End a wait in :meth:`receive` (the alarm calls this at its deadline)."""
        self._alarm.session.put(
            self._wake_key, b"", attachment=WAKE, allowed_destination=zenoh.Locality.SESSION_LOCAL
        )

    def receive(self, timeout: float, where: Callable[[Message], bool] | None = None) -> Message:
        """The next queued message (matching ``where``, if given; others are discarded).

        Samples are decoded and checked here, in the caller's thread (one reader per
        subscription); a bad one is dropped and counted by the inbox. The queue holds
        samples before they are checked, so bad ones take room in it too. Raises
        ReceiveTimeout if no (matching) message comes within ``timeout`` seconds.
        """
        if self._callback is not None:
            raise SessionError(f"the subscription to {self.selector!r} delivers to a callback")
        if not math.isfinite(timeout):
            raise ValueError(f"receive on {self.selector!r}: the timeout must be a finite number of seconds, not {timeout!r}")
        if self._closed:
            raise SessionError(f"subscription to {self.selector!r} is closed")
        self._alarm.check()
        deadline = time.monotonic() + timeout
        while True:
            self._pull()
            while self._pending:
                key, data = self._pending.popleft()
                message = self.inbox.accept(key, data)
                if message is not None:
                    if self._heard is not None:
                        self._heard(message.header.sender)
                    self.latency.add(message.header.sent_at, time.time())  # one too late for ``where`` too
                    if where is None or where(message):
                        return message
                if time.monotonic() >= deadline:  # a stream of samples that do not match
                    raise self._timeout(timeout, where)
            if time.monotonic() >= deadline:
                raise self._timeout(timeout, where)
            # A held (delayed) sample ends the wait when it is due: the loop then takes it.
            self._wait(deadline if self._faults is None else min(deadline, self._faults.next_due()))

    def _timeout(self, timeout: float, where: object) -> ReceiveTimeout:
        return ReceiveTimeout(
            f"no {'matching ' if where else ''}message on {self.selector} within {timeout:.3f} s"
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
        if self._callback is not None:
            return []
        if self._closed:
            raise SessionError(f"subscription to {self.selector!r} is closed")
        self._pull()
        samples, self._pending = self._pending, deque()
        messages = [m for m in (self.inbox.accept(key, data) for key, data in samples) if m is not None]
        now = time.time()
        for message in messages:
            if self._heard is not None:
                self._heard(message.header.sender)
            self.latency.add(message.header.sent_at, now)
        return messages

    def close(self) -> None:
        """Undeclare the subscriber (idempotent); a wait in :meth:`receive` ends with SessionError."""
        if self._closed:
            return
        self._closed = True
        for _ in range(CLOSE_TRIES):
            try:
                self._subscriber.undeclare()
                return
            except RuntimeError:  # a reader is in recv(): wake it, it sees the subscription closed
                self.wake()
                time.sleep(0.01)
        _log.warning("could not undeclare the subscription to %s: a reader keeps waiting on it", self.selector)


class _Alarm:
    """Wakes a subscription whose wait has reached its deadline (one thread per participant).

    The thread sleeps until the earliest deadline armed. A wait that ends in time
    disarms without waking the thread, which then finds nothing due and sleeps on, as
    long as the last timeout: a reader that waits with a similar timeout again arms a
    deadline after that, so the thread is woken early only when a shorter wait begins.
    """

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self._changed = threading.Condition()
        self._deadlines: dict[Subscription, float] = {}
        self._next = math.inf  # when the sleeping thread wakes (-inf while it is awake)
        self._idle = ALARM_IDLE
        self._thread: threading.Thread | None = None
        self._closed = False
        self.interrupted: str | None = None  # why the participant was told to stop

    def check(self) -> None:
        """Raise Interrupted if the participant was told to stop."""
        if self.interrupted is not None:
            raise Interrupted(self.interrupted)

    def interrupt(self, reason: str) -> None:
        """End every wait now, and every later one at once, with Interrupted(reason). Any thread."""
        with self._changed:
            if self.interrupted is None:
                self.interrupted = reason
            waiting = list(self._deadlines)
        for subscription in waiting:
            try:
                subscription.wake()
            except Exception:  # a closed session: its reader fails on its own
                _log.exception("could not wake the reader of %s", subscription.selector)

    def arm(self, subscription: Subscription, deadline: float) -> None:
        with self._changed:
            if self._closed:
                raise SessionError("the participant is closed")
            self.check()
            self._deadlines[subscription] = deadline
            self._idle = min(max(deadline - time.monotonic(), ALARM_MIN_IDLE), ALARM_IDLE)
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="cfot-alarm", daemon=True)
                self._thread.start()
            elif deadline < self._next:
                self._changed.notify()

    def disarm(self, subscription: Subscription) -> None:
        with self._changed:
            self._deadlines.pop(subscription, None)

    def _run(self) -> None:
        with self._changed:
            while not self._closed:
                now = time.monotonic()
                due = [s for s, deadline in self._deadlines.items() if deadline <= now]
                for subscription in due:
                    del self._deadlines[subscription]
                if due:
                    self._changed.release()
                    try:
                        for subscription in due:
                            try:
                                subscription.wake()
                            except Exception:  # a closed session: its reader fails on its own
                                _log.exception("could not wake the reader of %s", subscription.selector)
                    finally:
                        self._changed.acquire()
                    continue
                # A far deadline is looked at again within ALARM_IDLE (and a wait of inf would raise).
                self._next = min(min(self._deadlines.values(), default=now + self._idle), now + ALARM_IDLE)
                self._changed.wait(self._next - now)
                self._next = -math.inf

    def close(self) -> None:
        with self._changed:
            self._closed = True
            self._changed.notify()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join()


def wake_key(selector: str) -> str:
    """A key that ``selector`` matches, for the session-local alarm samples of its subscription."""
    chunks = [WAKE_CHUNK if chunk in ("*", "**") else chunk.replace("$*", WAKE_CHUNK) for chunk in selector.split("/")]
    key = "/".join(chunks)
    if not zenoh.KeyExpr(selector).intersects(zenoh.KeyExpr(key)):
        raise SessionError(f"no key for the alarm samples of {selector!r} (tried {key!r})")
    return key


def _is_wake(sample: zenoh.Sample) -> bool:
    attachment = sample.attachment
    return attachment is not None and attachment.to_bytes() == WAKE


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
        alarm: _Alarm | None = None,
    ) -> None:
        self.run = check_run_id(run)
        self._on_change = on_change
        self._alarm = alarm  # the participant's: its interrupt ends wait_for too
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
                if self._alarm is not None:
                    self._alarm.check()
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
                self._changed.wait(min(remaining, INTERRUPT_POLL))

    def close(self) -> None:
        self._subscriber.undeclare()


class Participant:
    """One participant (``plant``, ``coordinator``, ``agent/<i>``, ``monitor/<i>``) of a run.

    Args:
        session: An open zenoh session; the caller closes it.
        run: The run id.
        role, index: Who this participant is (index for agents and monitors).
        first_seq: The first sequence number, counted up by one a message. By default
            the seq is the wall clock in microseconds since the epoch at sending (one above
            the last if the clock has not moved on), so that a restarted process goes on
            upwards and is not mistaken by receivers for a stale one, and so that a seq
            forged ahead of the clock, which a receiver remembers as no later than its
            own clock (``Inbox``), is soon passed by the real sender's.
        clock: Wall clock for ``sent_at`` (s since the epoch).
        faults: The message faults of the run (``protocol.faults``): injected into the
            samples this participant's subscriptions take, by the rules whose receiver
            pattern names it. None: none.
        best_effort: Publish best effort: Zenoh retransmits nothing,
            and on a transport with a best-effort link beside a reliable one (``udp/`` beside
            ``tcp/``) the samples take the best-effort link. False: reliable.
        silence: Seconds of wall time after which a peer heard from and then not is logged
            as silent, and its return when it is heard again (``protocol.silence``), with the
            liveliness changes :meth:`watch` sees. None: no watch.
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
        faults: FaultPlan | None = None,
        silence: float | None = None,
        best_effort: bool = False,
    ) -> None:
        self.session = session
        self.best_effort = best_effort
        self.run = check_run_id(run)
        self.role = role
        self.index = index
        self.sender = sender_name(role, index)
        self._clock = clock
        self._seq = time.time_ns() // 1000 if first_seq is None else first_seq
        self._seq_follows_clock = first_seq is None
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._keys: dict[Kind, str] = {}  # the key of each kind this participant has published
        self._published: dict[str, list[int]] = {}  # key -> [messages put, first seq, last seq]
        self._subscriptions: list[Subscription] = []
        self._presences: list[Presence] = []
        self._alarm = _Alarm(session)  # its thread starts with the first wait
        self._token: zenoh.LivelinessToken | None = None
        self._closed = False
        self.faults = FaultInjector(faults or FaultPlan(), self.sender)
        """What this participant's links inject, and the record of it (``faults.events``, ``faults.totals()``)."""
        self.silence = None if silence is None else SilenceWatch(self.sender, silence, lambda: self.faults.time).start()
        """Who of its peers has gone silent, and the record of it (``silence.silences``); None: not watched."""

    def set_time(self, t: float) -> None:
        """The run's simulated time now (s): the time of the fault rules' windows."""
        self.faults.set_time(t)

    def inbox_stats(self) -> dict[str, DropStats]:
        """Each subscription's inbox counters, by selector (a later one on the same selector gets ``#2``)."""
        with self._lock:
            subscriptions = list(self._subscriptions)
        out: dict[str, DropStats] = {}
        for subscription in subscriptions:
            name, n = subscription.selector, 1
            while name in out:
                n += 1
                name = f"{subscription.selector}#{n}"
            out[name] = subscription.inbox.stats()
        return out

    def published(self) -> dict[str, dict[str, int]]:
        """What this participant has put, by key: ``count``, ``first_seq`` and ``last_seq``
        (for an observer's count of what reached it, ``cfot.link_record``)."""
        with self._lock:
            return {key: {"count": n, "first_seq": first, "last_seq": last} for key, (n, first, last) in self._published.items()}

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
                    reliability=zenoh.Reliability.BEST_EFFORT if self.best_effort else zenoh.Reliability.RELIABLE,
                )
            except zenoh.ZError as error:
                raise SessionError(f"could not declare a publisher on {key!r}: {error}") from error
            self._publishers[key] = publisher
        return publisher

    def publish(self, payload: Payload, *, step: int, iteration: int = 0, computing_next: bool = False) -> Message:
        """Stamp ``payload`` (next seq, now) and put it on this participant's key for its kind.

        ``computing_next``: the caller computes at once after this (rather than waiting
        for a message), so the CPU is yielded first for zenoh to send it.
        Returns the message sent. Raises InvalidMessage if this role does not publish
        that kind, or the message breaks the schema.
        """
        with self._lock:
            seq = max(self._seq, time.time_ns() // 1000) if self._seq_follows_clock else self._seq
            message = Message.create(
                payload, run=self.run, sender=self.sender, step=step, iteration=iteration,
                seq=seq, sent_at=self._clock(),
            )  # refuses a kind this role does not publish
            key = self._keys.get(message.kind)
            if key is None:
                key = self._keys[message.kind] = message_key(message)
            if self._closed:
                raise SessionError(f"{self.sender} is closed: cannot publish on {key!r}")
            data = encode(message)  # the key is the message's own (run, sender, kind): no check

            self._seq = seq + 1
            publisher = self._publisher(key, isinstance(payload, Heartbeat))
            try:
                publisher.put(data)
            except zenoh.ZError as error:
                raise SessionError(f"could not put on {key!r}: {error}") from error
            counts = self._published.get(key)
            if counts is None:
                self._published[key] = [1, seq, seq]
            else:
                counts[0] += 1
                counts[2] = seq
        # put() hands the message to zenoh's transmit thread, which the kernel tends to wake
        # on this CPU: a caller that computes on at once delays the send by up to a
        # scheduler tick (~1 ms measured). Yielding lets the transmit thread run first; a
        # caller that waits next needs no yield (one less switch: lockstep ~4 % faster).
        if computing_next:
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
            self._alarm.check()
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
        include_own: bool = True,
    ) -> Subscription:
        """Subscribe to ``selector``; messages go to ``callback``, or to the queue if None.

        With ``include_own=False`` this participant's own messages on a selector that
        matches them are dropped unread (``agent/*/command`` for an agent: the others').
        """
        inbox = inbox or Inbox(f"{self.sender} on {selector}")
        subscription = Subscription(
            self.session, selector, inbox=inbox, alarm=self._alarm, callback=callback,
            capacity=capacity, skip_prefix=None if include_own else f"{ROOT}/{self.run}/{self.sender}/",
            faults=self.faults.link(selector), heard=None if self.silence is None else self.silence.heard,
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
            if self.silence is not None:
                self.silence.presence(parse_key(key).sender, alive)
            if not alive:
                sender = parse_key(key).sender
                with self._lock:
                    subscriptions = list(self._subscriptions)
                for subscription in subscriptions:
                    subscription.inbox.forget(sender, self.run)
            if on_change is not None:
                on_change(key, alive)

        presence = Presence(self.session, self.run, changed, alarm=self._alarm)
        with self._lock:
            self._presences.append(presence)
        return presence

    def interrupt(self, reason: str) -> None:
        """Tell the participant to stop: every wait of its subscriptions and presences, now
        or later, raises Interrupted(reason). Safe from any thread (a signal's watcher)."""
        self._alarm.interrupt(reason)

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
        self._alarm.close()
        if self.silence is not None:
            self.silence.close()
        for publisher in publishers:
            publisher.undeclare()
        if token is not None:
            token.undeclare()

    def __enter__(self) -> Participant:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
