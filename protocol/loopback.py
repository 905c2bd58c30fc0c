"""Zenoh configs for tests on one machine: explicit loopback endpoints, no scouting.

Each session listens on its own free TCP port of 127.0.0.1 and connects to the ports
it is given, with multicast scouting off, so that concurrent test runs do not find each
other. A test that plays the other side of the protocol opens its own session this way.
"""

from __future__ import annotations

import contextlib
import json
import socket
import time
from collections.abc import Iterator, Sequence

import zenoh

from cfot.protocol.session import ConnectionSettings, apply_settings, open_session


def free_tcp_port() -> int:
    """A TCP port of 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def endpoint(port: int) -> str:
    """``tcp/127.0.0.1:<port>``."""
    return f"tcp/127.0.0.1:{port}"


def loopback_settings(listen_port: int, connect_ports: Sequence[int] = ()) -> ConnectionSettings:
    """Peer mode, listening on ``listen_port``, connecting to ``connect_ports``, no multicast."""
    return ConnectionSettings(
        mode="peer",
        listen=(endpoint(listen_port),),
        connect=tuple(endpoint(p) for p in connect_ports),
        multicast_scouting=False,
    )


def loopback_config(listen_port: int, connect_ports: Sequence[int] = ()) -> zenoh.Config:
    """The config of :func:`loopback_settings` over zenoh's defaults ($ZENOH_CONFIG ignored)."""
    return apply_settings(zenoh.Config(), loopback_settings(listen_port, connect_ports))


def client_config(listening: str) -> zenoh.Config:
    """A client of the one session listening on ``listening`` (it joins no peer mesh), no scouting."""
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([listening]))
    config.insert_json5("scouting/multicast/enabled", "false")
    return config


def open_when_listening(config: zenoh.Config, timeout: float = 60.0) -> zenoh.Session:
    """``zenoh.open(config)``, retried until its peer listens (a process opens its port a
    moment after it starts); raises the last ZError after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


@contextlib.contextmanager
def loopback_sessions(count: int) -> Iterator[list[zenoh.Session]]:
    """``count`` sessions on loopback, each connected to all the earlier ones; closed on exit."""
    ports = [free_tcp_port() for _ in range(count)]
    with contextlib.ExitStack() as stack:
        sessions = [
            stack.enter_context(open_session(loopback_config(port, ports[:i])))
            for i, port in enumerate(ports)
        ]
        yield sessions
