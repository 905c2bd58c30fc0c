"""The exceptions of the wire layer, and the reasons a received message is dropped.

Everything the package raises derives from :class:`ProtocolError`; errors from zenoh
(``zenoh.ZError``) are re-raised as one of ours, carrying the evidence (the endpoint,
the file, zenoh's own message).
"""

from __future__ import annotations

import enum


class Reject(enum.Enum):
    """Why a received message was refused (or, for stale and overflow, dropped by an inbox).

    ``value`` is the short code used in logs and drop counters; ``doc`` says what it means.
    """

    TOO_LARGE = (
        "too_large",
        "Over a size limit: payload bytes, array elements, string length or a dimension "
        "cap.",
    )
    NOT_MSGPACK = ("not_msgpack", "The bytes are not one complete msgpack object.")
    NOT_A_MAP = ("not_a_map", "The message (or its payload) is not a msgpack map.")
    MISSING_FIELD = (
        "missing_field",
        "A required field (header, payload or array descriptor) is absent.",
    )
    UNKNOWN_FIELD = (
        "unknown_field",
        "A field not in the schema of this kind and version is present.",
    )
    WRONG_SCHEMA = ("wrong_schema", "The `schema` version is not the one this build speaks.")
    UNKNOWN_KIND = ("unknown_kind", "The `kind` is not one of `Kind`.")
    WRONG_TYPE = (
        "wrong_type",
        "A field has the wrong msgpack type (a string where a float belongs, ...).",
    )
    BAD_DTYPE = ("bad_dtype", "An array's dtype is not one of the dtypes its field allows.")
    SHAPE_MISMATCH = (
        "shape_mismatch",
        "An array's shape contradicts its spec, or a symbolic dimension disagrees between "
        "fields.",
    )
    NON_FINITE = ("non_finite", "A float or an array element is NaN or infinite.")
    NEGATIVE = (
        "negative",
        "A count that must be >= 0 (step, iteration, seq, ...) is negative.",
    )
    BAD_VALUE = (
        "bad_value",
        "A value outside its domain: malformed run id or sender, an index out of range, a "
        "string not among its choices.",
    )
    BAD_KEY = (
        "bad_key",
        "The key expression the message came on is not a key of this protocol.",
    )
    RUN_MISMATCH = ("run_mismatch", "The `run` in the header is not the run in the key.")
    SENDER_MISMATCH = (
        "sender_mismatch",
        "The `sender` is not the participant the key names (or a payload's `asv` / `role` "
        "is not the sender's).",
    )
    KIND_MISMATCH = (
        "kind_mismatch",
        "This kind is not carried on this key's topic, or not published by this role.",
    )
    STALE = (
        "stale",
        "Inbox only: a duplicate or out-of-order message (seq not above the last one "
        "seen).",
    )
    SEQ_AHEAD = (
        "seq_ahead",
        "Inbox only: a seq beyond the receiver's clock (microseconds since the epoch) by more "
        "than SEQ_SKEW: no sender's clock runs that far ahead, and accepting it would lock the real one out.",
    )
    OVERFLOW = (
        "overflow",
        "Inbox only: the receiver's queue was full and the oldest message was dropped.",
    )
    OVER_LIMITS = (
        "over_limits",
        "Plant only: an AsvCommand asks for more thrust or tow force than the vessel's "
        "thrusters give (Table 2): no controller sends one; the step goes on without it.",
    )
    INTERNAL = (
        "internal",
        "The validator itself failed on this input: a bug in this package, to be "
        "reported.",
    )

    def __new__(cls, code: str, doc: str) -> Reject:
        member = object.__new__(cls)
        member._value_ = code
        member.doc = doc
        return member


class ProtocolError(Exception):
    """Root of every exception raised by the ``protocol`` package."""


class InvalidMessage(ProtocolError):
    """A message (being built or being decoded) breaks the schema.

    Attributes:
        reason: Which rule it breaks.
        detail: What was found, naming the field.
    """

    def __init__(self, reason: Reject, detail: str) -> None:
        super().__init__(f"{reason.value}: {detail}")
        self.reason = reason
        self.detail = detail


class RejectedMessage(InvalidMessage):
    """Raised by :func:`cfot.protocol.codec.decode` on bytes that are not a valid message."""


class KeyFormatError(ProtocolError, ValueError):
    """A key expression, run id, role, index or sender name is malformed."""


class ConfigError(ProtocolError):
    """A zenoh configuration (file, endpoint or flag) cannot be used."""


class SessionError(ProtocolError):
    """Zenoh refused to open a session or to declare an entity."""


class Interrupted(SessionError):
    """The participant was told to stop (``Participant.interrupt``) while it waited, or before."""


class ReceiveTimeout(ProtocolError, TimeoutError):
    """Nothing arrived within the bound a caller gave (the message says what and how long)."""
