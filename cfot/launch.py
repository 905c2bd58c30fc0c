"""``cfot run``: the plant, the coordinator and the N agents as separate OS processes.

Peer to peer over loopback: each process listens on a port of its own and connects
to every other's (no router, no multicast scouting); with ``router=True`` a Zenoh
router process is started too and the others join it as clients. The launcher
watches its children: when the plant finishes it collects results.npz; when any
other process dies first, or on Ctrl-C, it stops every process it started.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from cfot.config import ProcessOptions


class LaunchError(RuntimeError):
    """A participant died, or would not start; the message names it."""


def free_ports(count: int) -> list[int]:
    sockets, ports = [], []
    for _ in range(count):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        sockets.append(s)
        ports.append(s.getsockname()[1])
    for s in sockets:
        s.close()
    return ports


@dataclass
class Child:
    name: str
    process: subprocess.Popen


def _common(options: ProcessOptions) -> list[str]:
    return [
        "--run", options.run,
        "--scenario", options.scenario,
        "--config", options.configuration,
        "--clock", options.clock,
        "--time-scale", repr(options.time_scale),
        "--deadline", repr(options.deadline),
        "--startup", repr(options.startup),
    ]  # fmt: skip


def commands(options: ProcessOptions, n_asv: int, router: bool = False) -> dict[str, list[str]]:
    """The command line of every participant (and of the router), by name."""
    names = ["coordinator"] + [f"agent/{i}" for i in range(1, n_asv + 1)] + ["plant"]
    ports = free_ports(len(names) + 1)
    base = [sys.executable, "-m", "cfot.cli"]
    out: dict[str, list[str]] = {}
    if router:
        router_endpoint = f"tcp/127.0.0.1:{ports[-1]}"
        out["router"] = base + ["router", "--listen", router_endpoint]
        links = {name: ["--mode", "client", "--connect", router_endpoint, "--no-multicast-scouting"] for name in names}
    else:
        endpoints = {name: f"tcp/127.0.0.1:{port}" for name, port in zip(names, ports)}
        links = {}
        for name in names:
            flags = ["--mode", "peer", "--listen", endpoints[name], "--no-multicast-scouting"]
            for other in names:
                if other != name:
                    flags += ["--connect", endpoints[other]]
            links[name] = flags
    for name in names:
        if name == "plant":
            role = ["plant", "--plant", options.plant] + (["--out", options.out] if options.out else [])
        elif name == "coordinator":
            role = ["coordinator"]
        else:
            role = ["agent", "--id", name.split("/")[1]]
        out[name] = base + role + _common(options) + links[name]
    return out


def launch(options: ProcessOptions, n_asv: int, router: bool = False, log_dir: Path | None = None) -> int:
    """Start everyone, wait for the plant; return its exit code. Raises LaunchError naming a dead participant."""
    children: list[Child] = []
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    try:
        for name, argv in commands(options, n_asv, router).items():
            stderr = None
            if log_dir is not None:
                log_dir.mkdir(parents=True, exist_ok=True)
                stderr = open(log_dir / f"{name.replace('/', '')}.log", "w")
            children.append(Child(name, subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stderr=stderr, start_new_session=True)))
        plant = next(c for c in children if c.name == "plant")
        while True:
            code = plant.process.poll()
            if code is not None:
                break
            for child in children:
                if child is plant or child.name == "router":
                    continue
                rc = child.process.poll()
                if rc is not None and rc != 0:  # 0 only after the plant's last word
                    raise LaunchError(f"{child.name} (pid {child.process.pid}) exited with code {rc} before the run ended{_tail(log_dir, child)}")
            time.sleep(0.05)
        deadline = time.monotonic() + 15.0
        for child in children:
            if child.name == "router":
                continue
            try:
                rc = child.process.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                raise LaunchError(f"{child.name} (pid {child.process.pid}) did not stop after the run ended") from None
            if child is not plant and rc != 0:
                raise LaunchError(f"{child.name} exited with code {rc}")
        return code
    finally:
        stop(children)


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


def stop(children: list[Child], grace: float = 3.0) -> None:
    """Terminate every child still running (SIGTERM, then SIGKILL after ``grace`` s)."""
    for child in children:
        if child.process.poll() is None:
            _signal(child, signal.SIGTERM)
    deadline = time.monotonic() + grace
    for child in children:
        try:
            child.process.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _signal(child, signal.SIGKILL)
            child.process.wait()


def _signal(child: Child, sig: int) -> None:
    try:
        os.killpg(child.process.pid, sig)
    except ProcessLookupError:
        pass


def router_main(listen: list[str]) -> int:
    """A Zenoh router in this process (``cfot router``), until SIGTERM."""
    import json

    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("scouting/multicast/enabled", "false")
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    with zenoh.open(config):
        while not stopping:
            time.sleep(0.1)
    return 0
