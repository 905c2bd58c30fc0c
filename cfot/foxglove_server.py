"""``cfot monitor --foxglove [PORT]``: a live run served over the Foxglove WebSocket protocol.

A thin shell: a read-only Zenoh session (it publishes nothing, declares no liveliness
token: a monitor's rights in secure mode) subscribes to every key of the run and to its
liveliness tokens, each into a ring channel of zenoh's (no Python runs on zenoh's threads
for a sample, and a slow viewer drops the oldest samples, never stalls the run); one thread
decodes them with the protocol's codec, builds the scene (``cfot.foxglove_scene``) and logs
it on a Foxglove SDK WebSocket server. Every channel is advertised from the start; the
harbour (``/cfot/harbour``), which never changes, is sent to each client as it subscribes.
It stops when the plant says the run is done, after ``duration`` s, or at ``stop``.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field
import foxglove
import zenoh
from foxglove.messages import Log, SceneUpdate
from foxglove.websocket import ServerListener

from cfot.foxglove_export import Channels, ExportCounts, feed
from cfot.foxglove_scene import HARBOUR, LOG, SCENE, Harbour, SceneBuilder
from cfot.protocol.keys import alive_selector, run_selector
from cfot.protocol.session import open_session

log = logging.getLogger("cfot.foxglove")

DEFAULT_PORT = 8765  # Foxglove's own default
RING = 4096  # samples a ring channel holds before it drops the oldest
POLL_S = 0.002  # s between looks at empty channels
LINGER_S = 0.5  # s served after the plant's last word, for the viewers to get it


@dataclass
class ServeCounts:
    """What a live server received and sent."""

    counts: ExportCounts = field(default_factory=ExportCounts)
    port: int = 0
    done: bool = False


class _Listener(ServerListener):
    """Sends the harbour to each client that subscribes to it."""

    def __init__(self, builder: SceneBuilder, channels: Channels) -> None:
        self.builder, self.channels = builder, channels

    def on_subscribe(self, client, channel) -> None:
        if channel.topic == HARBOUR:
            now = time.time_ns()
            self.channels.log(self.builder.harbour_update(now), now, sink_id=client.id)


def serve(harbour: Harbour, zconfig: zenoh.Config, run: str, port: int = DEFAULT_PORT, host: str = "127.0.0.1",
          duration: float | None = None, stop: threading.Event | None = None, ready=None) -> ServeCounts:
    """Serve the run ``run`` until it ends, ``duration`` s pass or ``stop`` is set; ``ready(port)`` once listening."""
    stop = stop or threading.Event()
    context = foxglove.Context()
    builder = SceneBuilder(harbour)
    channels = Channels(context, builder.schema_of)
    for topic, payload in ((HARBOUR, SceneUpdate()), (SCENE, SceneUpdate()), (LOG, Log())):
        channels.channel(topic, payload)  # advertised before the first message, so a viewer can subscribe at once
    result = ServeCounts()
    server = foxglove.start_server(name=f"cfot {run}", host=host, port=port, context=context,
                                   server_listener=_Listener(builder, channels))
    try:
        result.port = server.port
        with open_session(zconfig) as session:
            samples = session.declare_subscriber(run_selector(run), zenoh.handlers.RingChannel(RING))
            alive = session.liveliness().declare_subscriber(alive_selector(run), zenoh.handlers.RingChannel(RING), history=True)
            if ready is not None:
                ready(result.port)
            _pump(builder, channels, samples, alive, result, duration, stop)
        result.counts.written = channels.logged
    finally:
        server.stop()
    return result


def _pump(builder: SceneBuilder, channels: Channels, samples, alive, result: ServeCounts, duration: float | None,
          stop: threading.Event) -> None:
    start = time.monotonic()
    ended_at = None
    while not stop.is_set():
        now = time.monotonic()
        if duration is not None and now - start >= duration:
            return
        if ended_at is not None and now - ended_at >= LINGER_S:
            return
        busy = False
        sample = samples.try_recv()
        if sample is not None:
            busy = True
            ns = time.time_ns()
            key, data = str(sample.key_expr), sample.payload.to_bytes()
            try:
                channels.log(feed(builder, key, "msgpack", data, ns, result.counts), ns)
            except Exception:  # a bug of ours on a message the codec took: counted and logged, the view goes on
                result.counts.refused["internal"] += 1
                log.exception("a sample on %s could not be shown", key)
            if builder.done and ended_at is None:
                ended_at, result.done = time.monotonic(), True
        token = alive.try_recv()
        if token is not None:
            busy = True
            ns = time.time_ns()
            kind = "put" if token.kind == zenoh.SampleKind.PUT else "delete"
            channels.log(builder.liveliness({"key": str(token.key_expr), "kind": kind}, ns), ns)
        if not busy:
            time.sleep(POLL_S)


def describe(counts: ServeCounts) -> str:
    c = counts.counts
    refused = f", {sum(c.refused.values())} refused ({json.dumps(dict(c.refused))})" if c.refused else ""
    return f"served {c.decoded} messages of the run as {sum(c.written.values()) if c.written else 0} Foxglove messages{refused}"
