"""The distributed run with every participant on a host of its own (network namespaces).

The same topology as docker-compose.yml, without containers: the plant, the coordinator
and each agent in its own network namespace with its own address on one bridge,
connected only by Zenoh over TCP. Needs root and iproute2 (CI here runs as root).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import uuid

import numpy as np
import pytest

from cfot.config import config_from_scenario
from cfot.plant.scenario import load_scenario
from cfot.simulation import build, run

pytestmark = pytest.mark.slow

NAMES = ["plant", "coordinator", "agent1", "agent2", "agent3"]
PORT = 7447


def sh(*argv: str) -> None:
    subprocess.run(argv, check=True, capture_output=True)


@pytest.fixture
def hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2's ip")
    tag = uuid.uuid4().hex[:4]
    bridge = f"cfbr{tag}"
    spaces = {name: f"cfot-{tag}-{name}" for name in NAMES}
    addresses = {name: f"10.213.{int(tag, 16) % 200}.{10 + i}" for i, name in enumerate(NAMES)}
    try:
        sh("ip", "link", "add", bridge, "type", "bridge")
        sh("ip", "link", "set", bridge, "up")
        for i, name in enumerate(NAMES):
            ns, host_end = spaces[name], f"cf{tag}v{i}"
            sh("ip", "netns", "add", ns)
            sh("ip", "link", "add", host_end, "type", "veth", "peer", "name", "eth0", "netns", ns)
            sh("ip", "link", "set", host_end, "master", bridge, "up")
            sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"{addresses[name]}/24", "dev", "eth0")
            sh("ip", "netns", "exec", ns, "ip", "link", "set", "eth0", "up")
            sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield spaces, addresses
    finally:
        for ns in spaces.values():
            subprocess.run(["ip", "netns", "pids", ns], capture_output=True)
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        subprocess.run(["ip", "link", "del", bridge], capture_output=True)


def test_each_participant_on_its_own_host_gives_the_same_trajectories(hosts, tmp_path):
    """Plant, coordinator and agents in five namespaces, Zenoh over TCP between their addresses:
    the run completes with cfot simulate's trajectories (within 1e-6 m)."""
    spaces, addresses = hosts
    common = ["--run", "netns", "--scenario", "rotterdam", "--config", "constant", "--clock", "lockstep", "--mode", "peer", "--no-multicast-scouting"]
    children = {}
    try:
        for name in NAMES:
            role = {"plant": ["plant", "--out", str(tmp_path)], "coordinator": ["coordinator"]}.get(name, ["agent", "--id", name[-1]])
            links = ["--listen", f"tcp/{addresses[name]}:{PORT}"]
            for other in NAMES:
                if other != name:
                    links += ["--connect", f"tcp/{addresses[other]}:{PORT}"]
            argv = ["ip", "netns", "exec", spaces[name], sys.executable, "-m", "cfot.cli", *role, *common, *links]
            children[name] = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stderr=open(tmp_path / f"{name}.log", "w"))
        assert children["plant"].wait(timeout=600) == 0, (tmp_path / "plant.log").read_text()[-2000:]
        for name, child in children.items():
            assert child.wait(timeout=30) == 0, f"{name}: " + (tmp_path / f"{name}.log").read_text()[-2000:]
    finally:
        for child in children.values():
            if child.poll() is None:
                child.kill()
                child.wait()
    d = np.load(tmp_path / "results.npz")
    r = run(build(config_from_scenario(load_scenario("rotterdam"))))
    assert d["object_state"].shape == r["object_state"].shape
    assert np.abs(d["object_state"][:, :2] - r["object_state"][:, :2]).max() <= 1e-6
    assert np.abs(d["asv_state"][:, :, :2] - r["asv_state"][:, :, :2]).max() <= 1e-6
