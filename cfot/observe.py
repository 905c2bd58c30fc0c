"""``cfot monitor`` and ``cfot record``: watch a run from outside, or write it to an MCAP file.

Both join the run read-only through a :class:`cfot.tap.Tap` (no publisher, no liveliness
token), by default as a zenoh client of the endpoint given (``--connect``: what ``cfot
run --listen`` prints), retrying it for up to ``CONNECT_RETRY_MS`` so that either may
be started before the run. Each ends on SIGINT, SIGTERM or SIGHUP, after ``--duration``
seconds, or once the run has ended (the plant's last word heard and every participant
gone).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import zenoh

from cfot.protocol import zconfig
from cfot.protocol.messages import PlantState
from cfot.protocol.session import ConnectionSettings, open_session, zenoh_config
from cfot.stopping import StopRequests
from cfot.tap import Tap
from cfot.traffic import Traffic

CONNECT_RETRY_MS = 30_000  # ms a client retries the endpoint it connects to before its session fails to open
POLL = 0.1  # s between two looks at the run's end
DRAIN = 0.5  # s given, once the run has ended, to what is still on its way
MONITOR_ID = "monitor/1"  # the certificate a monitor or a recorder presents in secure mode
MISFIT_M = 1e-3  # m between a moving vessel on the wire and where the observer's scenario has it, beyond which they are two harbours


def observer_config(connection: ConnectionSettings, identity: str = MONITOR_ID) -> zenoh.Config:
    """The zenoh config of an observer: a client unless told otherwise, retrying its endpoint (ConfigError if refused)."""
    if connection.mode is None and connection.config_file is None:
        connection = ConnectionSettings(
            mode="client", listen=connection.listen, connect=connection.connect, config_file=None,
            multicast_scouting=connection.multicast_scouting, secure=connection.secure,
        )
    config = zenoh_config(connection, identity)
    if connection.config_file is None and connection.connect:
        zconfig.write(config, "connect/timeout_ms", CONNECT_RETRY_MS, "connect/timeout_ms")
        zconfig.write(config, "connect/exit_on_failure", True, "connect/exit_on_failure")
        zconfig.write(config, "connect/retry", {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}, "connect/retry")
    return config


def scenario_misfit(scenario, n_asv: int, state, step: int | None = None) -> str | None:
    """Where the plant's state ``state`` (a PlantState payload, of ``step``) does not fit
    ``scenario`` with ``n_asv`` ASVs, or None: the ASVs and moving vessels on the wire against
    the formation and the scenario, each vessel where the scenario puts it at the state's
    time, and at step 0 the object on the scenario's first waypoint."""
    if step == 0:
        start = np.asarray(scenario.waypoints[0], float)
        off = float(np.hypot(*(np.asarray(state.object_state[:2], float) - start)))
        if off > MISFIT_M:
            return f"the object starts {off:.2f} m from the scenario's first waypoint"
    asvs, vessels = len(state.asv_states), len(state.obstacle_positions)
    if asvs != n_asv:
        return f"ASVs on the wire: {asvs}, in the formation: {n_asv}"
    if vessels != len(scenario.moving_obstacles):
        return f"moving vessels on the wire: {vessels}, in the scenario: {len(scenario.moving_obstacles)}"
    for i, o in enumerate(scenario.moving_obstacles):
        there = np.asarray(o.position(np.array([state.time])), float).reshape(-1, 2)[0]
        off = float(np.hypot(*(np.asarray(state.obstacle_positions[i], float) - there)))
        if off > MISFIT_M:
            return f"moving_obstacles[{i}] is {off:.2f} m from where the scenario has it at t = {state.time:g} s"
    return None


class ScenarioFit:
    """A sink that checks the first state it sees against the scenario the observer was told, and
    says once, on standard error, where they differ. The scenario is not on the wire: a monitor
    or a recorder told another one (Rotterdam, by default) measures or records the wrong harbour."""

    def __init__(self, who: str, scenario, n_asv: int) -> None:
        self.who, self.scenario, self.n_asv = who, scenario, n_asv
        self.misfit: str | None = None
        self._checked = False

    def message(self, key: str, data: bytes, receive_ns: int, message=None, refusal=None, detail: str = "") -> None:
        if self._checked or message is None or not isinstance(message.payload, PlantState):
            return
        self._checked = True
        self.misfit = scenario_misfit(self.scenario, self.n_asv, message.payload, message.header.step)
        if self.misfit:
            print(
                f"cfot {self.who}: the run does not fit the scenario {self.scenario.name!r} it was given ({self.misfit}): "
                "what it shows and records belongs to another harbour; give --scenario the run's own",
                file=sys.stderr, flush=True,
            )  # fmt: skip

    def liveliness(self, key: str, alive: bool, receive_ns: int) -> None:
        pass


def _watch(stop: StopRequests, traffic: Traffic, duration: float | None, tick=None) -> str:
    """Wait until a signal, the duration or the run's end; why it ended."""
    started = time.monotonic()
    ended_at = None
    while stop.reason is None:
        if tick is not None:
            tick()
        if duration is not None and time.monotonic() - started >= duration:
            return f"{duration:g} s"
        if traffic.ended:
            ended_at = ended_at or time.monotonic()
            if time.monotonic() - ended_at >= DRAIN:
                return "the run ended"
        time.sleep(POLL)
    return stop.reason


def monitor_main(config: zenoh.Config, run: str, path, duration: float | None, as_json: bool, refresh: float = 4.0, fit: ScenarioFit | None = None) -> int:
    """Watch ``run``: a live view on the terminal, or (``as_json``) the figures as JSON on standard output at the end.
    ``fit``: the check of the run against the scenario the monitor was told."""
    traffic = Traffic(run, path)
    with StopRequests() as stop, open_session(config) as session:
        tap = Tap(session, run, [traffic] + ([fit] if fit is not None else []))
        try:
            if as_json:
                why = _watch(stop, traffic, duration)
            else:
                from rich.live import Live

                from cfot.monitor_view import render

                shown = [time.monotonic()]

                def tick() -> None:  # a new picture at the refresh rate, not at every look at the run's end
                    if time.monotonic() - shown[0] >= 1.0 / refresh:
                        shown[0] = time.monotonic()
                        live.update(render(traffic.snapshot()))

                with Live(render(traffic.snapshot()), refresh_per_second=refresh, screen=False, transient=False) as live:
                    why = _watch(stop, traffic, duration, tick=tick)
        finally:
            tap.close()
    snapshot = traffic.snapshot()
    if as_json:
        snapshot["ended_by"] = why
        print(json.dumps(snapshot, indent=1))
    else:
        print(f"cfot monitor: {why}", file=sys.stderr)
    return 0


def record_main(
    config: zenoh.Config, run: str, out: Path, scenario_text: str, settings: Mapping[str, str], duration: float | None, fit: ScenarioFit | None = None
) -> int:
    """Record ``run`` into ``out`` (MCAP) until a signal, the duration or the run's end. ``fit``: the
    check of the run against the scenario the recorder was told (whose text it records)."""
    from cfot.recording import McapSink

    traffic = Traffic(run)
    with open(out, "wb") as stream:
        sink = McapSink(stream, run, scenario_text, settings)
        try:
            with StopRequests() as stop, open_session(config) as session:
                tap = Tap(session, run, [traffic, sink] + ([fit] if fit is not None else []))
                print(f"cfot record: recording run {run!r} into {out}", file=sys.stderr, flush=True)
                try:
                    why = _watch(stop, traffic, duration)
                finally:
                    tap.close()
        finally:
            sink.close()
    print(f"cfot record: {why}: {sink.written} messages on {len(traffic.keys)} keys, {sink.refused} refused, written to {out}", file=sys.stderr)
    return 0
