"""What an observer of a run has seen of it: participants, traffic per key, the negotiation per step.

Pure bookkeeping, fed with what came and when (no socket, no clock of its own): the
live monitor feeds it from a zenoh session (``cfot.tap``), ``cfot inspect`` from a
recording, so both print the same figures. For each key: messages and bytes, their
rates, the one-way latency (receive time minus the message's ``sent_at``: the two
hosts' clocks apart count in it), the messages known lost and the refusals by reason.
For each step: the ADMM iterations, the last iteration's primal and dual residuals,
the negotiation's wall time and the reused predictions (the coordinator's
``ObjectCommand``), and the object's tracking error (its distance from the planned
path, from the ``PlantState``, where the path is known).

Messages known lost ("gaps"). A sender's ``seq`` is its clock in microseconds, strictly
increasing but not consecutive, so the wire cannot say how many messages were lost
between two of a stream. The numbering of the negotiation can: a key that carries one
message a step (states, commands) loses one for each step it skips, a key of one
message an iteration (plans from iteration 0, predictions from 1) one for each
iteration it skips within a step, and at least one for each step it skips. A repeat
(the plant saying its last word again) is no gap. This is a lower bound, and it is
exact for a lockstep run.
"""

from __future__ import annotations

import threading
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cfot.protocol.errors import KeyFormatError
from cfot.protocol.keys import parse_key
from cfot.protocol.messages import Message, ObjectCommand, PlantState, kind_info

LATENCY_SAMPLES = 20_000  # per key, the latencies kept (the newest): the median and p99 are of the last 20,000 messages
RECENT_S = 2.0  # s, the window of the "recent" rates
PER_ITERATION = {"plan": 0, "prediction": 1}  # topics of one message per ADMM iteration, and their first iteration
PER_STEP = ("state", "command", "control")  # topics of one message per step


def gaps_between(topic: str, last: tuple[int, int] | None, now: tuple[int, int]) -> int:
    """Messages known lost on a key of ``topic`` between two that came, each (step, iteration)."""
    if last is None:
        return 0
    (last_step, last_iteration), (step, iteration) = last, now
    if step < last_step:
        return 0
    if topic in PER_ITERATION:
        if step == last_step:
            return max(0, iteration - last_iteration - 1)
        return (step - last_step - 1) + max(0, iteration - PER_ITERATION[topic])
    if topic in PER_STEP:
        return max(0, step - last_step - 1)
    return 0


@dataclass
class KeyTraffic:
    """What came on one key."""

    kind: str = ""
    sender: str = ""
    count: int = 0
    bytes: int = 0
    first_ns: int = 0
    last_ns: int = 0
    gaps: int = 0
    refused: Counter = field(default_factory=Counter)
    latencies: deque = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))
    recent: deque = field(default_factory=deque)  # (receive ns, bytes) within RECENT_S of the last
    position: tuple[int, int] | None = None  # (step, iteration) of the last message


@dataclass
class StepFigures:
    """The negotiation of one step, as the coordinator's ObjectCommand tells it."""

    iterations: int
    primal_residual: float | None
    dual_residual: float | None
    step_ms: float
    reused: int


def _percentile(values, q: float) -> float | None:
    return float(np.percentile(np.fromiter(values, float), q)) if len(values) else None


class Traffic:
    """The observer's account of a run. Feed it with :meth:`message` and :meth:`liveliness`
    (from one thread); read it with :meth:`snapshot` (from any).

    ``path``: the planned path [P, 2] of the object (``cfot.summary.planned_path``), for the
    tracking error; None: not reported.
    """

    def __init__(self, run: str, path: np.ndarray | None = None) -> None:
        self.run = run
        self.path = None if path is None else np.asarray(path, float)
        self.keys: dict[str, KeyTraffic] = {}
        self.refused: Counter = Counter()
        self.alive: dict[str, bool] = {}
        self.joined_ns: dict[str, int] = {}
        self.heard_ns: dict[str, int] = {}
        self.sent_by: Counter = Counter()
        self.steps: dict[int, StepFigures] = {}
        self.tracking: dict[int, float] = {}
        self.plant_done = False
        self.start_ns: int | None = None
        self.now_ns = 0
        self._lock = threading.Lock()  # fed from the tap's thread, read from the display's

    def _clock(self, ns: int) -> None:
        if self.start_ns is None:
            self.start_ns = ns
        self.now_ns = max(self.now_ns, ns)

    def liveliness(self, key: str, alive: bool, receive_ns: int) -> None:
        """A token appeared (``alive``) or went away."""
        with self._lock:
            self._liveliness(key, alive, receive_ns)

    def _liveliness(self, key: str, alive: bool, receive_ns: int) -> None:
        self._clock(receive_ns)
        try:
            sender = parse_key(key).sender
        except KeyFormatError:
            return
        self.alive[sender] = alive
        if alive:
            self.joined_ns.setdefault(sender, receive_ns)

    def message(self, key: str, data: bytes, receive_ns: int, message: Message | None, refusal: object = None, detail: str = "") -> None:
        """A sample ``data`` on ``key``: the message it held, or the reason it was refused (a Reject)."""
        with self._lock:
            self._message(key, len(data), receive_ns, message, getattr(refusal, "value", refusal))

    def _message(self, key: str, size: int, receive_ns: int, message: Message | None, refusal: str | None) -> None:
        self._clock(receive_ns)
        entry = self.keys.get(key)
        if entry is None:
            entry = self.keys[key] = KeyTraffic()
        if message is None:
            reason = refusal or "refused"
            entry.refused[reason] += 1
            self.refused[reason] += 1
            return
        header = message.header
        if entry.count == 0:
            entry.first_ns = receive_ns
            entry.kind = type(message.payload).__name__
            entry.sender = header.sender
        entry.count += 1
        entry.bytes += size
        entry.last_ns = receive_ns
        entry.latencies.append(receive_ns / 1e9 - header.sent_at)
        entry.recent.append((receive_ns, size))
        while entry.recent and entry.recent[0][0] < receive_ns - RECENT_S * 1e9:
            entry.recent.popleft()
        topic = kind_info(message.kind).topic
        now = (header.step, header.iteration)
        entry.gaps += gaps_between(topic, entry.position, now)
        if entry.position is None or now > entry.position:
            entry.position = now
        self.heard_ns[header.sender] = receive_ns
        self.sent_by[header.sender] += 1
        payload = message.payload
        if isinstance(payload, ObjectCommand):
            self.steps[header.step] = StepFigures(
                iterations=int(payload.iterations),
                primal_residual=float(payload.primal_residuals[-1]) if payload.primal_residuals.size else None,
                dual_residual=float(payload.dual_residuals[-1]) if payload.dual_residuals.size else None,
                step_ms=1e3 * float(payload.step_seconds),
                reused=int(round(float(payload.reused_predictions.sum()))),
            )
        elif isinstance(payload, PlantState):
            if payload.done:
                self.plant_done = True
            if self.path is not None:
                from cfot.plant.reference import cross_track_error

                self.tracking[header.step] = float(cross_track_error(payload.object_state[None, :2], self.path)[0])

    @property
    def ended(self) -> bool:
        """The plant has said its last word and every participant seen has left."""
        return self.plant_done and bool(self.alive) and not any(self.alive.values())

    def snapshot(self) -> dict[str, Any]:
        """Every figure, as plain JSON values (times in s since the first event, rates per s)."""
        with self._lock:
            return self._snapshot()

    def _snapshot(self) -> dict[str, Any]:
        start = self.start_ns or 0
        now = self.now_ns
        keys = {}
        for key, e in sorted(self.keys.items()):
            span = (e.last_ns - e.first_ns) / 1e9
            recent_ns = [t for t, _ in e.recent if t >= now - RECENT_S * 1e9]
            keys[key] = {
                "kind": e.kind,
                "sender": e.sender,
                "count": e.count,
                "bytes": e.bytes,
                "rate_hz": (e.count - 1) / span if span > 0 else 0.0,
                "bytes_per_s": e.bytes * (e.count - 1) / e.count / span if span > 0 else 0.0,
                "recent_rate_hz": len(recent_ns) / RECENT_S,
                "recent_bytes_per_s": sum(b for t, b in e.recent if t >= now - RECENT_S * 1e9) / RECENT_S,
                "latency_ms": {
                    "median": None if not e.latencies else 1e3 * _percentile(e.latencies, 50),
                    "p99": None if not e.latencies else 1e3 * _percentile(e.latencies, 99),
                },
                "gaps": e.gaps,
                "refused": dict(sorted(e.refused.items())),
            }
        senders = sorted(set(self.alive) | set(self.heard_ns))
        participants = {
            s: {
                "alive": self.alive.get(s, False),
                "joined_s": None if s not in self.joined_ns else (self.joined_ns[s] - start) / 1e9,
                "last_heard_s": None if s not in self.heard_ns else (self.heard_ns[s] - start) / 1e9,
                "last_heard_ago_s": None if s not in self.heard_ns else (now - self.heard_ns[s]) / 1e9,
                "messages": self.sent_by.get(s, 0),
            }
            for s in senders
        }
        order = sorted(self.steps)
        figures = [self.steps[k] for k in order]
        steps = {
            "count": len(order),
            "step": order,
            "iterations": [f.iterations for f in figures],
            "primal_residual": [f.primal_residual for f in figures],
            "dual_residual": [f.dual_residual for f in figures],
            "step_ms": [f.step_ms for f in figures],
            "reused_predictions": [f.reused for f in figures],
            "tracking_error_m": [self.tracking.get(k + 1) for k in order],  # the state the step's commands led to
        }
        if figures:
            ms = [f.step_ms for f in figures]
            iterations = [f.iterations for f in figures]
            steps["summary"] = {
                "iterations_median": float(np.median(iterations)),
                "iterations_max": int(max(iterations)),
                "step_ms_median": float(np.median(ms)),
                "step_ms_p99": float(np.percentile(ms, 99)),
                "reused_predictions": int(sum(f.reused for f in figures)),
                "tracking_error_m_max": max((v for v in self.tracking.values()), default=None),
            }
        return {
            "run": self.run,
            "observed_s": (now - start) / 1e9,
            "ended": self.ended,
            "participants": participants,
            "keys": keys,
            "refused": {"total": sum(self.refused.values()), "by_reason": dict(sorted(self.refused.items()))},
            "gaps": sum(e.gaps for e in self.keys.values()),
            "steps": steps,
        }
