"""Key expressions of the protocol: build them, parse them, refuse malformed ones.

Every key lives under ``cfot/<run>/``::

    cfot/<run>/plant/state
    cfot/<run>/agent/<i>/prediction
    cfot/<run>/agent/<i>/command
    cfot/<run>/coordinator/plan
    cfot/<run>/coordinator/command
    cfot/<run>/coordinator/control
    cfot/<run>/<role>[/<i>]/heartbeat
    cfot/<run>/alive/<role>[/<i>]          (liveliness tokens)

``agent`` and ``monitor`` are indexed roles (``agent/3``); ``plant`` and
``coordinator`` are singletons. The same ``<role>[/<i>]`` string is the ``sender`` of
every message that participant publishes.
"""

from __future__ import annotations

import functools
import re
from typing import NamedTuple

from cfot.protocol.errors import KeyFormatError

ROOT = "cfot"
ALIVE = "alive"  # the path segment under which liveliness tokens are declared

MAX_ASVS = 16  # the largest ASV index (agents are numbered 1..MAX_ASVS)
MAX_MONITORS = 64  # the largest monitor index

ROLES: tuple[str, ...] = ("plant", "coordinator", "agent", "monitor")
MAX_INDEX: dict[str, int] = {"agent": MAX_ASVS, "monitor": MAX_MONITORS}
"""Indexed roles and their largest index; the other roles take no index."""

TOPICS: dict[str, tuple[str, ...]] = {
    "plant": ("state", "heartbeat"),
    "coordinator": ("plan", "command", "control", "heartbeat"),
    "agent": ("prediction", "command", "heartbeat"),
    "monitor": ("heartbeat",),
}
"""The topics each role publishes on."""

RUN_ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
_INDEX_PATTERN = re.compile(r"[1-9][0-9]{0,5}")  # decimal, no sign, no leading zero


class KeyParts(NamedTuple):
    """A parsed key: ``run``, ``role``, ``index`` (None for singleton roles), ``topic``.

    Liveliness keys parse with ``topic == "alive"``.
    """

    run: str
    role: str
    index: int | None
    topic: str

    @property
    def sender(self) -> str:
        """The sender name of the participant this key belongs to (``agent/3``)."""
        return sender_name(self.role, self.index)


def check_run_id(run: str) -> str:
    """Return ``run`` if it is a valid run id (``[A-Za-z0-9_-]{1,64}``), else raise."""
    if not isinstance(run, str) or RUN_ID_PATTERN.fullmatch(run) is None:
        raise KeyFormatError(f"run id {run!r} is not 1-64 characters of [A-Za-z0-9_-]")
    return run


def check_participant(role: str, index: int | None = None) -> tuple[str, int | None]:
    """Return ``(role, index)`` if they name a participant, else raise KeyFormatError."""
    if role not in ROLES:
        raise KeyFormatError(f"role {role!r} is not one of {', '.join(ROLES)}")
    if role not in MAX_INDEX:
        if index is not None:
            raise KeyFormatError(f"role {role!r} takes no index, got {index!r}")
        return role, None
    if type(index) is not int or not 1 <= index <= MAX_INDEX[role]:
        raise KeyFormatError(
            f"role {role!r} needs an index in 1..{MAX_INDEX[role]}, got {index!r}"
        )
    return role, index


def sender_name(role: str, index: int | None = None) -> str:
    """The sender name of a participant: ``plant``, ``coordinator``, ``agent/3``."""
    role, index = check_participant(role, index)
    return role if index is None else f"{role}/{index}"


def _parse_index(text: str, what: str) -> int:
    if _INDEX_PATTERN.fullmatch(text) is None:
        raise KeyFormatError(f"{what}: index {text!r} is not a positive decimal integer")
    return int(text)


def parse_sender(sender: str) -> tuple[str, int | None]:
    """Split a sender name into ``(role, index)``; raise KeyFormatError if malformed."""
    if not isinstance(sender, str):
        raise KeyFormatError(f"sender {sender!r} is not a string")
    return _parse_sender(sender)


@functools.lru_cache(maxsize=256)  # senders repeat: every message names one
def _parse_sender(sender: str) -> tuple[str, int | None]:
    role, slash, rest = sender.partition("/")
    index = _parse_index(rest, f"sender {sender!r}") if slash else None
    try:
        return check_participant(role, index)
    except KeyFormatError as error:
        raise KeyFormatError(f"sender {sender!r}: {error}") from None


def topic_key(run: str, role: str, index: int | None, topic: str) -> str:
    """The key on which participant ``role[/index]`` publishes ``topic`` in ``run``."""
    check_run_id(run)
    path = sender_name(role, index)
    if topic not in TOPICS[role]:
        raise KeyFormatError(f"role {role!r} publishes no topic {topic!r}")
    return f"{ROOT}/{run}/{path}/{topic}"


def plant_state_key(run: str) -> str:
    """``cfot/<run>/plant/state``: measured states, published by the plant."""
    return topic_key(run, "plant", None, "state")


def agent_prediction_key(run: str, asv: int) -> str:
    """``cfot/<run>/agent/<i>/prediction``: ASV i's prediction at each ADMM iteration."""
    return topic_key(run, "agent", asv, "prediction")


def agent_command_key(run: str, asv: int) -> str:
    """``cfot/<run>/agent/<i>/command``: ASV i's actuation command for the plant."""
    return topic_key(run, "agent", asv, "command")


def coordinator_plan_key(run: str) -> str:
    """``cfot/<run>/coordinator/plan``: the coordinator's plan at each ADMM iteration."""
    return topic_key(run, "coordinator", None, "plan")


def coordinator_command_key(run: str) -> str:
    """``cfot/<run>/coordinator/command``: the force on the object, for the plant."""
    return topic_key(run, "coordinator", None, "command")


def coordinator_control_key(run: str) -> str:
    """``cfot/<run>/coordinator/control``: step and iteration control."""
    return topic_key(run, "coordinator", None, "control")


def heartbeat_key(run: str, role: str, index: int | None = None) -> str:
    """``cfot/<run>/<role>[/<i>]/heartbeat``."""
    return topic_key(run, role, index, "heartbeat")


def alive_key(run: str, role: str, index: int | None = None) -> str:
    """``cfot/<run>/alive/<role>[/<i>]``: the participant's liveliness token."""
    check_run_id(run)
    return f"{ROOT}/{run}/{ALIVE}/{sender_name(role, index)}"


def prediction_selector(run: str) -> str:
    """``cfot/<run>/agent/*/prediction``: every ASV's predictions."""
    return f"{ROOT}/{check_run_id(run)}/agent/*/prediction"


def agent_command_selector(run: str) -> str:
    """``cfot/<run>/agent/*/command``: every ASV's commands (the plant listens)."""
    return f"{ROOT}/{check_run_id(run)}/agent/*/command"


def upstream_selector(run: str) -> str:
    """What an agent waits on, in one queue: the plant's and the coordinator's keys
    (``cfot/<run>/plant/state``, ``cfot/<run>/coordinator/plan``, ...), not the agents'."""
    return f"{ROOT}/{check_run_id(run)}/*/*"


def command_selector(run: str) -> str:
    """``cfot/<run>/**/command``: the ASVs' and the coordinator's commands (the plant listens)."""
    return f"{ROOT}/{check_run_id(run)}/**/command"


def heartbeat_selector(run: str) -> str:
    """``cfot/<run>/**/heartbeat``: every participant's heartbeat."""
    return f"{ROOT}/{check_run_id(run)}/**/heartbeat"


def alive_selector(run: str) -> str:
    """``cfot/<run>/alive/**``: every liveliness token of the run."""
    return f"{ROOT}/{check_run_id(run)}/{ALIVE}/**"


def run_selector(run: str) -> str:
    """``cfot/<run>/**``: every message of the run (what a monitor subscribes to)."""
    return f"{ROOT}/{check_run_id(run)}/**"


def parse_key(key: str) -> KeyParts:
    """Split a concrete key into ``(run, role, index, topic)``.

    Raises KeyFormatError for anything that is not exactly one of the keys this module
    builds (wildcards, empty chunks, unknown roles or topics, bad indices).
    """
    if not isinstance(key, str):
        raise KeyFormatError(f"key {key!r} is not a string")
    return _parse_key(key)


@functools.lru_cache(maxsize=1024)  # keys repeat: every message comes on one
def _parse_key(key: str) -> KeyParts:
    chunks = key.split("/")
    if len(chunks) < 4 or chunks[0] != ROOT:
        raise KeyFormatError(f"key {key!r} is not of the form {ROOT}/<run>/<role>[/<i>]/<topic>")
    run = chunks[1]
    if RUN_ID_PATTERN.fullmatch(run) is None:
        raise KeyFormatError(f"key {key!r}: run id {run!r} is not 1-64 of [A-Za-z0-9_-]")
    rest = chunks[2:]
    topic = None
    if rest[0] == ALIVE:
        topic, rest = ALIVE, rest[1:]
    role = rest[0]
    if role not in ROLES:
        raise KeyFormatError(f"key {key!r}: role {role!r} is not one of {', '.join(ROLES)}")
    indexed = role in MAX_INDEX
    expected = (1 if indexed else 0) + (1 if topic is None else 0)
    if len(rest) != 1 + expected:
        raise KeyFormatError(f"key {key!r} has the wrong number of chunks for role {role!r}")
    index = _parse_index(rest[1], f"key {key!r}") if indexed else None
    try:
        check_participant(role, index)
    except KeyFormatError as error:
        raise KeyFormatError(f"key {key!r}: {error}") from None
    if topic is None:
        topic = rest[-1]
        if topic not in TOPICS[role]:
            raise KeyFormatError(f"key {key!r}: role {role!r} publishes no topic {topic!r}")
    return KeyParts(run, role, index, topic)


def key_of(parts: KeyParts) -> str:
    """Inverse of :func:`parse_key`."""
    if parts.topic == ALIVE:
        return alive_key(parts.run, parts.role, parts.index)
    return topic_key(parts.run, parts.role, parts.index, parts.topic)
