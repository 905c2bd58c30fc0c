"""The wire layer of cfot: messages, their msgpack codec and validation, keys, sessions.

See ``protocol/README.md`` for every key and field, who publishes and who listens.
"""

from cfot.protocol.codec import decode, encode
from cfot.protocol.errors import (
    ConfigError,
    InvalidMessage,
    KeyFormatError,
    ProtocolError,
    Interrupted,
    ReceiveTimeout,
    Reject,
    RejectedMessage,
    SessionError,
)
from cfot.protocol.inbox import DropStats, Inbox
from cfot.protocol.keys import KeyParts, parse_key
from cfot.protocol.messages import (
    Action,
    AsvCommand,
    AsvPrediction,
    CoordinatorPlan,
    Header,
    Heartbeat,
    Kind,
    Message,
    ObjectCommand,
    PlantState,
    Role,
    StepControl,
)
from cfot.protocol.schema import MAX_PAYLOAD_BYTES, SCHEMA_VERSION
from cfot.protocol.session import (
    ConnectionSettings,
    Participant,
    Presence,
    Subscription,
    add_connection_arguments,
    open_session,
    zenoh_config,
)

__all__ = [
    "MAX_PAYLOAD_BYTES",
    "SCHEMA_VERSION",
    "Action",
    "AsvCommand",
    "AsvPrediction",
    "ConfigError",
    "ConnectionSettings",
    "CoordinatorPlan",
    "DropStats",
    "Header",
    "Heartbeat",
    "Inbox",
    "InvalidMessage",
    "KeyFormatError",
    "KeyParts",
    "Kind",
    "Message",
    "ObjectCommand",
    "Participant",
    "PlantState",
    "Presence",
    "ProtocolError",
    "Interrupted",
    "ReceiveTimeout",
    "Reject",
    "RejectedMessage",
    "Role",
    "SessionError",
    "StepControl",
    "Subscription",
    "add_connection_arguments",
    "decode",
    "encode",
    "open_session",
    "parse_key",
    "zenoh_config",
]
