"""The distributed run with every participant on a host of its own (network namespaces).

The same topology as docker-compose.yml, without containers: the plant, the coordinator
and each agent in its own network namespace with its own address on one bridge (a veth
pair from each namespace's eth0 to the bridge in the root namespace), connected only by
Zenoh. Over TCP the trajectories are cfot simulate's; over Zenoh UDP links (``cfot run
--links udp``'s command lines, moved onto the hosts), with nftables dropping 5 % of the
packets every host receives and the plant's host cut off entirely for 5 s, the run
completes with every clearance held and the logs name the host that went silent and
when it came back. Needs root, iproute2 and (for the second) nftables' nft; CI here runs
as root and .ci/run installs nftables.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from cfot.config import ProcessOptions
from cfot.launch import commands
from cfot.plant.scenario import load_scenario
from cfot.record import PROGRESS_PREFIX
from cfot.summary import summarise

pytestmark = pytest.mark.slow

NAMES = ["plant", "coordinator", "agent1", "agent2", "agent3"]
PORT = 7447
LOSS_PERCENT = 5  # of the packets each host receives, dropped by nftables
CUT_AT = 100.0  # simulated s at which the plant's host is cut off
CHANNEL = str(Path(__file__).parent / "scenarios" / "channel.toml")  # the UDP run's scenario: 180 steps, a disc beside the route
CUT_S = 5.0  # s of wall time it stays cut off


def sh(*argv: str) -> None:
    subprocess.run(argv, check=True, capture_output=True)


def nft(namespace: str, script: str) -> str:
    """Run an nft script in ``namespace``; its output."""
    done = subprocess.run(["ip", "netns", "exec", namespace, "nft", "-f", "-"], input=script, text=True, capture_output=True)
    assert done.returncode == 0, f"nft in {namespace}: {done.stderr}"
    return done.stdout


def nft_list(namespace: str) -> str:
    return subprocess.run(["ip", "netns", "exec", namespace, "nft", "list", "ruleset"], text=True, capture_output=True, check=True).stdout


#: Every packet a host receives on eth0 is dropped with probability LOSS_PERCENT %, and
#: the UDP and TCP packets are counted (a packet between two hosts meets one such draw).
LOSSY = f"""
table inet cfotloss {{
  chain input {{
    type filter hook input priority 0; policy accept;
    iifname "eth0" meta l4proto udp counter
    iifname "eth0" meta l4proto tcp counter
    iifname "eth0" numgen random mod 100 < {LOSS_PERCENT} counter drop
  }}
}}
"""
#: The host cut off: nothing it is sent arrives, and what it sends is dropped where it
#: arrives (as a radio out of range: a drop on its own output would fail its sends, which
#: a real outage does not). Healed by deleting the tables.
CUT_SELF = """
table inet cfotcut {
  chain input { type filter hook input priority -10; policy accept; iifname "eth0" counter drop; }
}
"""
CUT_FROM = """
table inet cfotcut {{
  chain input {{ type filter hook input priority -10; policy accept; ip saddr {address} counter drop; }}
}}
"""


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


def test_each_participant_on_its_own_host_gives_the_same_trajectories(hosts, tmp_path, rotterdam_in_process):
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
    r = rotterdam_in_process
    assert d["object_state"].shape == r["object_state"].shape
    assert np.abs(d["object_state"][:, :2] - r["object_state"][:, :2]).max() <= 1e-6
    assert np.abs(d["asv_state"][:, :, :2] - r["asv_state"][:, :, :2]).max() <= 1e-6


def _counters(ruleset: str) -> list[int]:
    return [int(n) for n in re.findall(r"counter packets (\d+)", ruleset)]


def _on_hosts(argvs: dict[str, list[str]], addresses: dict[str, str]) -> dict[str, list[str]]:
    """The launcher's command lines with each participant's loopback port moved to its host's address."""
    ports = {}
    for name, argv in argvs.items():
        listen = next(argv[i + 1] for i, flag in enumerate(argv) if flag == "--listen")
        ports[re.search(r":(\d+)", listen).group(1)] = addresses[name.replace("/", "")]
    moved = {}
    for name, argv in argvs.items():
        moved[name] = [re.sub(r"127\.0\.0\.1:(\d+)", lambda m: f"{ports[m.group(1)]}:{PORT}", a) for a in argv]
    return moved


def test_over_udp_links_with_real_loss_and_a_host_cut_off_for_5_s_the_run_completes_and_the_logs_say_who_went_silent(hosts, tmp_path):
    """cfot run --links udp's participants on five hosts: the samples on Zenoh UDP links, best
    effort, with 5 % of every host's incoming packets dropped by nftables (lost for good: the
    predictions stood in for are real losses, none injected), and the plant's host cut off
    entirely for 5 s at t = 100 s, then healed. The channel (tests/scenarios/channel.toml, 180
    steps) completes at the goal with every
    clearance held; every other participant logs the plant silent and then heard again (with
    the simulated and wall times), the plant logs each of them, and the link records carry
    the silences and the refusals by reason and key. The loss starts once everyone has joined:
    joining over it failed once in CI (agent/3's liveliness token never reached the plant in
    60 s, though the plant's reached agent/3), which is not what this test measures."""
    if shutil.which("nft") is None:
        pytest.skip("nftables' nft is not installed (apt-get install -y nftables; .ci/run does it as root)")
    spaces, addresses = hosts
    out, logs = tmp_path / "out", tmp_path / "logs"
    options = ProcessOptions(run="netudp", scenario=CHANNEL, deadline=0.05, out=str(out), link_log=str(logs))
    argvs = _on_hosts(commands(options, 3, links="udp"), addresses)
    argvs["plant"] = argvs["plant"] + ["--progress"]
    assert all("--best-effort" in argv for argv in argvs.values())
    logs.mkdir()
    children = {}
    cut = {}

    def cut_off_the_plant_at_t(stdout) -> None:
        for line in stdout:
            if not line.startswith(PROGRESS_PREFIX):
                continue
            if json.loads(line[len(PROGRESS_PREFIX):]).get("time", 0.0) >= CUT_AT and not cut:
                for host, ns in spaces.items():
                    nft(ns, CUT_SELF if host == "plant" else CUT_FROM.format(address=addresses["plant"]))
                cut["from"] = time.time()
                time.sleep(CUT_S)
                cut["healing"] = time.time()  # host by host: a host healed first may hear the plant before the last is
                for ns in spaces.values():
                    subprocess.run(["ip", "netns", "exec", ns, "nft", "delete", "table", "inet", "cfotcut"], check=True)
                cut["to"] = time.time()

    try:
        for name, argv in argvs.items():
            host = name.replace("/", "")
            children[name] = subprocess.Popen(
                ["ip", "netns", "exec", spaces[host], *argv], stdin=subprocess.DEVNULL, text=True,
                stdout=subprocess.PIPE if name == "plant" else subprocess.DEVNULL, stderr=open(logs / f"{host}.log", "w"),
            )  # fmt: skip
        joined = time.monotonic() + 90
        while "everyone joined" not in (logs / "plant.log").read_text() and children["plant"].poll() is None and time.monotonic() < joined:
            time.sleep(0.05)
        for ns in spaces.values():
            nft(ns, LOSSY)
        watcher = threading.Thread(target=cut_off_the_plant_at_t, args=(children["plant"].stdout,), daemon=True)
        watcher.start()
        plant_code = children["plant"].wait(timeout=300)
        assert plant_code == 0, (logs / "plant.log").read_text()[-3000:]
        for name, child in children.items():
            assert child.wait(timeout=30) == 0, f"{name}: " + (logs / f"{name.replace('/', '')}.log").read_text()[-2000:]
        watcher.join(10)
    finally:
        for child in children.values():
            if child.poll() is None:
                child.kill()
                child.wait()
    assert "from" in cut and "to" in cut, "the run ended before the plant's host was cut off"
    rulesets = {name: nft_list(ns) for name, ns in spaces.items()}

    # The loss was real: every host dropped packets, the samples travelled on UDP, nothing was injected.
    results = np.load(out / "results.npz")
    for name, ruleset in rulesets.items():
        udp, tcp, dropped = _counters(ruleset)
        print(f"{name}: {udp} UDP and {tcp} TCP packets in, {dropped} dropped")  # the figures (pytest -s)
        assert udp > tcp and dropped > 0.02 * (udp + tcp), f"{name}: {udp} UDP, {tcp} TCP packets in, {dropped} dropped"
    print(f"{results['admm_iterations'].shape[0]} steps, {results['reused_predictions'].sum():.0f} predictions reused; cut off from {cut['from']:.1f} to {cut['to']:.1f}")
    assert results["complete"] and float(results["reused_predictions"].sum()) > 0
    records = {p.name: json.loads(p.read_text()) for p in logs.glob("*.link.json")}
    assert set(records) == {f"{h}.link.json" for h in NAMES}
    assert all(sum(r["injected"].values()) == 0 for r in records.values())
    steps = results["admm_iterations"].shape[0]
    for i in (1, 2, 3):  # every agent heard the plant's states and the coordinator's plans: no link was dead
        assert records[f"agent{i}.link.json"]["inbox"][f"cfot/{options.run}/*/*"]["accepted"] > 1.5 * steps, f"agent/{i}"

    # Every clearance held, at the goal.
    summary = summarise(dict(results), load_scenario(CHANNEL).waypoints_array())
    assert summary["reached_goal"], summary["final_distance_to_goal_m"]
    safety = summary["safety_distance_m"]
    for key, value in summary["clearance_m"].items():
        assert value is None or value >= safety[key.split("_")[0]], (key, value)

    # The logs name the plant silent from its cut, and heard again after the heal, with both times. Under
    # the 5 % loss the last state heard before the cut may be a few steps before it (CI: t = 97 s, the cut
    # at t = 100 s, 0.3 s of wall time before it): the silence then runs from there through the cut.
    early = 5.0  # simulated s
    for host in ("coordinator", "agent1", "agent2", "agent3"):
        text = (logs / f"{host}.log").read_text()
        silences = re.findall(r": plant silent: nothing heard from it for [\d.]+ s, since t = ([\d.]+) s \(wall [\d:.]+ UTC\)", text)
        backs = re.findall(r": plant heard again at t = ([\d.]+) s \(wall [\d:.]+ UTC\), silent ([\d.]+) s since t = ([\d.]+) s", text)
        assert any(CUT_AT - early <= float(t) <= CUT_AT + 1 for t in silences), f"{host}'s log does not say the plant went silent at its cut: {silences}"
        assert any(CUT_AT - early <= float(since) <= CUT_AT + 1 and CUT_S - 1.0 <= float(quiet) <= cut["to"] - cut["from"] + 3.0 for _, quiet, since in backs), backs
        (silence,) = [s for s in records[f"{host}.link.json"]["silences"] if s["peer"] == "plant" and abs(s["from_wall"] - cut["from"]) < 2.0]
        assert cut["healing"] <= silence["to_wall"] <= cut["to"] + 3.0
    plant_log = (logs / "plant.log").read_text()
    for peer in ("coordinator", "agent/1", "agent/2", "agent/3"):
        assert f"plant: {peer} silent: nothing heard" in plant_log and f"plant: {peer} heard again at" in plant_log
    assert re.search(r"link at step 50 \(t = 50 s\): faults injected: drop 0", plant_log)
    for record in records.values():  # the refusals by reason and key, each subscription's
        assert all(set(inbox) >= {"accepted", "by_reason", "by_key"} for inbox in record["inbox"].values())
