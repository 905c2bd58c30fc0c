"""Zenoh sessions: the shared command-line flags, the config they build, opening a session.

Every process takes the same flags::

    --mode peer|client  --listen ENDPOINT ...  --connect ENDPOINT ...
    --zenoh-config FILE  --no-multicast-scouting  --best-effort  --secure DIR

The config is read from ``--zenoh-config``, else from the file named by the
``ZENOH_CONFIG`` environment variable, else zenoh's defaults; the other flags then
override what the file says. ``--best-effort`` publishes the samples best effort and lets a
transport hold two links, so that with a ``tcp/`` and a ``udp/`` endpoint to a peer the
declarations and liveliness travel on TCP (retransmitted) and the samples on UDP, where
a lost packet stays lost (``BEST_EFFORT_LINKS``). ``--secure DIR`` then makes every link TLS, mutually
authenticated with the certificates in DIR, under Zenoh's access control
(``protocol.secure``). Open the session with ``with open_session(config) as
session:`` so that it is always closed (an open session keeps Python from exiting); a
participant process opens it with ``with participant_session(config, who) as session:``,
which does the same but reports a close that times out instead of raising it.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from cfot.protocol import zconfig
from cfot.protocol.errors import ConfigError, SessionError
from cfot.protocol.participant import Participant, Presence, Subscription
from cfot.protocol.secure import apply_secure, credentials

ENV_CONFIG = "ZENOH_CONFIG"  # environment variable naming a zenoh config file
MODES = ("peer", "client")
_HOST_PORT_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
BEST_EFFORT_LINKS = 2  # transport/unicast/max_links with --best-effort: a reliable link and a best-effort one per peer
_HOST_PORT = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[^\[\]:/?#]+):([0-9]+)")


@dataclass(frozen=True)
class ConnectionSettings:
    """How a process joins the zenoh network (what the shared flags say)."""

    mode: str | None = None
    """"peer" or "client"; None keeps the file's (or zenoh's default, peer)."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on; empty keeps the file's."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to; empty keeps the file's."""
    config_file: str | None = None
    """A zenoh JSON5/JSON/YAML config file; None falls back to $ZENOH_CONFIG."""
    multicast_scouting: bool = True
    """False turns multicast scouting off (True keeps the file's setting)."""
    secure: str | None = None
    """A directory of certificates (``cfot certs``): TLS links and access control; None: plain."""
    best_effort: bool = False
    """Publish samples best effort, on a transport of up to two links (a udp/ endpoint beside a tcp/ one carries them)."""

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> ConnectionSettings:
        """The settings given by the flags of :func:`add_connection_arguments`."""
        return cls(
            mode=getattr(args, "mode", None),
            listen=tuple(getattr(args, "listen", None) or ()),
            connect=tuple(getattr(args, "connect", None) or ()),
            config_file=getattr(args, "zenoh_config", None),
            multicast_scouting=not getattr(args, "no_multicast_scouting", False),
            secure=getattr(args, "secure", None),
            best_effort=getattr(args, "best_effort", False),
        )


def add_connection_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the shared zenoh flags to ``parser``."""
    group = parser.add_argument_group("zenoh connection")
    group.add_argument("--mode", choices=MODES, default=None, help="zenoh session mode")
    group.add_argument(
        "--listen", metavar="ENDPOINT", action="append", default=None,
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--connect", metavar="ENDPOINT", action="append", default=None,
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    group.add_argument(
        "--zenoh-config", metavar="FILE", default=None,
        help=f"zenoh config file (JSON5, JSON or YAML); default: ${ENV_CONFIG} if set",
    )
    group.add_argument(
        "--no-multicast-scouting", action="store_true", default=False,
        help="do not discover peers by multicast",
    )
    group.add_argument(
        "--best-effort", action="store_true", default=False,
        help="publish samples best effort, each peer on up to two links: give a tcp/ endpoint (declarations, liveliness) "
        "and a udp/ one (the samples, not retransmitted), e.g. --connect 'tcp/h:7447?rel=1' --connect 'udp/h:7447?rel=0'",
    )
    add_secure_argument(group)


def add_secure_argument(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """Add ``--secure DIR`` (every process and ``cfot run`` take it)."""
    parser.add_argument(
        "--secure", metavar="DIR", default=None,
        help="TLS with mutual authentication and access control, with the certificates in DIR (cfot certs DIR)",
    )


def check_endpoint(endpoint: str, flag: str) -> str:
    """Return ``endpoint`` if it reads as ``<protocol>/<address>``, else raise ConfigError.

    For host:port protocols (tcp, udp, tls, quic, ws) the port must be 0..65535.
    """
    where = f"{flag} endpoint {endpoint!r}"
    protocol, slash, rest = endpoint.partition("/")
    if not slash or not protocol or not rest:
        raise ConfigError(
            f"{where} is not of the form <protocol>/<address>, e.g. tcp/127.0.0.1:7447"
        )
    if protocol in _HOST_PORT_PROTOCOLS:
        address = re.split(r"[?#]", rest, maxsplit=1)[0]
        match = _HOST_PORT.fullmatch(address)
        if match is None:
            raise ConfigError(f"{where}: {address!r} is not <host>:<port>")
        if not 0 <= int(match.group(2)) <= 65535:
            raise ConfigError(f"{where}: port {match.group(2)} is not in 0..65535")
    return endpoint



def _load_file(path: str, origin: str) -> zenoh.Config:
    where = f"zenoh config file {path!r} (from {origin})"
    if not Path(path).is_file():
        raise ConfigError(f"{where} does not exist or is not a file")
    try:
        return zenoh.Config.from_file(path)
    except zenoh.ZError as error:
        raise ConfigError(f"{where} cannot be read: {error}") from error


def zenoh_config(args: argparse.Namespace | ConnectionSettings, identity: str | None = None) -> zenoh.Config:
    """The zenoh config the flags (or settings) describe; raises ConfigError naming the culprit.

    The file is ``--zenoh-config``, else ``$ZENOH_CONFIG``, else none (zenoh's defaults);
    the flags given override it. With ``--secure DIR``, ``identity`` is the participant
    whose certificate and key in DIR the session uses (``plant``, ``agent/2``, ``router``).
    """
    settings = args if isinstance(args, ConnectionSettings) else ConnectionSettings.from_args(args)
    if settings.config_file:
        config = _load_file(settings.config_file, "--zenoh-config")
    elif os.environ.get(ENV_CONFIG):
        config = _load_file(os.environ[ENV_CONFIG], f"${ENV_CONFIG}")
    else:
        config = zenoh.Config()
    config = apply_settings(config, settings)
    if settings.secure is not None:
        if identity is None:
            raise ConfigError(f"--secure {settings.secure}: whose certificate? (no participant named)")
        config = apply_secure(config, credentials(settings.secure, identity))
    return config


def apply_settings(config: zenoh.Config, settings: ConnectionSettings) -> zenoh.Config:
    """Write the flags of ``settings`` over ``config`` (which is modified and returned)."""
    if settings.mode is not None:
        if settings.mode not in MODES:
            raise ConfigError(f"--mode {settings.mode!r} is not one of {', '.join(MODES)}")
        zconfig.write(config, "mode", settings.mode, f"--mode {settings.mode!r}")
    for flag, endpoints in (("--listen", settings.listen), ("--connect", settings.connect)):
        if not endpoints:
            continue
        key = f"{flag[2:]}/endpoints"
        for endpoint in endpoints:  # one by one first, so that a refusal names the endpoint
            check_endpoint(endpoint, flag)
            zconfig.write(config, key, [endpoint], f"{flag} endpoint {endpoint!r}")
        zconfig.write(config, key, list(endpoints), f"{flag} {list(endpoints)}")
    if not settings.multicast_scouting:
        zconfig.write(config, "scouting/multicast/enabled", False, "--no-multicast-scouting")
    if settings.best_effort:
        if settings.secure is not None:
            raise ConfigError("--best-effort: secure mode's links are tls/ only, which is reliable; there is no udp/ link to carry samples best effort")
        zconfig.write(config, "transport/unicast/max_links", BEST_EFFORT_LINKS, "--best-effort")
    return config



def describe_config(config: zenoh.Config) -> str:
    """``mode=peer listen=[...] connect=[...]``, for error messages and logs."""
    mode = zconfig.read(config, "mode") or "peer"
    listen, connect = zconfig.read(config, "listen/endpoints"), zconfig.read(config, "connect/endpoints")
    if isinstance(listen, dict):  # zenoh's default: one list per mode
        listen = listen.get(mode, listen)
    if isinstance(connect, dict):
        connect = connect.get(mode, connect)
    return f"mode={mode} listen={listen} connect={connect}"


def open_session(config: zenoh.Config) -> zenoh.Session:
    """Open a zenoh session, raising SessionError that names the endpoints on failure.

    Use it as a context manager: ``with open_session(config) as session: ...``.
    """
    try:
        return zenoh.open(config)
    except zenoh.ZError as error:
        raise SessionError(
            f"could not open a zenoh session ({describe_config(config)}): {error}"
        ) from error


@contextlib.contextmanager
def participant_session(config: zenoh.Config, who: str) -> Iterator[zenoh.Session]:
    """``open_session``'s session for the participant ``who``, closed when the block ends.

    Closing waits for the transports to end and raises ``ZError("close operation timed
    out")`` after about 10 s when they do not (seen here on a loaded 2-core machine, an
    agent's session at the end of a completed run; with packet loss on a link, zenoh issue
    eclipse-zenoh/zenoh#2675). By then the participant has sent all it had to send and the
    process is about to exit, which ends the transports anyway: the timeout is logged as a
    warning naming ``who``, not raised, so that it does not turn a finished run into a failed
    process. An error of the block itself propagates as ever.
    """
    session = open_session(config)
    try:
        yield session
    finally:
        try:
            session.close()
        except zenoh.ZError as error:
            logging.getLogger(__name__).warning("%s: the zenoh session did not close cleanly: %s", who, error)


def parse_connection(argv: Sequence[str] | None = None) -> ConnectionSettings:
    """Parse only the shared flags (a convenience for small tools and tests)."""
    parser = argparse.ArgumentParser(add_help=False)
    add_connection_arguments(parser)
    return ConnectionSettings.from_args(parser.parse_known_args(argv)[0])


__all__ = [
    "BEST_EFFORT_LINKS",
    "ENV_CONFIG",
    "ConnectionSettings",
    "Participant",
    "Presence",
    "Subscription",
    "add_connection_arguments",
    "add_secure_argument",
    "apply_settings",
    "check_endpoint",
    "describe_config",
    "open_session",
    "participant_session",
    "parse_connection",
    "zenoh_config",
]
