"""``cfot run``: the plant, the coordinator and the N agents as separate OS processes.

Peer to peer over loopback: each process listens on a port of its own and connects
to every other's (no router, no multicast scouting); with ``router=True`` a Zenoh
router process is started too and the others join it as clients. With ``secure`` (a
directory of certificates, ``cfot certs``) every endpoint is ``tls/`` and every
process is told ``--secure DIR``. The launcher watches its children: when the plant
finishes it collects results.npz; when any process dies first it names it at once
(exit code or signal, the end of its log; after a forged 'done', every participant that
took it) and stops the others; on SIGINT, SIGTERM or
SIGHUP it stops every process it started, the plant writing what it had recorded.
Each child is told the launcher's pid (``CFOT_LAUNCHER_PID``) and stops by itself if
the launcher dies, even by SIGKILL (``cfot.stopping``). The plant reports each step on
its standard output, for the launcher's progress bar.
"""

from __future__ import annotations

import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cfot.config import LINKS, ProcessOptions
from cfot.process_faults import ProcessFault, expect_flags
from cfot.record import PROGRESS_PREFIX, Progress
from cfot.stopping import LAUNCHER_ENV, SIGNALS, StopRequests

if TYPE_CHECKING:
    from cfot.door import RecordTarget
    from cfot.protocol.secure import Credentials


class LaunchError(RuntimeError):
    """A participant died, or would not start. ``reason`` names it and says how; ``tail`` is
    the end of its log ("" without one); the message is the two together."""

    def __init__(self, reason: str, tail: str = "") -> None:
        super().__init__(reason + tail)
        self.reason = reason
        self.tail = tail


#: Where listen ports are drawn from: below Linux's ephemeral range (32768-60999), which
#: the participants' own outgoing connections take their source ports from. A port the
#: kernel hands out for "port 0" is in that range, and a participant's connection could
#: take it between the launcher choosing it and its owner binding it (seen: "Address
#: already in use" from the coordinator at start-up).
LISTEN_PORTS = range(20000, 32768)


def free_ports(count: int, udp: bool = False) -> list[int]:
    """``count`` distinct loopback ports that are free now, drawn at random from LISTEN_PORTS
    (with ``udp``, free for UDP as well as TCP)."""
    rng = random.SystemRandom()
    sockets, ports = [], []
    try:
        while len(ports) < count:
            port = rng.choice(LISTEN_PORTS)
            if port in ports:
                continue
            taken = [socket.socket()] + ([socket.socket(type=socket.SOCK_DGRAM)] if udp else [])
            try:
                for s in taken:
                    s.bind(("127.0.0.1", port))
            except OSError:
                for s in taken:
                    s.close()
                continue
            sockets.extend(taken)
            ports.append(port)
    finally:
        for s in sockets:
            s.close()
    return ports


@dataclass
class Child:
    name: str
    process: subprocess.Popen
    gone: str = ""  # why it is not running on purpose (a --kill), "" if it should be
    faulted: str = ""  # the last process fault carried out on it ("" if none): its leaving may be ours


def _common(options: ProcessOptions) -> list[str]:
    return [
        "--run", options.run,
        "--scenario", options.scenario,
        "--config", options.configuration,
        "--clock", options.clock,
        "--time-scale", repr(options.time_scale),
        "--deadline", repr(options.deadline),
        "--startup", repr(options.startup),
        "--log-level", options.log_level,
        "--drop", repr(options.drop),
        "--delay", f"{options.delay!r}:{options.jitter!r}",
        "--duplicate", repr(options.duplicate),
        "--reorder", repr(options.reorder),
        "--seed", str(options.seed),
    ] + (["--silence", repr(options.silence)] if options.silence is not None else []) + (["--faults", options.faults] if options.faults else []) + (
        ["--link-log", options.link_log] if options.link_log else []
    )  # fmt: skip


def participants(n_asv: int, router: bool = False) -> list[str]:
    """The names of the processes a run starts (its router last, if any)."""
    return ["coordinator"] + [f"agent/{i}" for i in range(1, n_asv + 1)] + ["plant"] + (["router"] if router else [])


def endpoints_of(host_port: str, links: str = "tcp", secure: bool = False) -> list[str]:
    """The endpoints of a participant at ``host:port``: ``tls/`` in secure mode, else ``tcp/``;
    with ``links`` "udp" a ``tcp/`` one for the declarations and liveliness (reliable) and a
    ``udp/`` one on the same port for the samples (best effort: a lost packet stays lost)."""
    if links not in LINKS:
        raise ValueError(f"links must be one of {', '.join(LINKS)}, not {links!r}")
    if secure:
        if links != "tcp":
            raise ValueError("secure mode's links are tls/ only: --links udp is for plain runs")
        return [f"tls/{host_port}"]
    if links == "udp":
        return [f"tcp/{host_port}?rel=1", f"udp/{host_port}?rel=0"]
    return [f"tcp/{host_port}"]


def commands(
    options: ProcessOptions, n_asv: int, router: bool = False, secure: str | None = None, links: str = "tcp", door: str | None = None, listen: tuple[str, ...] = ()
) -> dict[str, list[str]]:
    """The command line of every participant (and of the router), by name.

    ``door``: peer to peer, an endpoint every participant connects to as well (the run's
    door, ``cfot.door``); ``listen``: with a router, more endpoints it listens on."""
    names = participants(n_asv)
    ports = free_ports(len(names) + 1, udp=links == "udp")
    base = [sys.executable, "-m", "cfot.cli"]
    secure_flags = ["--secure", secure] if secure else []
    link_flags = ["--best-effort"] if links == "udp" else []
    out: dict[str, list[str]] = {}
    if router:
        if links != "tcp":  # measured: every sample went on the TCP link
            raise ValueError("--links udp is peer to peer only: Zenoh 1.10 keeps one link per client of a router, so the samples would all go on TCP")
        router_endpoint = endpoints_of(f"127.0.0.1:{ports[-1]}", links, bool(secure))[0]
        out["router"] = base + ["router", "--listen", router_endpoint] + [flag for e in listen for flag in ("--listen", e)] + secure_flags
        links_of = {name: ["--mode", "client", "--connect", router_endpoint, "--no-multicast-scouting"] for name in names}
    else:
        endpoints = {name: endpoints_of(f"127.0.0.1:{port}", links, bool(secure)) for name, port in zip(names, ports)}
        links_of = {}
        for n, name in enumerate(names):
            flags = ["--mode", "peer", *[f for e in endpoints[name] for f in ("--listen", e)], "--no-multicast-scouting"]
            # Over TCP each connects to every other (either link will do). With UDP, only to those
            # started before it: each pair then opens exactly one tcp/ and one udp/ link, the two a
            # transport admits. Connected both ways, a pair could end up with two udp/ links, its
            # declarations on them and lost (seen: an agent never sent a plan).
            for other in names[:n] if links == "udp" else names:
                if other != name:
                    flags += [f for e in endpoints[other] for f in ("--connect", e)]
            links_of[name] = flags + (["--connect", door] if door else [])
    for name in names:
        if name == "plant":
            role = ["plant", "--plant", options.plant] + (["--out", options.out] if options.out else [])
        elif name == "coordinator":
            role = ["coordinator", "--plant", options.plant]  # its allocation places ASV 3 by the plant's lines
        else:
            role = ["agent", "--id", name.split("/")[1], "--plant", options.plant]  # its current estimate is on or off by the plant ([run] current_estimate)
        out[name] = base + role + _common(options) + links_of[name] + secure_flags + link_flags
    return out


#: The plant's exit codes at the end of a run: the goal reached, or not by the time limit.
PLANT_FINISHED = {0: "reached the goal", 3: "did not reach the goal"}
STOP_GRACE = 4.0  # s a participant told to stop (SIGTERM) has before it is killed
POLL = 0.05  # s between two looks at the children


@dataclass
class Outcome:
    """How a launched run ended: the plant's exit code, and why it was stopped early (None: it was not)."""

    plant_code: int
    stopped: str | None = None
    exit_code: int = 0  # the launcher's, when stopped


def launch(
    options: ProcessOptions,
    n_asv: int,
    router: bool = False,
    log_dir: Path | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    secure: str | None = None,
    faults: tuple[ProcessFault, ...] = (),
    links: str = "tcp",
    listen: tuple[str, ...] = (),
    record: RecordTarget | None = None,
    on_death: Callable[[str], None] | None = None,
) -> Outcome:
    """Start everyone, wait for the plant; return how it ended.

    Raises LaunchError, at once, naming a participant that dies before the run's end
    (all of those that exited before the plant ended the run, if they exited 0)
    (its exit code or signal, and the end of its log). On SIGINT, SIGTERM or SIGHUP it
    tells every participant to stop (the plant writes what it recorded) and returns
    with ``stopped`` set. Each participant is told the launcher's pid and stops by
    itself if the launcher dies. ``on_progress`` is called after each step the plant
    reports (in a reader thread). ``secure``: a directory of certificates, for TLS links
    and access control (checked by the caller). ``faults`` are carried out when the plant's
    simulated time reaches them (``cfot.process_faults``). ``links``: "tcp", or "udp" for the
    samples best effort on Zenoh UDP links (``endpoints_of``). ``listen``: endpoints where the
    run can be joined (``cfot.door``); ``record``: an MCAP file to record it into, opened
    before any participant starts. ``on_death`` is told the LaunchError's words the
    moment a death is seen, before the others are stopped (that takes up to STOP_GRACE).
    """
    from cfot.door import Door

    children: list[Child] = []
    env = dict(os.environ, PYTHONUNBUFFERED="1", **{LAUNCHER_ENV: str(os.getpid())})
    clock = _SimulatedTime(on_progress)
    on_progress = clock.update
    with StopRequests() as stop, Door(options.run, listen, router, secure, record) as door:
        argvs = commands(options, n_asv, router, secure, links, door.endpoint, listen)  # the door's port is taken by now
        argvs["plant"] = argvs["plant"] + ["--progress"] + expect_flags(faults)
        if router:  # first: the clients, and a recorder, connect to it
            argvs = {"router": argvs["router"]} | {name: argv for name, argv in argvs.items() if name != "router"}
        try:
            for name, argv in argvs.items():
                children.append(_start(name, argv, env, log_dir))
                if name == "router":
                    door.open(argvs["router"][argvs["router"].index("--listen") + 1])
            plant = next(c for c in children if c.name == "plant")
            word = _PlantWord()
            plant_done = word.done
            reader = threading.Thread(target=_read_progress, args=(plant.process.stdout, on_progress, word), name="cfot-progress", daemon=True)
            reader.start()
            schedule = _Schedule(faults, children, argvs, env, log_dir)
            while stop.reason is None:
                schedule.run(clock.time)
                code = plant.process.poll()
                if code is not None:
                    if code not in PLANT_FINISHED:
                        raise _death(plant, code, log_dir, gone=plant.gone)
                    reader.join(5.0)  # the plant's last lines, its word among them
                    # These had left before the plant ended the run, by no fault of ours (a --kill or a
                    # --freeze is): their exits came before its word, though they may be seen after it.
                    if left := [c for c in children if c.name in word.left and not (c.gone or c.faulted)]:
                        raise _early(left, log_dir, every=True)
                    break
                for child in children:
                    rc = child.process.poll()
                    if child is plant or rc is None or child.gone:
                        continue
                    if rc != 0:
                        raise _death(child, rc, log_dir)
                    if not plant_done.wait(POLL):  # 0, but before the plant ended the run (its word may be in the pipe still)
                        raise _early([c for c in children if c is not plant and not c.gone], log_dir)
                time.sleep(POLL)
            if stop.reason is not None:  # passed on as it came, so that the plant records the same reason
                forwarded = stop.exit_code - 128 if stop.exit_code - 128 in SIGNALS else signal.SIGTERM
                stop_all(children, STOP_GRACE, forwarded)
                reader.join(1.0)
                return Outcome(plant.process.returncode, stop.reason, stop.exit_code)
            reader.join(5.0)
            deadline = time.monotonic() + 15.0
            for child in children:
                if child.name == "router" or child.gone:
                    continue
                try:
                    rc = child.process.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    raise LaunchError(f"{child.name} (pid {child.process.pid}) did not stop within 15 s of the run's end", _tail(log_dir, child)) from None
                if child is not plant and rc != 0:
                    raise _death(child, rc, log_dir, after_end=True)
            return Outcome(code)
        except LaunchError as err:
            if on_death is not None:
                on_death(str(err))
            raise
        finally:
            stop_all(children, STOP_GRACE)


class _SimulatedTime:
    """The run's simulated time as the plant's progress lines tell it (their reader's thread writes it)."""

    def __init__(self, on_progress: Callable[[Progress], None] | None) -> None:
        self.time = 0.0
        self._on_progress = on_progress

    def update(self, progress: Progress) -> None:
        self.time = progress.time
        if self._on_progress is not None:
            self._on_progress(progress)


class _Schedule:
    """The process faults still to carry out, each when the simulated time reaches it."""

    def __init__(self, faults, children: list[Child], argvs: dict[str, list[str]], env: dict, log_dir: Path | None) -> None:
        self._todo = [(f.at, "start", f) for f in faults] + [(f.back_at, "end", f) for f in faults if f.back_at is not None]
        self._todo.sort(key=lambda item: item[0])
        self._children, self._argvs, self._env, self._log_dir = children, argvs, env, log_dir

    def run(self, now: float) -> None:
        while self._todo and self._todo[0][0] <= now:
            _, what, fault = self._todo.pop(0)
            index, child = next((i, c) for i, c in enumerate(self._children) if c.name == fault.name)
            spec = f"--{fault.action} {fault.name}@{fault.at:g}" + (f":{fault.duration:g}" if fault.duration is not None else "")
            child.faulted = spec
            if what == "start" and fault.action == "kill":
                child.gone = spec
                _signal(child, signal.SIGKILL)
                child.process.wait()
            elif what == "start":
                _signal(child, signal.SIGSTOP)
            elif fault.action == "kill":  # the restart: the same command line, its log appended to
                self._children[index] = _start(fault.name, self._argvs[fault.name], self._env, self._log_dir, append=True)
                self._children[index].faulted = spec
            else:
                _signal(child, signal.SIGCONT)
            print(f"cfot run: {spec}: {fault.name} {_DONE[(what, fault.action)]} at t = {now:g} s", file=sys.stderr, flush=True)


_DONE = {("start", "kill"): "killed", ("start", "freeze"): "frozen", ("end", "kill"): "restarted", ("end", "freeze"): "thawed"}


def _start(name: str, argv: list[str], env: dict, log_dir: Path | None, append: bool = False) -> Child:
    stderr = None
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
        stderr = open(log_dir / f"{name.replace('/', '')}.log", "a" if append else "w")
    stdout = subprocess.PIPE if name == "plant" else subprocess.DEVNULL
    process = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=stdout, stderr=stderr, start_new_session=True)
    return Child(name, process)


def _how(code: int) -> str:
    return f"was killed by {_signal_name(-code)}" if code < 0 else f"exited with code {code}"


def _death(child: Child, code: int, log_dir: Path | None, after_end: bool = False, gone: str = "") -> LaunchError:
    """What to say of a participant that ended as it should not have (``gone``: what our own
    fault plan did to it, if anything)."""
    when = "after the run ended" if after_end else "before the run ended"
    return LaunchError(f"{child.name} (pid {child.process.pid}) {_how(code)} {when}" + (f" ({gone})" if gone else ""), _tail(log_dir, child))


EARLY_GRACE = 0.5  # s the others that heard the same word (a forged 'done') have to exit too, to be named with the first


def _early(others: list[Child], log_dir: Path | None, every: bool = False) -> LaunchError:
    """What to say when participants (of ``others``, the plant's fellows) exited before the
    plant ended the run: every one that has, once those still running had a moment to follow.
    ``every``: all of ``others`` left before (the plant says so), a process still closing
    its session then named as having left."""
    deadline = time.monotonic() + EARLY_GRACE
    while any(c.process.poll() is None for c in others) and time.monotonic() < deadline:
        time.sleep(POLL)
    ended = others if every else [c for c in others if c.process.poll() is not None]
    codes = {c.process.returncode for c in ended}
    named = [f"{c.name} (pid {c.process.pid})" + ("" if len(codes) == 1 else f" {_ended(c.process.returncode)}") for c in ended]
    who = named[0] if len(named) == 1 else ", ".join(named[:-1]) + " and " + named[-1]
    how = f" {_ended(codes.pop())}" if len(codes) == 1 else ""
    return LaunchError(f"{who}{how} before the plant ended the run (told by a forged 'done'?)", _tail(log_dir, ended[0]))


def _ended(code: int | None) -> str:
    return "left" if code is None else _how(code)


class _PlantWord:
    """What the plant's progress lines said of the run's end: ``done`` is set when it ends the
    run; ``left``, the participants that had left by then (their names)."""

    def __init__(self) -> None:
        self.done = threading.Event()
        self.left: tuple[str, ...] = ()


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def _read_progress(stream, on_progress: Callable[[Progress], None] | None, word: _PlantWord) -> None:
    """The plant's lines of progress, as they come, until it closes its standard output;
    ``word`` is told when the plant says it ends the run."""
    for line in stream:
        text = line.decode(errors="replace").strip()
        if not text.startswith(PROGRESS_PREFIX.strip()):
            continue
        try:
            fields = json.loads(text[len(PROGRESS_PREFIX.strip()) :])
            if fields.get("done"):
                word.left = tuple(str(name) for name in fields.get("left", ()))
                word.done.set()
            elif on_progress is not None:
                on_progress(Progress(**fields))
        except (ValueError, TypeError, AttributeError):
            continue


def _tail(log_dir: Path | None, child: Child, lines: int = 6) -> str:
    """The last lines of a child's log, for an error message ("" without a log)."""
    if log_dir is None:
        return ""
    path = log_dir / f"{child.name.replace('/', '')}.log"
    try:
        text = path.read_text(errors="replace").strip().splitlines()[-lines:]
    except OSError:
        return ""
    return f"; the end of {path}:\n  " + "\n  ".join(text) if text else ""


def stop_all(children: list[Child], grace: float = 3.0, sig: int = signal.SIGTERM) -> None:
    """Stop every child still running (``sig``, then SIGKILL after ``grace`` s)."""
    for child in children:
        if child.process.poll() is None:
            _signal(child, sig)
    deadline = time.monotonic() + grace
    for child in children:
        try:
            child.process.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _signal(child, signal.SIGKILL)
            child.process.wait()


stop = stop_all  # the name the benchmarks use


def _signal(child: Child, sig: int) -> None:
    try:
        os.killpg(child.process.pid, sig)
    except ProcessLookupError:
        pass


def _router_settings(listen: list[str], creds: Credentials | None) -> dict[str, Any]:
    """The config keys of ``cfot router``, by path: router mode, listening on ``listen``, no
    multicast; with ``creds``, TLS and the access control. Raises ConfigError naming what is refused."""
    from cfot.protocol.secure import check_tls, secure_settings
    from cfot.protocol.session import check_endpoint

    settings: dict[str, Any] = {
        "mode": "router",
        "listen/endpoints": [check_endpoint(e, "--listen") for e in listen],
        "scouting/multicast/enabled": False,
    }
    if creds is not None:
        check_tls(listen, "listen")
        settings |= secure_settings(creds, "router")
    return settings


def router_config(listen: list[str], secure: str | None = None):
    """The zenoh config of ``cfot router``; with ``secure``, the router's files in it are checked."""
    import zenoh

    from cfot.protocol.secure import ROUTER, credentials

    config = zenoh.Config()
    for key, value in _router_settings(listen, credentials(secure, ROUTER) if secure else None).items():
        config.insert_json5(key, json.dumps(value))
    return config


ZENOHD_HEADER = """\
// The zenoh router of cfot, for zenohd -c THIS_FILE: what `cfot router{flags}` runs.
// Written by `cfot router{flags} --write-config FILE`; make it again that way rather than edit it
// (tests/test_compose.py checks that it is what the command writes).
"""


def zenohd_config(listen: list[str], secure: str | None = None) -> str:
    """``cfot router``'s config as a file for zenohd (JSON5: comments, then JSON). With ``secure``,
    the certificates are named where the router will find them (not checked here)."""
    from cfot.protocol.secure import ROUTER, Credentials, credential_files

    creds = Credentials(ROUTER, *credential_files(secure, ROUTER)) if secure else None
    nested: dict[str, Any] = {}
    for key, value in _router_settings(listen, creds).items():
        *path, last = key.split("/")
        node = nested
        for part in path:
            node = node.setdefault(part, {})
        node[last] = value
    flags = "".join(f" --listen {e}" for e in listen) + (f" --secure {secure}" if secure else "")
    return ZENOHD_HEADER.format(flags=flags) + _readable_json(nested) + "\n"


def _readable_json(value: Any, indent: str = "") -> str:
    """JSON, one key a line, lists of plain values and small objects on one line."""
    inner = indent + "  "
    if isinstance(value, dict):
        if all(not isinstance(v, (dict, list)) for v in value.values()) and len(value) <= 3:
            return json.dumps(value)
        items = [f"{inner}{json.dumps(k)}: {_readable_json(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    if isinstance(value, list) and any(isinstance(v, (dict, list)) for v in value):
        return "[\n" + ",\n".join(f"{inner}{_readable_json(v, inner)}" for v in value) + f"\n{indent}]"
    return json.dumps(value)


def router_main(config) -> int:
    """A Zenoh router in this process (``cfot router``), until SIGINT, SIGTERM or SIGHUP (or its launcher is gone).

    Raises SessionError if zenoh will not open it (a port in use)."""
    from cfot.protocol.session import open_session

    with StopRequests() as stop, open_session(config):
        while stop.reason is None:
            time.sleep(0.1)
    return 0
