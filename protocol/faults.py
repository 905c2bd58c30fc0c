"""Message faults, seeded and reproducible: a lossy radio link between two vessels.

A :class:`FaultPlan` is a list of :class:`FaultRule`: who sends, who receives, which
topic, when (a window of simulated seconds), and what happens to the samples
(:class:`Fault`: drop, delay with jitter, duplicate, reorder). The faults are injected
at the receiving participant, on the raw samples a subscription takes from zenoh,
before its :class:`~protocol.inbox.Inbox` checks them: a duplicate is refused there as
``stale``, as a replayed radio frame would be.

Every subscription of a participant has a :class:`FaultLink`. Its random draws come
from one generator per (seed, receiver, subscription, key): zenoh keeps the order of
one key's samples, not the order across keys, so a stream per key makes the n-th
sample of a key meet the same draws on every run with the same seed (a run in
lockstep is reproducible). Each sample takes four draws whatever the rules say, so
that a rule's window opening does not shift the draws of the samples after it.
"""

from __future__ import annotations

import fnmatch
import heapq
import itertools
import math
import random
import threading
import time
import tomllib
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from cfot.protocol.errors import ConfigError, KeyFormatError
from cfot.protocol.keys import parse_key

FAULTS = ("drop", "delay", "duplicate", "reorder")  # what a rule can do to a sample, in the order applied
REORDER_HOLD = 0.05  # s, the longest a sample held back for reordering waits for a sample to pass it
MAX_DELAY = 60.0  # s, the longest delay (and delay + jitter) a rule may ask for
MAX_EVENTS = 100_000  # fault events a participant keeps for its log; the counts go on beyond
RULE_KEYS = ("sender", "receiver", "topic", "from", "until", *FAULTS)


class FaultError(ConfigError):
    """A fault setting or a faults file that cannot be used; the message names the key."""


@dataclass(frozen=True)
class Fault:
    """What happens to each sample a rule applies to (every probability in [0, 1])."""

    drop: float = 0.0
    """Probability that the sample is lost."""
    delay: float = 0.0
    """s the sample is held before the reader may take it."""
    jitter: float = 0.0
    """s, up to which a uniformly drawn extra delay is added (samples may then overtake)."""
    duplicate: float = 0.0
    """Probability that the sample arrives twice (the copy right after it)."""
    reorder: float = 0.0
    """Probability that the sample is held until the next one on its subscription has passed it
    (at most REORDER_HOLD s: then it was only late)."""

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 <= value <= 1.0):
                raise FaultError(f"{name}: expected a probability in [0, 1], got {value!r}")
        for name in ("delay", "jitter"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise FaultError(f"{name}: expected a finite number of seconds >= 0, got {value!r}")
        if self.delay + self.jitter > MAX_DELAY:
            raise FaultError(f"delay: {self.delay} s with a jitter of {self.jitter} s is over {MAX_DELAY} s")

    @property
    def active(self) -> bool:
        return any((self.drop, self.delay, self.jitter, self.duplicate, self.reorder))


@dataclass(frozen=True)
class FaultRule:
    """A fault on some links, in a window of simulated time."""

    fault: Fault
    sender: str = "*"
    """fnmatch pattern on the sender's name (``agent/*``, ``agent/2``, ``coordinator``)."""
    receiver: str = "*"
    """fnmatch pattern on the receiving participant's name."""
    topic: str = "*"
    """fnmatch pattern on the key's topic (``prediction``, ``plan``, ``command``, ``state``, ``control``, ``heartbeat``)."""
    start: float = 0.0
    """s of simulated time from which the rule applies (inclusive; ``from`` in a file)."""
    until: float = math.inf
    """s of simulated time until which the rule applies (exclusive)."""

    def applies(self, sender: str, receiver: str, topic: str, t: float) -> bool:
        return (
            self.start <= t < self.until
            and fnmatch.fnmatchcase(receiver, self.receiver)
            and fnmatch.fnmatchcase(sender, self.sender)
            and fnmatch.fnmatchcase(topic, self.topic)
        )


@dataclass(frozen=True)
class FaultPlan:
    """Every fault rule of a run, and the seed of their draws."""

    rules: tuple[FaultRule, ...] = ()
    seed: int = 0

    @property
    def active(self) -> bool:
        return any(rule.fault.active for rule in self.rules)

    def for_receiver(self, receiver: str) -> tuple[FaultRule, ...]:
        """The rules that may apply to samples ``receiver`` takes."""
        return tuple(r for r in self.rules if r.fault.active and fnmatch.fnmatchcase(receiver, r.receiver))


def parse_delay(text: str) -> tuple[float, float]:
    """``"SECONDS[:JITTER]"`` as (delay, jitter); FaultError if it is not that."""
    head, colon, tail = str(text).partition(":")
    try:
        delay, jitter = float(head), float(tail) if colon else 0.0
    except ValueError:
        raise FaultError(f"expected SECONDS or SECONDS:JITTER, got {text!r}") from None
    if not (math.isfinite(delay) and delay >= 0.0 and math.isfinite(jitter) and jitter >= 0.0):
        raise FaultError(f"expected SECONDS[:JITTER], each finite and >= 0, got {text!r}")
    if delay + jitter > MAX_DELAY:
        raise FaultError(f"{text!r}: more than {MAX_DELAY} s")
    return delay, jitter


def _number(value: object, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise FaultError(f"{where}.{key}: expected a finite number, got {value!r}")
    return float(value)


def _pattern(value: object, key: str, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise FaultError(f"{where}.{key}: expected a non-empty pattern string, got {value!r}")
    return value


def parse_rule(table: Mapping[str, object], where: str) -> FaultRule:
    """One ``[[rule]]`` table of a faults file; FaultError naming ``where`` and the key."""
    for key in table:
        if key not in RULE_KEYS:
            raise FaultError(f"{where}.{key}: unknown key; valid keys are {', '.join(RULE_KEYS)}")
    if not any(key in table for key in FAULTS):
        raise FaultError(f"{where}: no fault; give at least one of {', '.join(FAULTS)}")
    values: dict[str, float] = {}
    for key in ("drop", "duplicate", "reorder"):
        if key in table:
            values[key] = _number(table[key], key, where)
    if "delay" in table:
        delay = table["delay"]
        if isinstance(delay, str):
            try:
                values["delay"], values["jitter"] = parse_delay(delay)
            except FaultError as error:
                raise FaultError(f"{where}.delay: {error}") from None
        else:
            values["delay"] = _number(delay, "delay", where)
    try:
        fault = Fault(**values)
    except FaultError as error:
        raise FaultError(f"{where}.{error}") from None
    start = _number(table.get("from", 0.0), "from", where)
    until = _number(table["until"], "until", where) if "until" in table else math.inf
    if not until > start:
        raise FaultError(f"{where}.until: the window [from, until) is empty: from {start}, until {until}")
    return FaultRule(
        fault=fault,
        sender=_pattern(table.get("sender", "*"), "sender", where),
        receiver=_pattern(table.get("receiver", "*"), "receiver", where),
        topic=_pattern(table.get("topic", "*"), "topic", where),
        start=start,
        until=until,
    )


def load_rules(path: str | Path) -> tuple[FaultRule, ...]:
    """The rules of a faults file (TOML: ``[[rule]]`` tables); FaultError ``FILE: key: ...``."""
    source = str(path)
    try:
        with open(path, "rb") as file:
            data = tomllib.load(file)
    except tomllib.TOMLDecodeError as error:
        raise FaultError(f"{source}: TOML syntax error: {error}") from error
    except UnicodeDecodeError as error:
        raise FaultError(f"{source}: not UTF-8 text: {error}") from error
    except OSError as error:
        raise FaultError(f"{source}: cannot be read: {error.strerror or error}") from error
    for key in data:
        if key != "rule":
            raise FaultError(f"{source}: {key}: unknown key; a faults file holds [[rule]] tables only")
    tables = data.get("rule", [])
    if not isinstance(tables, list) or not all(isinstance(t, Mapping) for t in tables):
        raise FaultError(f"{source}: rule: expected an array of tables ([[rule]]), got {tables!r}")
    rules = []
    for i, table in enumerate(tables):
        try:
            rules.append(parse_rule(table, f"rule[{i}]"))
        except FaultError as error:
            raise FaultError(f"{source}: {error}") from None
    return tuple(rules)


class _Odds(NamedTuple):
    """The rules that apply to one sample, combined (not checked again: each rule was)."""

    drop: float
    delay: float
    jitter: float
    duplicate: float
    reorder: float


@dataclass
class _Stream:
    """One key's samples on one link: their generator and how many have come."""

    rng: random.Random
    count: int = 0


@dataclass(order=True)
class _Held:
    due: float
    order: int
    key: str = field(compare=False)
    data: bytes = field(compare=False)


class FaultInjector:
    """The faults one participant's subscriptions inject, and the record of what they did.

    ``clock`` is monotonic wall time (when a delayed sample is due); the simulated time
    of the windows is what the participant was last told (:meth:`set_time`).
    """

    def __init__(self, plan: FaultPlan, receiver: str, clock: Callable[[], float] = time.monotonic) -> None:
        self.plan = plan
        self.receiver = receiver
        self.rules = plan.for_receiver(receiver)
        self.clock = clock
        self.started = clock()
        self.time = 0.0  # s, simulated: the windows' time
        self._lock = threading.Lock()
        self.counts: Counter[str] = Counter()
        self.events: list[dict] = []

    @property
    def active(self) -> bool:
        return bool(self.rules)

    def set_time(self, t: float) -> None:
        self.time = float(t)

    def link(self, selector: str) -> FaultLink | None:
        """The link of a subscription to ``selector``, or None if no rule can touch it."""
        return FaultLink(self, selector) if self.rules else None

    def fault_of(self, key: str) -> tuple[_Odds, str]:
        """What the rules that apply now do to a sample on ``key`` (several combine), and its sender."""
        try:
            parts = parse_key(key)
            sender, topic = parts.sender, parts.topic
        except KeyFormatError:  # the inbox refuses it; the link may still lose it
            sender, topic = "?", key.rsplit("/", 1)[-1]
        drop = duplicate = reorder = 1.0  # probabilities that nothing happens
        delay = jitter = 0.0
        for rule in self.rules:
            if rule.applies(sender, self.receiver, topic, self.time):
                f = rule.fault
                drop, duplicate, reorder = drop * (1 - f.drop), duplicate * (1 - f.duplicate), reorder * (1 - f.reorder)
                delay, jitter = delay + f.delay, jitter + f.jitter
        return _Odds(drop=1 - drop, delay=delay, jitter=jitter, duplicate=1 - duplicate, reorder=1 - reorder), sender

    def record(self, fault: str, key: str, sender: str, n: int, **extra: object) -> None:
        with self._lock:
            self.counts[fault] += 1
            if len(self.events) < MAX_EVENTS:
                event = {"t": self.time, "wall": round(self.clock() - self.started, 6), "fault": fault}
                self.events.append(event | {"receiver": self.receiver, "sender": sender, "key": key, "n": n} | extra)

    def totals(self) -> dict[str, int]:
        with self._lock:
            return {fault: self.counts.get(fault, 0) for fault in FAULTS}


class FaultLink:
    """The faults on one subscription: every sample it takes passes through :meth:`admit`.

    Released samples come back as ``(key, bytes)`` lists, in the order the reader is to
    take them; held ones (delayed, or held back to be reordered) come out of
    :meth:`due` once their time has come, and :meth:`next_due` says when that is, so
    that a reader's wait ends then. Thread-safe (a callback subscription's samples come
    on zenoh's threads).
    """

    def __init__(self, injector: FaultInjector, selector: str) -> None:
        self.injector = injector
        self.selector = selector
        self._lock = threading.Lock()
        self._streams: dict[str, _Stream] = {}
        self._delayed: list[_Held] = []  # a heap by due time
        self._order = itertools.count()
        self._held: tuple[float, list[tuple[str, bytes]], float] | None = None  # (until, the samples, their delay) held back to be reordered

    def _stream(self, key: str) -> _Stream:
        stream = self._streams.get(key)
        if stream is None:
            injector = self.injector
            seed = f"cfot-faults|{injector.plan.seed}|{injector.receiver}|{self.selector}|{key}"
            stream = self._streams[key] = _Stream(random.Random(seed))
        return stream

    def admit(self, key: str, data: bytes) -> list[tuple[str, bytes]]:
        """A sample taken from zenoh: what the reader may take now (it, a copy, a sample it passed, or nothing)."""
        injector = self.injector
        now = injector.clock()
        with self._lock:
            out = self._due(now)
            stream = self._stream(key)
            n, stream.count = stream.count, stream.count + 1
            rng = stream.rng
            u_drop, u_duplicate, u_reorder, u_jitter = rng.random(), rng.random(), rng.random(), rng.random()
            fault, sender = injector.fault_of(key)
            if u_drop < fault.drop:
                injector.record("drop", key, sender, n)
                return out
            arrival = [(key, data)]
            if u_duplicate < fault.duplicate:
                injector.record("duplicate", key, sender, n)
                arrival.append((key, data))
            delay = fault.delay + fault.jitter * u_jitter
            if delay > 0.0:
                injector.record("delay", key, sender, n, seconds=round(delay, 6))
            passed = None
            if self._held is not None:  # this arrival passes the one held back
                passed, self._held = self._held, None
            elif u_reorder < fault.reorder:
                injector.record("reorder", key, sender, n)
                self._held = (now + REORDER_HOLD, arrival, delay)
                return out
            out += self._delay(arrival, delay, now)
            if passed is not None:
                out += self._delay(passed[1], passed[2], now)
            return out

    def _delay(self, samples: list[tuple[str, bytes]], delay: float, now: float) -> list[tuple[str, bytes]]:
        """The samples if ``delay`` is none; else nothing now, and the samples into the heap, due ``delay`` s on."""
        if delay <= 0.0:
            return samples
        for key, data in samples:
            heapq.heappush(self._delayed, _Held(now + delay, next(self._order), key, data))
        return []

    def _due(self, now: float) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = []
        if self._held is not None and self._held[0] <= now:  # nothing passed it in time: it was only late
            (_, samples, delay), self._held = self._held, None
            out += self._delay(samples, delay, now)
        while self._delayed and self._delayed[0].due <= now:
            item = heapq.heappop(self._delayed)
            out.append((item.key, item.data))
        return out

    def due(self) -> list[tuple[str, bytes]]:
        """The held samples whose time has come, in order."""
        if not self._delayed and self._held is None:  # no lock: a look that a concurrent admit can only make stale
            return []
        with self._lock:
            return self._due(self.injector.clock())

    def next_due(self) -> float:
        """When the next held sample is due (monotonic s; inf if none is held)."""
        with self._lock:
            times = [self._delayed[0].due] if self._delayed else []
            if self._held is not None:
                times.append(self._held[0])
            return min(times, default=math.inf)


__all__ = [
    "FAULTS",
    "REORDER_HOLD",
    "Fault",
    "FaultError",
    "FaultInjector",
    "FaultLink",
    "FaultPlan",
    "FaultRule",
    "load_rules",
    "parse_delay",
    "parse_rule",
]
