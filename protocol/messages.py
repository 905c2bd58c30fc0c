"""The message vocabulary: the header, one payload dataclass per kind, and the Message.

A kind is one declaration: a frozen dataclass of :func:`cfot.protocol.schema.wire` fields,
registered with :func:`message_kind` (its number, the topic it travels on, who
publishes it, who listens). Encoding, validation and the README tables follow from it.
"""

from __future__ import annotations

import dataclasses
import enum
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from cfot.protocol.errors import InvalidMessage, Reject
from cfot.protocol.keys import MAX_ASVS, ROLES, TOPICS, check_run_id, parse_sender
from cfot.protocol.schema import (
    SCHEMA_VERSION,
    Array,
    Bool,
    Exactly,
    Float,
    Int,
    IntChoice,
    Spec,
    Str,
    normalise,
    quick_build,
    wire,
    wire_fields,
)

STATE_UNITS = "m, m, rad, m/s, m/s, rad/s"
POSE_UNITS = "m, m, rad"
FORCE_UNITS = "N, N, N m"


class Kind(enum.IntEnum):
    """The kinds of message; the number is what goes on the wire."""

    PLANT_STATE = 1
    ASV_PREDICTION = 2
    COORDINATOR_PLAN = 3
    ASV_COMMAND = 4
    OBJECT_COMMAND = 5
    STEP_CONTROL = 6
    HEARTBEAT = 7


class Role(enum.StrEnum):
    """The participant roles (see :data:`cfot.protocol.keys.ROLES`)."""

    PLANT = "plant"
    COORDINATOR = "coordinator"
    AGENT = "agent"
    MONITOR = "monitor"


class Action(enum.StrEnum):
    """What a :class:`StepControl` announces."""

    BEGIN = "begin"
    ITERATE = "iterate"
    END = "end"


@dataclass(frozen=True)
class KindInfo:
    """The declaration of one kind."""

    kind: Kind
    payload_type: type[Payload]
    topic: str
    publishers: tuple[str, ...]
    listeners: tuple[str, ...]
    index_fields: tuple[str, ...]
    """Payload fields that must equal the sender's index (an agent's ``asv``)."""
    role_fields: tuple[str, ...]
    """Payload fields that must equal the sender's role (a heartbeat's ``role``)."""


_KINDS: dict[Kind, KindInfo] = {}


def message_kind(
    kind: Kind,
    *,
    topic: str,
    publishers: tuple[str, ...],
    listeners: tuple[str, ...],
    index_fields: tuple[str, ...] = (),
    role_fields: tuple[str, ...] = (),
) -> Callable[[type[Payload]], type[Payload]]:
    """Register a payload dataclass as the payload of ``kind``."""

    def register(cls: type[Payload]) -> type[Payload]:
        if kind in _KINDS:
            raise ValueError(f"kind {kind!r} is declared twice")
        for role in publishers:
            if topic not in TOPICS[role]:
                raise ValueError(f"{kind!r}: role {role!r} has no topic {topic!r} in keys.TOPICS")
            if kind_on_topic(role, topic) is not None:
                raise ValueError(f"{kind!r}: {role!r} already publishes a kind on {topic!r}")
        cls.KIND = kind
        _KINDS[kind] = KindInfo(kind, cls, topic, publishers, listeners, index_fields, role_fields)
        return cls

    return register


def kind_info(kind: Kind) -> KindInfo:
    """The declaration of ``kind``."""
    return _KINDS[kind]


def all_kinds() -> tuple[KindInfo, ...]:
    """Every declared kind, in numeric order."""
    return tuple(_KINDS[k] for k in sorted(_KINDS))


def kind_on_topic(role: str, topic: str) -> Kind | None:
    """The kind a participant of ``role`` publishes on ``topic``, if any."""
    for info in _KINDS.values():
        if info.topic == topic and role in info.publishers:
            return info.kind
    return None


class Payload:
    """Base of the payload dataclasses: checks its fields on construction.

    Arrays are stored as read-only C-ordered float64 copies. Equality compares arrays
    element by element.
    """

    KIND: ClassVar[Kind]

    def __post_init__(self) -> None:
        normalise(self, "payload")

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for name, _ in wire_fields(self):
            mine, theirs = getattr(self, name), getattr(other, name)
            if isinstance(mine, np.ndarray):
                if not np.array_equal(mine, theirs):
                    return False
            elif mine != theirs:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


def _check_sender(sender: str) -> None:
    parse_sender(sender)


@dataclass(frozen=True)
class Header:
    """The fields every message carries, ahead of its payload."""

    schema: int = wire(
        Exactly(SCHEMA_VERSION, Reject.WRONG_SCHEMA), "", "schema version of the message"
    )
    kind: Kind = wire(IntChoice(Kind, Reject.UNKNOWN_KIND), "", "the payload's kind (see Kind)")
    run: str = wire(Str(max_length=64, validator=check_run_id), "", "run id, [A-Za-z0-9_-]{1,64}")
    sender: str = wire(
        Str(max_length=32, validator=_check_sender), "",
        'who sent it: "plant", "coordinator", "agent/<i>", "monitor/<i>"',
    )
    step: int = wire(Int(), "steps", "time step k")
    iteration: int = wire(Int(), "", "ADMM iteration s (0 where not applicable)")
    seq: int = wire(Int(), "", "per-sender sequence number, strictly increasing")
    sent_at: float = wire(
        Float(minimum=0.0), "s", "sender's wall clock at sending, since the epoch"
    )

    def __post_init__(self) -> None:
        normalise(self, "header")


@dataclass(frozen=True)
class Message:
    """A header and the payload of its kind, checked against each other."""

    header: Header
    payload: Payload

    def __post_init__(self) -> None:
        if not isinstance(self.header, Header) or not isinstance(self.payload, Payload):
            raise InvalidMessage(Reject.WRONG_TYPE, "a Message is a Header and a Payload")
        info = kind_info(self.header.kind)
        if type(self.payload) is not info.payload_type:
            raise InvalidMessage(
                Reject.KIND_MISMATCH,
                f"header.kind is {self.header.kind.name}, payload is {type(self.payload).__name__}",
            )
        role, index = parse_sender(self.header.sender)
        if role not in info.publishers:
            raise InvalidMessage(
                Reject.KIND_MISMATCH, f"{self.header.sender} does not publish {info.kind.name}"
            )
        expected = {name: index for name in info.index_fields}
        expected |= {name: role for name in info.role_fields}
        for name, value in expected.items():
            found = getattr(self.payload, name)
            if found != value:
                raise InvalidMessage(
                    Reject.SENDER_MISMATCH,
                    f"payload.{name} is {found}, sender is {self.header.sender}",
                )

    @classmethod
    def create(
        cls,
        payload: Payload,
        *,
        run: str,
        sender: str,
        step: int,
        seq: int,
        iteration: int = 0,
        sent_at: float | None = None,
    ) -> Message:
        """Wrap ``payload`` in a header of the current schema (``sent_at`` defaults to now)."""
        fields = dict(
            schema=SCHEMA_VERSION,
            kind=payload.KIND,
            run=run,
            sender=sender,
            step=step,
            iteration=iteration,
            seq=seq,
            sent_at=time.time() if sent_at is None else sent_at,
        )
        # The quick path takes the kind as on the wire; the constructor words any refusal.
        header = quick_build(Header, {**fields, "kind": int(payload.KIND)}, "header")
        if header is None:
            header = Header(**fields)
        return cls(header, payload)

    @property
    def kind(self) -> Kind:
        return self.header.kind


# ---------------------------------------------------------------------------------------
# The kinds. Adding one: a dataclass below, a Kind number, a topic in keys.TOPICS,
# a row in README.md (the tests check the README lists every field), a schema bump.
# ---------------------------------------------------------------------------------------

@message_kind(
    Kind.PLANT_STATE, topic="state", publishers=("plant",),
    listeners=("coordinator", "agent", "monitor"),
)
@dataclass(frozen=True, eq=False)
class PlantState(Payload):
    """The measured states at the start of step k."""

    time: float = wire(Float(minimum=0.0), "s", "simulation time of the measurement")
    object_state: np.ndarray = wire(
        Array((6,)), STATE_UNITS,
        "object [north, east, yaw, u, v, r]: NED position and yaw, body-frame velocities",
    )
    asv_states: np.ndarray = wire(Array(("N", 6)), STATE_UNITS, "row i-1: ASV i, as object_state")
    obstacle_positions: np.ndarray = wire(
        Array(("Q", 2)), "m", "[north, east] of each moving obstacle"
    )
    done: bool = wire(Bool(), "", "the run has ended; participants stop after this message")


@message_kind(
    Kind.ASV_PREDICTION, topic="prediction", publishers=("agent",),
    listeners=("coordinator", "monitor"), index_fields=("asv",),
)
@dataclass(frozen=True, eq=False)
class AsvPrediction(Payload):
    """ASV i's answer at ADMM iteration s of step k."""

    asv: int = wire(Int(1, MAX_ASVS), "", "i, the ASV's index; equals the sender's index")
    states: np.ndarray = wire(
        Array(("H+1", 6)), STATE_UNITS, "predicted x_i(k..k+H|k); row 0 is the measured x_i(k)"
    )
    inputs: np.ndarray = wire(
        Array(("H", 3)), FORCE_UNITS, "predicted own-motion inputs tau_i(k..k+H-1|k), body frame"
    )
    dual: np.ndarray = wire(
        Array(("H", 3)), POSE_UNITS,
        "ADMM scaled dual u_i = lambda_i / rho over the horizon, per [north, east, yaw]",
    )
    primal_residual: float = wire(
        Float(minimum=0.0), "m (mixed with rad)", "2-norm of eta_i - z_i over the horizon"
    )
    dual_residual: float = wire(
        Float(minimum=0.0), "m (mixed with rad)", "2-norm of z_i^s - z_i^(s-1) over the horizon"
    )
    primal_tolerance: float = wire(Float(minimum=0.0), "m (mixed with rad)", "eps_pri,i")
    dual_tolerance: float = wire(Float(minimum=0.0), "m (mixed with rad)", "eps_dual,i")
    converged: bool = wire(Bool(), "", "both residuals are within their tolerances")


@message_kind(
    Kind.COORDINATOR_PLAN, topic="plan", publishers=("coordinator",),
    listeners=("plant", "agent", "monitor"),
)
@dataclass(frozen=True, eq=False)
class CoordinatorPlan(Payload):
    """The coordinator's answer at ADMM iteration s of step k (s = 0: the seed)."""

    object_states: np.ndarray = wire(
        Array(("H+1", 6)), STATE_UNITS, "object's predicted trajectory; row 0 is x(k)"
    )
    expected: np.ndarray = wire(
        Array(("N", "H", 3)), POSE_UNITS,
        "z_i: expected [north, east, yaw] of ASV i (row i-1) at k+1..k+H",
    )
    tow_forces: np.ndarray = wire(
        Array(("N", "H", 3)), FORCE_UNITS, "F_i^tow each ASV is to deliver, in its body frame"
    )
    formation_offsets: np.ndarray = wire(
        Array(("N", "H", 2)), "m", "commanded ASV position in the object's body frame [x, y]"
    )
    stop: bool = wire(Bool(), "", "these words are final: do step 3 only (or, realtime, the words answered last again) and apply the plan")


@message_kind(
    Kind.ASV_COMMAND, topic="command", publishers=("agent",),
    listeners=("plant", "agent", "monitor"), index_fields=("asv",),
)
@dataclass(frozen=True, eq=False)
class AsvCommand(Payload):
    """ASV i's actuation over step k, and the plan it comes from."""

    asv: int = wire(Int(1, MAX_ASVS), "", "i, the ASV's index; equals the sender's index")
    tau: np.ndarray = wire(
        Array((3,)), FORCE_UNITS, "own-motion input applied over step k, body frame"
    )
    tow: np.ndarray = wire(Array((3,)), FORCE_UNITS, "tow force delivered, ASV body frame")
    states: np.ndarray = wire(
        Array(("H+1", 6)), STATE_UNITS,
        "the applied plan x_i(k..k+H); the other ASVs keep clear of its positions in step k+1",
    )
    inputs: np.ndarray = wire(
        Array(("H", 3)), FORCE_UNITS,
        "the applied plan's own-motion inputs over k..k+H-1; the vessel's autopilot follows it while no command comes before the coordinator's first word (then it keeps formation)",
    )


@message_kind(
    Kind.OBJECT_COMMAND, topic="command", publishers=("coordinator",),
    listeners=("plant", "monitor"),
)
@dataclass(frozen=True, eq=False)
class ObjectCommand(Payload):
    """The force on the object over step k, and the negotiation's outcome."""

    tau: np.ndarray = wire(Array((3,)), FORCE_UNITS, "force on the object, its body frame")
    forces: np.ndarray = wire(
        Array(("H", 3)), FORCE_UNITS, "the allocated force over k..k+H-1 (row 0 is tau): the lines' while no command comes"
    )
    towline_tension: np.ndarray = wire(Array(("M",)), "N", "tension of each towline")
    towline_span: np.ndarray = wire(Array(("M",)), "m", "horizontal span D_H of each towline")
    towline_angle: np.ndarray = wire(Array(("M",)), "rad", "angle theta of each towline")
    formation_offsets: np.ndarray = wire(
        Array(("N", 2)), "m", "ASV i's (row i-1) position in the object's body frame [x, y]"
    )
    iterations: int = wire(Int(), "", "ADMM iterations used in step k")
    step_seconds: float = wire(Float(minimum=0.0), "s", "wall time of the negotiation")
    reused_predictions: np.ndarray = wire(
        Array(("N",)), "", "per ASV (row i-1): iterations of step k in which its last prediction stood in for a missing one"
    )
    primal_residuals: np.ndarray = wire(Array(("S",)), "", "per iteration: the largest primal residual r of the ASVs")
    dual_residuals: np.ndarray = wire(Array(("S",)), "", "per iteration: the largest dual residual s of the ASVs")
    primal_tolerances: np.ndarray = wire(Array(("S",)), "", "per iteration: the smallest primal tolerance eps_pri of the ASVs")
    dual_tolerances: np.ndarray = wire(Array(("S",)), "", "per iteration: the smallest dual tolerance eps_dual of the ASVs")


@message_kind(
    Kind.STEP_CONTROL, topic="control", publishers=("coordinator",),
    listeners=("plant", "agent", "monitor"),
)
@dataclass(frozen=True, eq=False)
class StepControl(Payload):
    """Step and iteration control; header.step and header.iteration say which."""

    action: Action = wire(Str(max_length=16, choices=Action), "", "begin, iterate or end")


@message_kind(
    Kind.HEARTBEAT, topic="heartbeat", publishers=ROLES, listeners=("monitor",),
    role_fields=("role",),
)
@dataclass(frozen=True, eq=False)
class Heartbeat(Payload):
    """A sign of life with a status line (liveliness tokens say who is present)."""

    role: Role = wire(Str(max_length=16, choices=Role), "", "the sender's role")
    status: str = wire(Str(), "", "free text: starting, ready, running, stopping, ...")


def payload_fields(kind: Kind) -> tuple[tuple[str, Spec], ...]:
    """``(name, spec)`` of each payload field of ``kind``."""
    return tuple((name, doc.spec) for name, doc in wire_fields(kind_info(kind).payload_type))


def header_fields() -> tuple[tuple[str, Spec], ...]:
    """``(name, spec)`` of each header field, in wire order."""
    return tuple((name, doc.spec) for name, doc in wire_fields(Header))


def with_header(message: Message, **header_changes: Any) -> Message:
    """A copy of ``message`` with some header fields changed (checked again)."""
    return Message(dataclasses.replace(message.header, **header_changes), message.payload)
