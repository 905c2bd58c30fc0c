"""The ``cfot`` command.

    cfot run      [--scenario NAME|FILE] [--config ...] [--plant ...] [--out DIR] [--clock ...] [--router]
                  the main job: every vessel its own process, over Zenoh
    cfot simulate [--scenario NAME|FILE] [--config ...] [--plant ...] [--out DIR]: the same in one process
    cfot plant | coordinator | agent --id I   one participant of a distributed run (with the Zenoh flags)
    cfot router   a Zenoh router in a process of its own
    cfot monitor  [--run ID] [--json --duration S]   watch a run live, read-only
    cfot record FILE.mcap [--run ID]   record a run started elsewhere; cfot run --record FILE.mcap records its own
    cfot replay FILE.mcap --out DIR   results.npz, summary.json and figures from a recording; cfot inspect FILE.mcap
    cfot certs DIR [--agents N] [--monitors M]   a certificate authority and each participant's certificate
    (run, plant, coordinator, agent and router take --secure DIR: TLS, mutual authentication, access control)
    cfot animate DIR [--format gif|mp4]   the run in DIR as a moving picture
    cfot export FILE.mcap --foxglove OUT.mcap   a recording as a file Foxglove reads
    cfot monitor --foxglove [PORT]   a live run over the Foxglove WebSocket protocol
    cfot study linearization [--out DIR]
    cfot study campaign --count N --seed S [--config constant|towline] [--plant ideal|coupled] [--jobs J] [--out DIR] [--max-leg M]
    cfot study faults [--seeds S ...] [--jobs J] [--out DIR] [--scenario ...] [--deadline S] [--burst-at T] [--cases NAME ...]

Every bad argument, unusable path or refused scenario gives one line ``cfot: ...``
naming it, and exit code 2, before anything is created or started.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import os
import sys
from pathlib import Path

import numpy as np

from cfot.config import CLOCKS, CONFIGURATIONS, LINKS, Config, load_config
from cfot.plant.scenario import ScenarioError, builtin_scenarios
from cfot.plant.kinds import PLANT_KINDS
from cfot.protocol.session import add_connection_arguments, add_secure_argument

LOG_LEVELS = ("debug", "info", "warning", "error")
N_ASV = 3  # the ASVs cfot run starts
LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class UsageError(Exception):
    """A bad argument or an unusable path: the one line to print."""


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors as one line ``cfot: ...`` (exit 2) instead of usage and a line."""

    def error(self, message: str) -> None:
        command = self.prog.removeprefix("cfot").strip()
        raise UsageError(f"{command + ': ' if command else ''}{message}")


def _seconds(text: str) -> float:
    """A positive, finite number (of seconds, or of simulated seconds per second)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive, finite number, got {text!r}")
    return value


def _probability(text: str) -> float:
    """A probability: a number in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability in [0, 1], got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1], got {text!r}")
    return value


def _delay(text: str) -> tuple[float, float]:
    """``SECONDS[:JITTER]``: a delay and the most a drawn extra delay adds."""
    from cfot.protocol.faults import FaultError, parse_delay

    try:
        return parse_delay(text)
    except FaultError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _fault_plan(args: argparse.Namespace, options) -> None:
    """Refuse a faults file that cannot be used (UsageError ``cfot: FILE: key: ...``), before anything starts."""
    from cfot.protocol.faults import FaultError

    try:
        options.fault_plan()
    except FaultError as err:
        raise UsageError(str(err)) from None


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text!r}")
    return value


def _config(args: argparse.Namespace) -> Config:
    """The run's configuration from the command line's scenario and choices (UsageError if refused).

    Every command builds it the same way, before it creates or opens anything.
    """
    try:
        return load_config(args.scenario, args.config, getattr(args, "plant", "ideal"))
    except ScenarioError as err:
        raise UsageError(str(err)) from None


def _out_dir(text: str | None, default: str, flag: str = "--out") -> Path:
    """The output directory, checked before anything is written: creatable, or a writable directory."""
    out = Path(text or default)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{flag} {out}: exists and is not a directory")
    ancestor = out
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise UsageError(f"{flag} {out}: {ancestor} is not a directory")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {out}: {ancestor} cannot be written")
    return out


def _make_out(out: Path, flag: str = "--out") -> None:
    """Create the checked output directory (UsageError naming it if the system refuses)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".cfot-write-test-{os.getpid()}"  # the processes of a run may probe one directory at once
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise UsageError(f"{flag} {out}: cannot be written ({err.strerror or err})") from None


def _progress_bar(desc: str, quiet: bool):
    """A bar of the reference done, with the step, ADMM iterations, step time and reused
    predictions; silent with --quiet or when standard error is not a terminal."""
    from tqdm import tqdm

    bar = tqdm(total=100, unit="%", desc=desc, disable=True if quiet else None, mininterval=0.5, file=sys.stderr)

    def update(p) -> None:
        bar.n = round(100 * p.fraction)
        bar.set_postfix(step=p.step, iterations=p.iterations, ms=f"{1e3 * p.step_seconds:.1f}", reused=p.reused, refresh=False)
        bar.refresh()

    return bar, update


def _simulate(args: argparse.Namespace) -> int:
    from cfot.simulation import build, run

    config = _config(args)
    scenario = config.scenario
    out = _out_dir(args.out, f"runs/{scenario.name}-{args.config}-{args.plant}")
    _make_out(out)
    sim = build(config)
    bar, update = _progress_bar(f"{scenario.name} ({args.config}, {args.plant})", args.quiet)
    with bar:
        results = run(sim, update)
    np.savez_compressed(out / "results.npz", **results)
    return _report(results, config, out, args)


def _report(results, config: Config, out: Path, args: argparse.Namespace, meta: dict | None = None) -> int:
    """summary.json, the figures and a line of figures for a run; 1 if it failed (cfot.outcome), else 0."""
    from cfot.figures import Limits as FigureLimits
    from cfot.figures import write_figures
    from cfot.outcome import Limits, judge
    from cfot.summary import summarise

    scenario = config.scenario
    lo, hi = results["object_force_lower"], results["object_force_upper"]
    towline = config.configuration == "towline"
    span_range = (config.allocation.span_min, config.allocation.span_max) if towline else None
    angle_range = tuple(np.degrees([config.allocation.angle_min, config.allocation.angle_max])) if towline else None
    limits = FigureLimits(object_force_min=tuple(lo), object_force_max=tuple(hi), span_range=span_range, angle_range_deg=angle_range)
    info = {"scenario": scenario.name, "configuration": config.configuration, "plant": config.plant, "source": scenario.source}
    summary = summarise(results, scenario.waypoints_array(), info | (meta or {}))
    verdict = judge(results, scenario.waypoints_array()[-1], Limits.of(config))
    summary |= {"outcome": verdict.outcome, "violations": list(verdict.violations), "held_reason": verdict.held_reason}
    if "passage_notes" in results:  # what planning the passage found (cfot.optim.passage)
        summary["passage"] = str(np.asarray(results["passage_notes"]))
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if not args.no_figures:
        write_figures(results, out, limits, title=f"{scenario.name}, {config.configuration} configuration, {config.plant} plant")
    how = "reached" if summary["reached_goal"] else "did NOT reach"
    if not summary["complete"]:
        how = f"stopped after {summary['steps']} steps ({summary['stop_reason']}): did not reach"
    said = {"reached": "", "held": f"held ({verdict.held_reason}): ", "failed": f"FAILED ({', '.join(verdict.violations)}): "}
    if summary.get("passage") and not getattr(args, "quiet", False):
        print(f"passage: {summary['passage']}")
    print(
        f"{said[verdict.outcome]}{how} the goal in {summary['duration_s']:.0f} s "
        f"({summary['final_distance_to_goal_m']:.3f} m from it); median cross-track {summary['cross_track_error_m']['median']:.3f} m; "
        f"ADMM iterations median {summary['admm_iterations']['median']:.0f}; step median {summary['step_ms']['median']:.1f} ms. "
        f"Results in {out}/"
    )
    return 1 if verdict.outcome == "failed" else 0


def _options(args: argparse.Namespace, out: str | None = None, progress: bool = False, link_log: str | None = None):
    from cfot.config import ProcessOptions

    return ProcessOptions(
        run=args.run,
        scenario=args.scenario,
        configuration=args.config,
        plant=getattr(args, "plant", "ideal"),
        clock=args.clock,
        time_scale=args.time_scale,
        deadline=args.deadline,
        startup=args.startup,
        out=out if out is not None else getattr(args, "out", None),
        progress=progress,
        log_level=args.log_level,
        drop=args.drop,
        delay=args.delay[0],
        jitter=args.delay[1],
        duplicate=args.duplicate,
        reorder=args.reorder,
        seed=args.seed,
        faults=args.faults,
        link_log=link_log if link_log is not None else getattr(args, "link_log", None),
        silence=args.silence,
    )


def _secure(directory: str | None, names: list[str]) -> None:
    """Refuse a --secure DIR that lacks a participant's files, or whose certificates will not
    be accepted (another authority, expired, another name), before anything starts."""
    if directory is None:
        return
    from cfot.certs import CertificateError, verify
    from cfot.protocol.errors import ConfigError
    from cfot.protocol.secure import credentials

    for name in names:
        try:
            verify(credentials(directory, name))
        except (ConfigError, CertificateError) as err:
            raise UsageError(str(err)) from None


def _participant(args: argparse.Namespace) -> int:
    from cfot.protocol.errors import ConfigError, SessionError
    from cfot.protocol.keys import sender_name
    from cfot.protocol.session import ConnectionSettings, zenoh_config
    from cfot.world import tow_geometry

    config = _config(args)  # refused, as cfot simulate refuses it, before a session is opened
    n = tow_geometry(config).n_asv
    if args.command == "agent" and not 1 <= args.id <= n:
        raise UsageError(f"agent: --id must be 1..{n}, got {args.id}")
    options = _options(args, progress=getattr(args, "progress", False))
    _fault_plan(args, options)
    identity = sender_name("agent", args.id) if args.command == "agent" else args.command
    _secure(args.secure, [identity])
    if args.command == "plant":
        from cfot.process_faults import ProcessFaultError, parse_expect

        try:
            options = dataclasses.replace(options, expect=tuple(parse_expect(spec) for spec in args.expect), hold=tuple(args.hold))
        except ProcessFaultError as err:
            raise UsageError(f"plant: --expect {err}") from None
    if args.link_log:
        _make_out(_out_dir(args.link_log, args.link_log, "--link-log"), "--link-log")
    if args.command == "plant" and args.out:
        _make_out(_out_dir(args.out, args.out))
    try:
        connection = ConnectionSettings.from_args(args)
        zenoh_config(connection, identity)  # every endpoint, the config file and the certificates checked now, not at the session's opening
    except ConfigError as err:
        raise UsageError(f"{args.command}: {err}") from None
    try:
        if args.command == "plant":
            from cfot.plant_process import main as plant_main

            return plant_main(config, options, connection)
        if args.command == "coordinator":
            from cfot.coordinator.process import main as coordinator_main

            return coordinator_main(config, options, connection)
        from cfot.agents.process import main as agent_main

        return agent_main(config, options, connection, args.id)
    except SessionError as err:  # Zenoh refused: a port in use, an endpoint it cannot reach
        print(f"cfot: {args.command}: {err}", file=sys.stderr)
        return 1


def _router(args: argparse.Namespace) -> int:
    from cfot.launch import router_config, router_main
    from cfot.protocol.errors import ConfigError, SessionError
    from cfot.protocol.secure import ROUTER

    listen = args.listen or [f"{'tls' if args.secure else 'tcp'}/127.0.0.1:7447"]
    if args.write_config:
        return _write_router_config(args, listen)
    _secure(args.secure, [ROUTER])
    try:
        config = router_config(listen, args.secure)
    except ConfigError as err:
        raise UsageError(f"router: {err}") from None
    try:
        return router_main(config)
    except SessionError as err:
        print(f"cfot: router: {err}", file=sys.stderr)
        return 1


def _write_router_config(args: argparse.Namespace, listen: list[str]) -> int:
    """``cfot router ... --write-config FILE``: the router's config for zenohd, not run.

    The certificates of --secure are named as the router's host will find them: not checked here."""
    from cfot.launch import zenohd_config
    from cfot.protocol.errors import ConfigError

    path = Path(args.write_config)
    if not path.parent.is_dir():
        raise UsageError(f"router: --write-config {path}: {path.parent} is not a directory")
    try:
        text = zenohd_config(listen, args.secure)
    except ConfigError as err:
        raise UsageError(f"router: {err}") from None
    try:
        path.write_text(text)
    except OSError as err:
        raise UsageError(f"router: --write-config {path}: cannot be written ({err.strerror or err})") from None
    print(f"zenohd -c {path} runs this router")
    return 0


def _certs(args: argparse.Namespace) -> int:
    """``cfot certs DIR``: a new authority and every participant's certificate and key."""
    from cfot.certs import CertificateError, CertificateSettings, issue
    from cfot.world import tow_geometry

    agents = args.agents if args.agents is not None else tow_geometry(_config(args)).n_asv
    hosts: dict[str, list[str]] = {}
    for text in args.host or ():
        name, equals, host = text.rpartition("=")
        hosts.setdefault(name if equals else "*", []).append(host)
    try:
        settings = CertificateSettings(agents=agents, monitors=args.monitors, days=args.days, ca_days=args.ca_days, hosts=hosts)
    except ValueError as err:
        raise UsageError(f"certs: {err}") from None
    out = _out_dir(args.dir, args.dir, "DIR")
    try:
        names = issue(out, settings)
    except CertificateError as err:
        raise UsageError(f"certs: {err}") from None
    print(f"An authority and {len(names)} certificates ({', '.join(names)}) in {out}/, valid {settings.days} days. "
          f"Give each participant ca.pem and its own .pem and .key; keep ca.key where certificates are issued.")
    return 0


def _run(args: argparse.Namespace) -> int:
    from cfot.launch import LaunchError, launch, participants
    from cfot.simulation import build

    from cfot.process_faults import ProcessFaultError, parse_faults

    config = _config(args)  # refuses a bad file before anything starts
    try:
        faults = parse_faults(args.kill, args.freeze, 3)
    except ProcessFaultError as err:
        raise UsageError(f"run: {err}") from None
    scenario = config.scenario
    out = _out_dir(args.out, f"runs/{scenario.name}-{args.config}-{args.plant}-distributed")
    options = _options(args, out=str(out), link_log=str(out / "logs"))
    _fault_plan(args, options)
    if args.secure and args.links != "tcp":
        raise UsageError("run: --links udp is for plain runs: secure mode's links are tls/ only")
    if args.router and args.links != "tcp":
        raise UsageError("run: --links udp is peer to peer only: Zenoh 1.10 keeps one link per client of a router, so the samples would all go on TCP")
    listen = _door_endpoints(args)
    _secure(args.secure, participants(N_ASV, args.router) + (["monitor/1"] if args.record and args.router else []))
    record = _record_target(args.record, config, _recording_settings(args)) if args.record else None
    _make_out(out)
    results_file = out / "results.npz"
    results_file.unlink(missing_ok=True)
    bar, update = _progress_bar(f"{scenario.name} ({args.config}, {args.plant}, distributed)", args.quiet)
    from cfot.protocol.errors import SessionError

    try:
        with bar:
            outcome = launch(options, n_asv=N_ASV, router=args.router, log_dir=out / "logs", on_progress=update, secure=args.secure, faults=faults,
                             links=args.links, listen=listen, record=record, on_death=_named_at_once)
    except SessionError as err:  # the door or the recorder could not open (a port in use)
        print(f"cfot: run: {err}", file=sys.stderr)
        return 1
    except LaunchError as err:  # named already, by _named_at_once
        print("cfot run: every process it started is stopped", file=sys.stderr)
        _report_partial(results_file, config, out, args, err.reason)
        return 3
    if outcome.stopped:
        print(f"cfot run: {outcome.stopped}; every participant is stopped", file=sys.stderr)
        _report_partial(results_file, config, out, args)
        return outcome.exit_code or 1
    if not results_file.exists():
        print(f"cfot run: the plant exited with code {outcome.plant_code} without writing {results_file}", file=sys.stderr)
        return 3
    results = _with_force_limits(results_file, config, build)
    return _report(results, config, out, args, _run_meta(args, out))


def _named_at_once(death: str) -> None:
    """cfot run's first words on a participant that died: said before the others are stopped
    (above the progress bar, if one is drawn)."""
    from tqdm import tqdm

    tqdm.write(f"cfot run: {death}", file=sys.stderr)
    sys.stderr.flush()


def _door_endpoints(args: argparse.Namespace) -> tuple[str, ...]:
    """``cfot run --listen``'s endpoints, checked (UsageError naming a refused one)."""
    from cfot.protocol.errors import ConfigError
    from cfot.protocol.secure import check_tls
    from cfot.protocol.session import check_endpoint

    listen = tuple(args.listen or ())
    try:
        for endpoint in listen:
            check_endpoint(endpoint, "--listen")
        if args.secure and (listen or args.record) and not args.router:
            raise ConfigError("--listen and --record with --secure need --router: a peer trusts no router certificate, and the door is a router")
        if args.secure and listen:
            check_tls(list(listen), "listen")
    except ConfigError as err:
        raise UsageError(f"run: {err}") from None
    return listen


def _recording_file(text: str, flag: str) -> Path:
    """An MCAP file to write, checked before anything starts: not a directory, in a writable directory."""
    path = Path(text)
    if path.suffix != ".mcap":
        raise UsageError(f"{flag} {path}: a recording's name ends in .mcap")
    if path.is_dir():
        raise UsageError(f"{flag} {path}: is a directory")
    if not path.parent.is_dir():
        raise UsageError(f"{flag} {path}: {path.parent} is not a directory")
    if not os.access(path.parent, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise UsageError(f"{flag} {path}: cannot be written")
    return path


def _recording_settings(args: argparse.Namespace) -> dict:
    """The run's choices a recording keeps beside the scenario (``cfot.settings``)."""
    names = ("run", "scenario", "config", "plant", "clock", "time_scale", "deadline", "drop", "delay", "duplicate", "reorder", "seed", "faults")
    out = {name: getattr(args, name) for name in names if hasattr(args, name)}
    out["configuration"] = out.pop("config")
    out.setdefault("plant", "ideal")
    return out


def _record_target(text: str, config: Config, options: dict):
    from cfot.door import RecordTarget
    from cfot.recording import settings_of

    path = _recording_file(text, "--record")
    scenario_text = Path(config.scenario.source).read_text()
    return RecordTarget(path, scenario_text, settings_of(config, options))


def _observer_config(args: argparse.Namespace):
    from cfot.observe import MONITOR_ID, observer_config
    from cfot.protocol.errors import ConfigError
    from cfot.protocol.session import ConnectionSettings

    _secure(args.secure, [MONITOR_ID])
    try:
        return observer_config(ConnectionSettings.from_args(args))
    except ConfigError as err:
        raise UsageError(f"{args.command}: {err}") from None


def _monitor(args: argparse.Namespace) -> int:
    if args.foxglove is not None:
        return _foxglove_monitor(args)
    from cfot.observe import ScenarioFit, monitor_main
    from cfot.protocol.errors import SessionError
    from cfot.summary import planned_path
    from cfot.world import build_world

    config = _config(args)
    zconfig = _observer_config(args)
    world = build_world(config)
    path = planned_path({"reference": world.reference.position})
    try:
        return monitor_main(zconfig, args.run, path, args.duration, args.json, args.refresh, ScenarioFit("monitor", config.scenario, world.geometry.n_asv))
    except SessionError as err:
        print(f"cfot: monitor: {err}", file=sys.stderr)
        return 1


def _record(args: argparse.Namespace) -> int:
    from cfot.observe import ScenarioFit, record_main
    from cfot.protocol.errors import SessionError
    from cfot.recording import settings_of
    from cfot.world import tow_geometry

    config = _config(args)
    path = _recording_file(args.file, "FILE")
    zconfig = _observer_config(args)
    settings = settings_of(config, _recording_settings(args))
    try:
        fit = ScenarioFit("record", config.scenario, tow_geometry(config).n_asv)
        return record_main(zconfig, args.run, path, Path(config.scenario.source).read_text(), settings, args.duration, fit)
    except SessionError as err:
        print(f"cfot: record: {err}", file=sys.stderr)
        return 1


def _open_recording(text: str):
    from cfot.recording import RecordingError, open_recording

    if not Path(text).is_file():
        raise UsageError(f"{text}: no such file")
    try:
        return open_recording(text)
    except RecordingError as err:
        raise UsageError(str(err)) from None


def _replay(args: argparse.Namespace) -> int:
    from cfot.recording import RecordingError
    from cfot.replay import replay

    recording = _open_recording(args.file)
    out = _out_dir(args.out, f"runs/replay-{Path(args.file).stem}")
    try:
        result = replay(recording)
    except RecordingError as err:
        raise UsageError(str(err)) from None
    _make_out(out)
    np.savez_compressed(out / "results.npz", **result.results)
    if result.missing_commands:
        print(f"cfot replay: {result.missing_commands} steps lack a recorded command: the last one stands in (the plant's autopilot is not replayed)", file=sys.stderr)
    meta = {"clock": recording.settings.get("clock"), "distributed": True, "replayed_from": str(args.file),
            "missing_commands": result.missing_commands, "state_mismatches": result.state_mismatches}
    return _report(result.results, result.config, out, args, meta)


def _inspect(args: argparse.Namespace) -> int:
    from cfot.replay import inspect

    recording = _open_recording(args.file)
    found = inspect(recording)
    snapshot = found.traffic.snapshot()
    snapshot["invalid"] = found.invalid
    if args.json:
        print(json.dumps(snapshot, indent=1))
        return 0
    from rich.console import Console

    from cfot.monitor_view import render

    Console(width=None if sys.stdout.isatty() else 150).print(render(snapshot))
    invalid = sum(found.invalid.values())
    print(f"{len(recording.entries)} entries; {invalid} messages that do not fit their channel" + (f": {found.invalid}" if invalid else ""))
    return 0


def _run_meta(args: argparse.Namespace, out: Path) -> dict:
    """What summary.json says of a distributed run beside its results: the clock, and the links' totals."""
    from cfot.link_record import totals

    return {"clock": args.clock, "distributed": True, "link": totals(out / "logs")}


def _with_force_limits(results_file: Path, config: Config, build, failed: str = "") -> dict:
    """The plant's results with the object's force limits (the coordinator's, which the plant does not know)
    and the solver faults the controllers' processes recorded in ``logs/`` (``cfot.solver_record``),
    written back. ``failed``: why the run failed though the plant may have ended it as usual; results
    that say complete are marked incomplete for it."""
    from cfot.solver_record import as_arrays, read_records

    with np.load(results_file) as stored:
        results = dict(stored)
    if failed and bool(results["complete"]):
        results |= {"complete": np.array(False), "stop_reason": np.array(failed)}
    results["object_force_lower"], results["object_force_upper"] = build(config).force_limits
    results |= as_arrays(read_records(results_file.parent / "logs"))
    np.savez_compressed(results_file, **results)
    return results


def _report_partial(results_file: Path, config: Config, out: Path, args: argparse.Namespace, failed: str = "") -> None:
    """Whatever the plant recorded of a run stopped early: summary and figures, marked incomplete.

    If the plant died before it wrote results.npz, they are built from its journal. ``failed``:
    why the run failed though the plant may have ended it as usual (a participant that ended
    early): its results, if they say complete, are marked incomplete for it.
    """
    from cfot.record import JOURNAL, replay_journal
    from cfot.simulation import build
    from cfot.world import build_world

    journal = out / JOURNAL
    if not results_file.exists() and journal.exists():  # the plant died: what it had recorded, step by step
        try:
            recorder = replay_journal(build_world(config), journal)
        except (OSError, ValueError) as err:
            print(f"cfot run: could not read {journal}: {err}", file=sys.stderr)
            return
        if recorder.steps == 0:
            journal.unlink()
            print("cfot run: nothing was recorded (the plant's journal holds no step)", file=sys.stderr)
            return
        died = f"the plant died after step {recorder.steps}"
        np.savez_compressed(results_file, **recorder.results(False, config.run.damping, died))
        journal.unlink()
        print(f"cfot run: {results_file} was built from the plant's journal: {recorder.steps} steps, marked incomplete", file=sys.stderr)
    if not results_file.exists():
        print(f"cfot run: nothing was recorded ({results_file} was not written)", file=sys.stderr)
        return
    results = _with_force_limits(results_file, config, build, failed)
    if results["admm_iterations"].shape[0] == 0:
        print(f"cfot run: the run was stopped before its first step; {results_file} holds the start only", file=sys.stderr)
        return
    _report(results, config, out, args, _run_meta(args, out))


def _campaign(args: argparse.Namespace) -> int:
    """``cfot study campaign``: seeded harbours run in parallel (cfot.campaign)."""
    from collections import Counter

    from cfot.campaign.generate import GeneratorSettings
    from cfot.campaign.runner import run_campaign

    out = _out_dir(args.out, f"runs/campaign-{args.seed}-{args.config}" + ("" if args.plant == "ideal" else f"-{args.plant}"))
    settings = GeneratorSettings(leg_length=(min(10.0, args.max_leg), args.max_leg))

    def progress(done: int, total: int, row: dict) -> None:
        print(f"[{done}/{total}] seed {row['seed']}: {row['outcome']} {row.get('violations') or ''}", file=sys.stderr, flush=True)

    result = run_campaign(args.count, args.seed, out, args.config, args.jobs, settings, progress, plant=args.plant)
    counts = Counter(row["outcome"] for row in result.rows)
    print(f"{', '.join(f'{o} {c}' for o, c in sorted(counts.items()))} of {len(result.rows)} in {result.wall_s:.0f} s. Results in {out}/")
    return 0


def _animate(args: argparse.Namespace) -> int:
    """``cfot animate DIR``: the run in DIR as a moving picture, DIR/animation.gif or .mp4."""
    from cfot.animation import AnimationError, write_animation

    directory = Path(args.dir)
    if not directory.is_dir():
        raise UsageError(f"animate: {directory}: not a directory")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise UsageError(f"animate: {directory}: cannot be written")
    try:
        out = write_animation(directory, args.format, args.fps, args.every)
    except AnimationError as err:
        raise UsageError(f"animate: {err}") from None
    print(f"{out}")
    return 0


def _export(args: argparse.Namespace) -> int:
    """``cfot export FILE.mcap --foxglove OUT.mcap``: a recording as a file Foxglove reads."""
    from cfot.foxglove_export import ExportError, export

    try:
        counts = export(Path(args.file), Path(args.foxglove))
    except ExportError as err:
        raise UsageError(f"export: {err}") from None
    refused = f"; refused: {', '.join(f'{reason} {n}' for reason, n in sorted(counts.refused.items()))}" if counts.refused else ""
    print(f"{counts.read} recorded messages, {counts.decoded} decoded, written as {sum(counts.written.values())} "
          f"Foxglove messages on {len(counts.written)} channels into {args.foxglove}{refused}")
    return 0


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0..65535 (0: any free one), got {text!r}")
    return value


def _foxglove_monitor(args: argparse.Namespace) -> int:
    """``cfot monitor --foxglove [PORT]``: the live run over the Foxglove WebSocket protocol, until it ends."""
    import signal
    import threading

    from cfot.foxglove_scene import Harbour
    from cfot.foxglove_server import describe, serve
    from cfot.protocol.errors import ConfigError, SessionError
    from cfot.protocol.keys import check_run_id, sender_name
    from cfot.protocol.session import ConnectionSettings, zenoh_config
    from cfot.world import build_world

    config = _config(args)
    try:
        check_run_id(args.run)
    except ValueError as err:
        raise UsageError(f"monitor: --run {args.run!r}: {err}") from None
    identity = sender_name("monitor", 1)
    _secure(args.secure, [identity])
    try:
        zconfig = zenoh_config(ConnectionSettings.from_args(args), identity)
    except ConfigError as err:
        raise UsageError(f"monitor: {err}") from None
    harbour = Harbour.of(build_world(config))
    stop = threading.Event()
    for number in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(number, lambda *_: stop.set())

    def ready(port: int) -> None:
        print(f"foxglove: ws://{args.foxglove_host}:{port} serves run {args.run} (open it in Foxglove: Open connection, "
              f"Foxglove WebSocket)", flush=True)

    try:
        counts = serve(harbour, zconfig, args.run, args.foxglove, args.foxglove_host, args.duration, stop, ready)
    except SessionError as err:
        print(f"cfot: monitor: {err}", file=sys.stderr)
        return 1
    except RuntimeError as err:  # the SDK's: the port is taken, the host cannot be bound
        print(f"cfot: monitor: --foxglove {args.foxglove} on {args.foxglove_host}: {err}", file=sys.stderr)
        return 1
    print(describe(counts) + (" (the run ended)" if counts.done else ""), flush=True)
    return 0


def _fault_study(args: argparse.Namespace) -> int:
    """``cfot study faults``: lossy, slow and bursty links, each case a whole ``cfot run`` (cfot.fault_study)."""
    from cfot.fault_study import TABLE_NAME, run_fault_study

    if args.config != "constant":
        raise UsageError("study faults: the constant configuration only (--config constant)")
    config = _config(args)  # a bad scenario refused before anything runs
    if not (math.isfinite(args.burst_at) and args.burst_at >= 0):
        raise UsageError(f"study faults: --burst-at must be a time of the run in s (>= 0), got {args.burst_at!r}")
    out = _out_dir(args.out, f"runs/faults-{config.scenario.name}")
    _make_out(out)

    def progress(done: int, total: int, row: dict) -> None:
        print(f"[{done}/{total}] {row['case']} seed {row['seed']}: {row['outcome']} in {row['wall_s']:.0f} s {row.get('violations') or ''}",
              file=sys.stderr, flush=True)

    try:
        run_fault_study(out, args.scenario, tuple(args.seeds), args.jobs or 1, args.deadline, args.burst_at, tuple(args.cases or ()), progress=progress)
    except ValueError as err:
        raise UsageError(f"study faults: {err}") from None
    print((out / TABLE_NAME).read_text(), end="")
    print(f"Results in {out}/")
    return 0


def _study(args: argparse.Namespace) -> int:
    from cfot.study import run_linearization_study

    if args.name == "campaign":
        return _campaign(args)
    if args.name == "faults":
        return _fault_study(args)

    out = _out_dir(args.out, "runs/linearization")
    _make_out(out)
    table = run_linearization_study(out)
    for a, e1, e2 in zip(table["angles_deg"], table["scenario1"], table["scenario2"]):
        print(f"{a:5.0f} deg  scenario 1: {e1:.4f} m  scenario 2: {e2:.4f} m")
    print(f"Results in {out}/")
    return 0


def _scenario_flags(p: argparse.ArgumentParser, plant: bool = True) -> None:
    p.add_argument("--scenario", default="rotterdam", help=f"a builtin scenario ({', '.join(builtin_scenarios())}) or a TOML file")
    p.add_argument("--config", choices=CONFIGURATIONS, default="constant", help="constant configuration or towline model")
    if plant:
        p.add_argument("--plant", choices=PLANT_KINDS, default="ideal", help="the paper's ideal plant or the coupled catenary plant")


def _log_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log-level", choices=LOG_LEVELS, default="info", help="the least severe log lines written (default info)")


def _process_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", default="cfot", help="run id: the Zenoh key namespace cfot/<run>/")
    p.add_argument("--clock", choices=CLOCKS, default="lockstep", help="lockstep (reproducible) or realtime")
    p.add_argument("--time-scale", type=_seconds, default=1.0, help="realtime: simulated seconds per wall second (positive)")
    p.add_argument("--deadline", type=_seconds, default=10.0, help="s a lockstep wait lasts before a message counts as lost")
    p.add_argument("--startup", type=_seconds, default=60.0, help="s the plant waits for every participant to join")
    p.add_argument("--silence", type=_seconds, default=None, metavar="S",
                   help="s of wall time without a message before a peer is logged as silent, and its return (default 2, at least three realtime ticks)")
    faults = p.add_argument_group("message faults (injected where each participant receives; protocol/README.md)")
    faults.add_argument("--drop", type=_probability, default=0.0, metavar="P", help="probability that a sample is lost, on every link")
    faults.add_argument("--delay", type=_delay, default=(0.0, 0.0), metavar="S[:J]", help="s every sample is held, plus up to J s drawn uniformly")
    faults.add_argument("--duplicate", type=_probability, default=0.0, metavar="P", help="probability that a sample arrives twice")
    faults.add_argument("--reorder", type=_probability, default=0.0, metavar="P", help="probability that a sample is passed by the next one")
    faults.add_argument("--seed", type=int, default=0, help="seed of the fault draws (each participant's are seeded by it and its name)")
    faults.add_argument("--faults", metavar="FILE", default=None, help="a faults file: TOML [[rule]] tables, a plan per link and time window")


DESCRIPTIONS = {
    "run": "The main job: the plant, the coordinator and each ASV as separate processes talking over Zenoh "
    "(peer to peer on loopback, or around a router with --router). Writes results.npz, summary.json, the "
    "figures and each process's log into --out. SIGINT, SIGTERM and SIGHUP stop every process, keeping what was recorded. "
    "--listen ENDPOINT makes the run joinable there (cfot monitor, cfot record) and --record FILE.mcap records it.",
    "simulate": "The same transport in one process: the controllers hand their words over directly. Writes what "
    "cfot run writes, without the logs.",
    "plant": "The plant of a distributed run as a process of its own: it owns the clock, integrates the vessels "
    "and writes results.npz into --out.",
    "coordinator": "The coordinator of a distributed run: the object's MPC, the allocation and the ADMM negotiation.",
    "agent": "ASV --id of a distributed run: its MPC and its side of the negotiation.",
    "router": "A Zenoh router in a process of its own, for participants that join as clients (--mode client --connect ...).",
    "certs": "A certificate authority, and a certificate and key (mode 0600) for each participant of a secure run: plant, "
    "coordinator, agent/1..N, monitor/1..M and router, each certificate's common name the participant's name. "
    "Every process then takes --secure DIR.",
    "animate": "The run in DIR (its results.npz, summary.json and the scenario summary.json names) as a moving "
    "picture: the harbour with the hulls, towlines, obstacles and the moving obstacle at each step, the tracks so far, "
    "the time, and a close-up that follows the object. Writes DIR/animation.gif or DIR/animation.mp4.",
    "export": "A recording (cfot record, cfot run --record) as an MCAP file Foxglove reads: the scene (hulls, towlines, "
    "obstacles, the reference path) as foxglove.SceneUpdate, the vessels' frames and poses, the log, and plots of the ADMM "
    "residuals, iterations and towline tensions as JSON with their JSON Schemas.",
    "monitor": "Watch a run from outside, read-only (no publisher, no liveliness token): its participants, the traffic of every key "
    "(rates, latencies, messages lost, refusals by reason) and the negotiation of every step, live, or as JSON with --json. Joins as a "
    "client of --connect ENDPOINT (what cfot run --listen prints), retrying it for 30 s; ends when the run ends, after --duration or at a signal. --foxglove [PORT]: serve it live over the Foxglove WebSocket "
    "protocol instead (the scene, poses, frames, plots and log of cfot export).",
    "record": "Record a run started elsewhere into an MCAP file: every message on its keys (the wire bytes, the receive time), its "
    "liveliness changes and refused samples, and --scenario/--config/--plant as the run's metadata (they are not on the wire).",
    "replay": "Rebuild a run's results.npz, summary.json and figures from its recording alone (the scenario and settings in its metadata).",
    "inspect": "Read a recording: per key the messages, rates, latencies, messages lost and refusals, the negotiation per step, "
    "and the messages that do not decode or fit their channel's schema.",
    "study": "Studies of the method. linearization: Appendix A's linearisation errors, per angle. campaign: seeded harbours (routes, obstacles, traffic) run in parallel, with a table of outcomes. faults: cfot run through lossy, slow and bursty links (drop 0-30 %, delay 0.1 and 0.3 Ts, an agent silent 3 steps), with a table and a figure.",
}


def parser() -> argparse.ArgumentParser:
    from cfot.certs import CA_DAYS, CERTIFICATE_DAYS

    p = _Parser(prog="cfot", description="Cooperative floating object transport: ASVs towing a floating object, negotiating by distributed MPC and ADMM.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    runp = sub.add_parser("run", help="every vessel its own process (the main job)", description=DESCRIPTIONS["run"])
    _scenario_flags(runp)
    _process_flags(runp)
    runp.add_argument("--out", help="output directory (default runs/<scenario>-<config>-<plant>-distributed)")
    runp.add_argument("--router", action="store_true", help="start a Zenoh router process too; the others join it as clients")
    runp.add_argument("--links", choices=LINKS, default="tcp",
                      help="tcp (default), or udp: the samples best effort on Zenoh UDP links (lost packets stay lost), "
                      "declarations and liveliness on a TCP link beside each (plain, peer to peer only)")
    runp.add_argument("--no-figures", action="store_true", help="write results.npz and summary.json only")
    runp.add_argument("--quiet", action="store_true", help="no progress bar (there is none when standard error is not a terminal)")
    add_secure_argument(runp)
    runp.add_argument("--kill", action="append", default=[], metavar="NAME@T[:R]",
                      help="SIGKILL NAME (coordinator, agent/I, plant) at simulated time T s; restart it R simulated s later")
    runp.add_argument("--freeze", action="append", default=[], metavar="NAME@T:D",
                      help="SIGSTOP NAME (coordinator, agent/I) at simulated time T s, SIGCONT D simulated s later")
    runp.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                      help="make the run joinable at ENDPOINT (repeatable), e.g. tcp/127.0.0.1:7447: cfot monitor --connect ENDPOINT attaches")
    runp.add_argument("--record", metavar="FILE.mcap", default=None, help="record every message of the run into FILE.mcap (cfot replay, cfot inspect)")
    _log_flag(runp)
    runp.set_defaults(func=_run)
    for name in ("monitor", "record"):
        text = {"monitor": "watch a run live (read-only)", "record": "record a run into an MCAP file"}[name]
        obs = sub.add_parser(name, help=text, description=DESCRIPTIONS[name])
        if name == "record":
            obs.add_argument("file", metavar="FILE.mcap", help="the recording to write")
        obs.add_argument("--run", default="cfot", help="run id: the Zenoh key namespace cfot/<run>/ (default cfot)")
        _scenario_flags(obs)
        obs.add_argument("--clock", choices=CLOCKS, default="lockstep", help=argparse.SUPPRESS if name == "monitor" else "the run's clock, for the recording's settings")
        obs.add_argument("--duration", type=_seconds, default=None, metavar="S", help="stop after S seconds (default: when the run ends, or at a signal)")
        if name == "monitor":
            obs.add_argument("--json", action="store_true", help="no live view: print every figure as JSON at the end")
            obs.add_argument("--refresh", type=_seconds, default=4.0, help="live view refreshes per second (default 4)")
            obs.add_argument("--foxglove", type=_port, nargs="?", const=8765, default=None, metavar="PORT",
                             help="serve the run over the Foxglove WebSocket protocol on PORT instead (default 8765; 0: any free port, printed)")
            obs.add_argument("--foxglove-host", default="127.0.0.1", metavar="HOST", help="the address the Foxglove server listens on (default 127.0.0.1)")
        add_connection_arguments(obs)
        _log_flag(obs)
        obs.set_defaults(func=_monitor if name == "monitor" else _record)
    rep = sub.add_parser("replay", help="rebuild results.npz, summary.json and the figures from a recording", description=DESCRIPTIONS["replay"])
    rep.add_argument("file", metavar="FILE.mcap", help="a recording (cfot record, cfot run --record)")
    rep.add_argument("--out", help="output directory (default runs/replay-<file>)")
    rep.add_argument("--no-figures", action="store_true", help="write results.npz and summary.json only")
    _log_flag(rep)
    rep.set_defaults(func=_replay)
    ins = sub.add_parser("inspect", help="per key the counts, gaps, refusals and latencies of a recording", description=DESCRIPTIONS["inspect"])
    ins.add_argument("file", metavar="FILE.mcap", help="a recording (cfot record, cfot run --record)")
    ins.add_argument("--json", action="store_true", help="the figures as JSON")
    _log_flag(ins)
    ins.set_defaults(func=_inspect)
    sim = sub.add_parser("simulate", help="the transport system in one process", description=DESCRIPTIONS["simulate"])
    _scenario_flags(sim)
    sim.add_argument("--out", help="output directory (default runs/<scenario>-<config>-<plant>)")
    sim.add_argument("--no-figures", action="store_true", help="write results.npz and summary.json only")
    sim.add_argument("--quiet", action="store_true", help="no progress bar (there is none when standard error is not a terminal)")
    _log_flag(sim)
    sim.set_defaults(func=_simulate)
    for name, text in (("plant", "the plant process (owns the clock)"), ("coordinator", "the coordinator process"), ("agent", "an ASV agent process")):
        part = sub.add_parser(name, help=text, description=DESCRIPTIONS[name])
        _scenario_flags(part)  # the coordinator places ASV 3 by the plant's lines (cfot.world.allocation_settings); the controllers estimate the current on the plants [run] current_estimate names
        _process_flags(part)
        add_connection_arguments(part)
        _log_flag(part)
        part.add_argument("--link-log", metavar="DIR", default=None, help="write this participant's fault log and inbox counts into DIR at its end")
        if name == "plant":
            part.add_argument("--out", help="directory for results.npz")
            part.add_argument("--progress", action="store_true", help="write a line of progress per step on standard output (for cfot run)")
            part.add_argument("--expect", action="append", default=[], metavar="NAME@T",
                              help="lockstep: at simulated time T s, wait for NAME to be back (restarted by cfot run --kill)")
            part.add_argument("--hold", action="append", default=[], type=_seconds, metavar="T",
                              help="lockstep: pause at simulated time T s for cfot run to carry out a process fault")
        if name == "agent":
            part.add_argument("--id", type=int, required=True, help="the ASV's index, 1..N")
        part.set_defaults(func=_participant)
    router = sub.add_parser("router", help="a Zenoh router in a process of its own", description=DESCRIPTIONS["router"])
    router.add_argument("--listen", action="append", help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447, tls/ with --secure)")
    add_secure_argument(router)
    router.add_argument("--write-config", metavar="FILE", default=None, help="write this router's zenoh config into FILE, for zenohd -c FILE, instead of running it")
    _log_flag(router)
    router.set_defaults(func=_router)
    certs = sub.add_parser("certs", help="a certificate authority and each participant's certificate and key", description=DESCRIPTIONS["certs"])
    certs.add_argument("dir", metavar="DIR", help="a new directory (or one without certificates) to write them into")
    _scenario_flags(certs, plant=False)
    certs.add_argument("--agents", type=_positive_int, default=None, metavar="N", help="certificates for agent/1..agent/N (default: the scenario's formation)")
    certs.add_argument("--monitors", type=int, default=1, metavar="M", help="certificates for monitor/1..monitor/M, read-only observers (default 1)")
    certs.add_argument("--days", type=_positive_int, default=CERTIFICATE_DAYS, metavar="D", help=f"days each participant's certificate is valid (default {CERTIFICATE_DAYS})")
    certs.add_argument("--ca-days", type=_positive_int, default=CA_DAYS, metavar="D", help=f"days the authority is valid (default {CA_DAYS})")
    certs.add_argument("--host", action="append", metavar="[NAME=]HOST",
                       help="another host name or address a participant listens on (NAME=HOST: that participant's only; repeatable)")
    _log_flag(certs)
    certs.set_defaults(func=_certs)
    animate = sub.add_parser("animate", help="the run in DIR as a moving picture (GIF or MP4)", description=DESCRIPTIONS["animate"])
    animate.add_argument("dir", metavar="DIR", help="a run's output directory (cfot run or cfot simulate --out)")
    animate.add_argument("--format", choices=("gif", "mp4"), default="gif", help="DIR/animation.gif (default) or DIR/animation.mp4 (H.264)")
    animate.add_argument("--fps", type=_seconds, default=10.0, help="frames per second of the picture (default 10: one step a frame)")
    animate.add_argument("--every", type=_positive_int, default=1, metavar="N", help="draw every N-th step (and the last; default 1: all)")
    _log_flag(animate)
    animate.set_defaults(func=_animate)
    exp = sub.add_parser("export", help="a recording as an MCAP file Foxglove reads", description=DESCRIPTIONS["export"])
    exp.add_argument("file", metavar="FILE.mcap", help="a recording (cfot record, cfot run --record)")
    exp.add_argument("--foxglove", metavar="OUT.mcap", required=True, help="the Foxglove file to write (replaced if it exists)")
    _log_flag(exp)
    exp.set_defaults(func=_export)
    study = sub.add_parser("study", help="studies of the method", description=DESCRIPTIONS["study"])
    study.add_argument("name", choices=("linearization", "campaign", "faults"),
                       help="linearization: Appendix A's linearisation errors; campaign: seeded harbours; faults: lossy, slow, bursty links")
    study.add_argument("--out", help="output directory (default runs/linearization, runs/campaign-<seed>-<config>)")
    study.add_argument("--count", type=_positive_int, default=200, help="campaign: scenarios to run (after the feasibility filter)")
    study.add_argument("--seed", type=int, default=0, help="campaign: its seed; scenario i has the seed S*100000+i")
    study.add_argument("--config", choices=CONFIGURATIONS, default="constant", help="campaign: the configuration")
    study.add_argument("--plant", choices=PLANT_KINDS, default="ideal", help="campaign: the paper's ideal plant or the coupled catenary plant")
    study.add_argument("--jobs", type=_positive_int, default=None, help="campaign: worker processes (default: os.cpu_count())")
    study.add_argument("--max-leg", type=_seconds, default=80.0, help="campaign: longest leg drawn (m), to bound runs")
    study.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3], help="faults: the seeds of the cases that draw at random")
    study.add_argument("--scenario", default="rotterdam", help="faults: a builtin scenario or a TOML file")
    study.add_argument("--deadline", type=_seconds, default=0.05, help="faults: s a lockstep wait lasts beyond a message's latency")
    study.add_argument("--burst-at", type=float, default=120.0, help="faults: s at which agent/2 falls silent for 3 steps")
    study.add_argument("--cases", nargs="+", metavar="NAME", help="faults: only the cases whose names start so (drop, delay, burst, 'drop 20%%')")
    study.set_defaults(func=_study)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = parser().parse_args(argv)
        logging.basicConfig(level=getattr(args, "log_level", "info").upper(), format=LOG_FORMAT)
        return args.func(args)
    except UsageError as err:
        print(f"cfot: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
