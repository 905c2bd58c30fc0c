"""A live ``cfot run`` for a test to attack: its processes, their endpoints, a monitor of
every sample, and messages forged from the newest real ones.

Shared by tests/test_secure.py (secure runs) and tests/test_forged.py (plain runs); the short
leg is also tests/test_distributed.py's and tests/test_launch.py's.
"""

from __future__ import annotations

import dataclasses
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from cfot.protocol.codec import decode, encode
from cfot.protocol.messages import with_header

CLI = [sys.executable, "-m", "cfot.cli"]
WAIT_S = 5.0  # s, bound on the waits for a link or a sample
LISTEN_S = 60.0  # s, bound on the wait for every process of a run to listen

SHORT_LEG = """# A short leg past an anchored vessel just beside the route: 49 steps, for a claim that needs no Rotterdam.
name = "short_leg"
dt = 1.0
speed = 0.5
waypoints = [[0.0, 0.0], [12.0, 0.0]]
[[static_obstacles]]
position = [6.0, 4.5]
radius = 1.0
"""


def short_leg(directory: Path) -> Path:
    """SHORT_LEG written to ``directory``: its scenario file."""
    path = directory / "short_leg.toml"
    path.write_text(SHORT_LEG)
    return path


def cfot_run(out: Path, run: str, *extra: str) -> subprocess.Popen:
    """``cfot run`` of Rotterdam (lockstep, loopback) into ``out`` under the run id ``run``."""
    return subprocess.Popen(
        [*CLI, "run", "--quiet", "--no-figures", "--out", str(out), "--run", run, *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )


def finished(proc: subprocess.Popen, out: Path, timeout: float = 300.0) -> dict[str, np.ndarray]:
    """The results of a run that must end well within ``timeout`` s, the goal reached."""
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"the run did not end within {timeout:g} s")
    assert proc.returncode == 0, f"cfot run exited with {proc.returncode}: {stdout[-1000:]}{stderr[-3000:]}"
    assert "reached the goal" in stdout, stdout
    return dict(np.load(out / "results.npz"))


def deviation(a: Mapping, b: Mapping) -> float:
    """m: the largest difference between two runs' positions (object and ASVs, north and east)."""
    assert a["object_state"].shape == b["object_state"].shape and a["asv_state"].shape == b["asv_state"].shape
    return max(float(np.max(np.abs(a[key][..., :2] - b[key][..., :2]))) for key in ("object_state", "asv_state"))


def children(pid: int) -> dict[str, list[str]]:
    """The command lines of the processes ``pid`` started, by participant name."""
    found = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            ppid = int((proc / "stat").read_text().rsplit(")", 1)[1].split()[1])
            argv = [a.decode() for a in (proc / "cmdline").read_bytes().split(b"\0") if a]
        except (OSError, IndexError, ValueError):
            continue
        if ppid != pid or argv[1:3] != ["-m", "cfot.cli"]:
            continue
        role = argv[3]
        found[f"agent/{argv[argv.index('--id') + 1]}" if role == "agent" else role] = argv
    return found


def listening(endpoint: str) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=0.2):
            return True
    except OSError:
        return False


def endpoints(proc: subprocess.Popen, expected: set[str]) -> dict[str, str]:
    """Each listening process's endpoint (every participant's, or the router's only), once it listens."""
    deadline = time.monotonic() + LISTEN_S
    while time.monotonic() < deadline:
        found = children(proc.pid)
        if set(found) == expected:
            listen = {name: argv[argv.index("--listen") + 1] for name, argv in found.items() if "--listen" in argv}
            if all(listening(e) for e in listen.values()):
                return listen
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    pytest.fail(f"the run's processes did not all listen within {LISTEN_S:g} s (found {sorted(children(proc.pid))})")


class Monitor:
    """An observer of every sample of the run (and, given ``probe_run``, of the liveliness
    tokens declared under it)."""

    def __init__(self, session: zenoh.Session, run: str, probe_run: str | None = None) -> None:
        self.samples: list[tuple[str, bytes]] = []
        self.latest: dict[str, bytes] = {}
        self.tokens: set[str] = set()
        self._lock = threading.Lock()
        self._subscriber = session.declare_subscriber(f"cfot/{run}/**", self._sample)
        if probe_run is not None:
            self._alive = session.liveliness().declare_subscriber(f"cfot/{probe_run}/alive/**", self._token, history=True)

    def _sample(self, sample: zenoh.Sample) -> None:
        key, data = str(sample.key_expr), sample.payload.to_bytes()
        with self._lock:
            self.samples.append((key, data))
            self.latest[key] = data

    def _token(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self.tokens.add(str(sample.key_expr).rsplit("alive/", 1)[1])

    def last(self, key: str) -> bytes | None:
        with self._lock:
            return self.latest.get(key)

    def received(self) -> list[tuple[str, bytes]]:
        with self._lock:
            return list(self.samples)

    def count(self, key: str) -> int:
        with self._lock:
            return sum(1 for k, _ in self.samples if k == key)

    def wait_for(self, key: str, count: int = 1, timeout: float = WAIT_S) -> None:
        """Until ``count`` samples have come on ``key`` (AssertionError after ``timeout`` s)."""
        deadline = time.monotonic() + timeout
        while self.count(key) < count:
            assert time.monotonic() < deadline, f"the monitor saw {self.count(key)} of {count} samples on {key} within {timeout:g} s"
            time.sleep(0.005)


def forge(data: bytes, key: str, changes: Mapping[str, Any], **header: Any) -> bytes:
    """The real message ``data`` on ``key`` with its payload's fields changed (a value, or a
    function of the real payload) and, by default, the next sequence number (so that an
    inbox would take it over the real one); ``header`` sets other header fields (or seq)."""
    real = decode(data, key)
    fields = {name: change(real.payload) if callable(change) else change for name, change in changes.items()}
    payload = dataclasses.replace(real.payload, **fields)
    return encode(with_header(dataclasses.replace(real, payload=payload), **({"seq": real.header.seq + 1} | header)), key)

