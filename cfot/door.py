"""The door of a launched run: where it can be joined from outside, and its recorder.

``cfot run`` alone links its participants on random loopback ports known only to them.
With ``--listen ENDPOINT`` (repeatable) or ``--record FILE``, peer to peer, the launcher
opens a zenoh session in router mode before any participant starts, listening on a
loopback port of its own and on each ENDPOINT, and every participant connects to it
beside its peers: the door. The peers stay linked to each other directly (what they
say to each other does not pass through the door); the door is sent what someone
behind it subscribes to. A monitor or a recorder joins as a client of
the door (``cfot monitor --connect ENDPOINT --run ID``). With ``--router`` the run's
router is the door: it listens on the ENDPOINTs too. ``--record FILE`` taps the run
from the launcher (a subscriber on the door's session, or a client of the router)
before the participants start, so that it has every message from the first one.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import zenoh

from cfot.protocol.errors import ConfigError


@dataclass(frozen=True)
class RecordTarget:
    """Where and with what metadata a launched run is recorded."""

    path: Path
    scenario_text: str
    settings: Mapping[str, str]


def attach_hint(endpoint: str, run: str) -> str:
    """How to attach to a run through ``endpoint`` (0.0.0.0 or :: read as "this host")."""
    shown = endpoint.replace("0.0.0.0", "<this host>").replace("[::]", "<this host>")
    return f"cfot monitor --connect {shown} --run {run}   (or: cfot record FILE.mcap --connect {shown} --run {run})"


class Door:
    """Use as a context manager around the participants' lifetime (``cfot.launch``)."""

    def __init__(self, run: str, listen: tuple[str, ...], router: bool, secure: str | None, record: RecordTarget | None) -> None:
        self.run = run
        self.listen = tuple(listen)
        self.router = router
        self.secure = secure
        self.record = record
        self.endpoint: str | None = None  # peer to peer: what every participant connects to
        self._session = None
        self._tap = None
        self._sink = None
        self._stream = None
        self.wanted = bool(listen or record)
        if self.wanted and secure and not router:
            raise ConfigError("--listen and --record with --secure need --router: a peer trusts no router certificate, and a door is a router")

    def __enter__(self) -> Door:
        if self.wanted and not self.router:
            from cfot.launch import free_ports
            from cfot.protocol.session import check_endpoint, open_session

            self.endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
            config = zenoh.Config()
            config.insert_json5("mode", json.dumps("router"))
            config.insert_json5("listen/endpoints", json.dumps([self.endpoint] + [check_endpoint(e, "--listen") for e in self.listen]))
            config.insert_json5("scouting/multicast/enabled", "false")
            self._session = open_session(config)
            self._start_recording()
            self._announce()
        return self

    def open(self, router_endpoint: str) -> None:
        """With ``--router``: the router (just started) is the door; a recorder joins it as a client."""
        if not self.wanted:
            return
        if self.record is not None:
            from cfot.observe import observer_config
            from cfot.protocol.session import ConnectionSettings, open_session

            connection = ConnectionSettings(mode="client", connect=(router_endpoint,), multicast_scouting=False, secure=self.secure)
            self._session = open_session(observer_config(connection))
            self._start_recording()
        self._announce()

    def _start_recording(self) -> None:
        if self.record is None:
            return
        from cfot.recording import McapSink
        from cfot.tap import Tap

        self._stream = open(self.record.path, "wb")
        self._sink = McapSink(self._stream, self.run, self.record.scenario_text, self.record.settings)
        self._tap = Tap(self._session, self.run, [self._sink])

    def _announce(self) -> None:
        for endpoint in self.listen:
            print(f"cfot run: run {self.run!r} can be joined at {endpoint}: {attach_hint(endpoint, self.run)}", file=sys.stderr, flush=True)
        if self.record is not None:
            print(f"cfot run: recording the run into {self.record.path}", file=sys.stderr, flush=True)

    @property
    def recorded(self) -> int:
        """Messages the recorder wrote (0 without one)."""
        return 0 if self._sink is None else self._sink.written

    def __exit__(self, *exc) -> None:
        try:
            if self._tap is not None:
                self._tap.close()
            if self._sink is not None:
                self._sink.close()
                print(f"cfot run: {self._sink.written} messages ({self._sink.refused} refused) recorded into {self.record.path}", file=sys.stderr, flush=True)
        finally:
            if self._stream is not None:
                self._stream.close()
            if self._session is not None:
                self._session.close()
