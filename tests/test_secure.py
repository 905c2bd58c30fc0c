"""Secure mode: only the fleet's certificates connect, and each speaks only for itself.

The certificates are made by ``cfot certs``; the runs are real ``cfot run --secure``
runs on loopback, peer to peer and around a router, attacked while they run by sessions
that hold no certificate, one from another authority, agent/1's, a monitor's and (where
no router is used) the router's. A legitimate monitor (monitor/1's certificate, linked to every attacker) records every
sample it is given: the forged ones must never be among them, and the run must be the
plain run's to 1e-6 m.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import signal
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import NameOID

from cfot import cli
from cfot.certs import CA_DAYS, CERTIFICATE_DAYS
from cfot.protocol.codec import decode, encode
from cfot.protocol.messages import Heartbeat, Message, Role
from cfot.protocol.secure import ROUTER, access_control, apply_secure, credentials
from cfot.protocol.session import ConnectionSettings, zenoh_config
from live_run import WAIT_S, Monitor, cfot_run, deviation, endpoints, finished, forge, short_leg

AGENTS = 3
FORGE_PERIOD = 0.01  # s between two rounds of forged messages
PROBE_RUN = "probe"  # a run id no participant uses: liveliness tokens declared there are the attackers' only
MAX_DEVIATION = 1e-6  # m between a secure and the plain run's positions
MIN_STEPS_UNDER_ATTACK = 150  # of Rotterdam's 320: the attackers link while the run has begun


def _certs(directory: Path, *extra: str) -> Path:
    assert cli.main(["certs", str(directory), "--agents", str(AGENTS), *extra]) == 0
    return directory


@pytest.fixture(scope="module")
def fleet(tmp_path_factory) -> Path:
    return _certs(tmp_path_factory.mktemp("fleet") / "certs", "--monitors", "2")


@pytest.fixture(scope="module")
def stranger(tmp_path_factory) -> Path:
    """Certificates of the same names from another authority."""
    return _certs(tmp_path_factory.mktemp("stranger") / "certs")


# ---------------------------------------------------------------------------------------
# cfot certs
# ---------------------------------------------------------------------------------------

def _load(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_cfot_certs_signs_a_certificate_per_participant_named_for_it_with_a_key_only_its_owner_reads(fleet):
    names = ["plant", "coordinator", "agent/1", "agent/2", "agent/3", "monitor/1", "monitor/2", "router"]
    authority = _load(fleet / "ca.pem")
    assert authority.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert (authority.not_valid_after_utc - authority.not_valid_before_utc).days >= CA_DAYS
    files = {p.name for p in fleet.iterdir()}
    assert files == {"ca.pem", "ca.key"} | {f"{n.replace('/', '')}.{ext}" for n in names for ext in ("pem", "key")}
    for name in names:
        stem = fleet / name.replace("/", "")
        certificate = _load(stem.with_suffix(".pem"))
        certificate.verify_directly_issued_by(authority)  # raises if not
        assert certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        assert not certificate.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        lifetime = certificate.not_valid_after_utc - certificate.not_valid_before_utc
        assert datetime.timedelta(days=CERTIFICATE_DAYS) <= lifetime <= datetime.timedelta(days=CERTIFICATE_DAYS, hours=1)
        key = serialization.load_pem_private_key(stem.with_suffix(".key").read_bytes(), password=None)
        assert key.public_key().public_numbers() == certificate.public_key().public_numbers()
        assert stem.with_suffix(".key").stat().st_mode & 0o777 == 0o600
        hosts = certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "localhost" in hosts.get_values_for_type(x509.DNSName), name  # verify_name_on_connect on loopback
    assert (fleet / "ca.key").stat().st_mode & 0o777 == 0o600


def test_cfot_certs_takes_the_agents_from_the_scenario_and_issues_into_a_new_directory_only(tmp_path, capsys):
    assert cli.main(["certs", str(tmp_path / "a")]) == 0  # Rotterdam's formation: three ASVs
    assert sorted(p.name for p in (tmp_path / "a").glob("agent*.pem")) == ["agent1.pem", "agent2.pem", "agent3.pem"]
    before = sorted((tmp_path / "a").iterdir())
    capsys.readouterr()
    assert cli.main(["certs", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cfot: certs: ") and "already holds ca.pem" in err and len(err.strip().splitlines()) == 1
    assert sorted((tmp_path / "a").iterdir()) == before


# ---------------------------------------------------------------------------------------
# The config every secure node gets
# ---------------------------------------------------------------------------------------

def test_the_secure_config_is_tls_only_mutual_and_under_access_control_and_zenoh_takes_it(fleet):
    config = zenoh_config(ConnectionSettings(mode="peer", listen=("tls/127.0.0.1:7447",), secure=str(fleet)), "agent/2")

    def get(key: str):
        return json.loads(config.get_json(key))

    assert get("transport/link/protocols") == ["tls"]
    tls = get("transport/link/tls")
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    assert tls["listen_certificate"] == tls["connect_certificate"] == str((fleet / "agent2.pem").resolve())
    assert tls["root_ca_certificate"] == str((fleet / "ca.pem").resolve())
    acl = get("access_control")
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(rule["permission"] == "allow" for rule in acl["rules"])  # everything else is denied
    assert ROUTER not in [s["id"] for s in acl["subjects"]], "a peer trusts no router"
    assert ROUTER in [s["id"] for s in access_control(trust_router=True)["subjects"]]


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "udp/127.0.0.1:7447"])
def test_secure_mode_opens_no_plain_link(fleet, endpoint):
    from cfot.protocol.errors import ConfigError

    with pytest.raises(ConfigError, match="is not tls/"):
        zenoh_config(ConnectionSettings(connect=(endpoint,), secure=str(fleet)), "plant")


# ---------------------------------------------------------------------------------------
# Bad input: one line, exit 2, before any session opens
# ---------------------------------------------------------------------------------------

def _partial(fleet: Path, tmp_path: Path, drop: list[str]) -> Path:
    """A copy of the fleet's directory without the files named."""
    directory = tmp_path / "partial"
    directory.mkdir()
    for path in fleet.iterdir():
        if path.name not in drop:
            (directory / path.name).write_bytes(path.read_bytes())
            os.chmod(directory / path.name, path.stat().st_mode & 0o777)
    return directory


BAD = [
    ("no such directory", ["run"], None, "nowhere", "no such directory"),
    ("run without agent/2's key", ["run"], ["agent2.key"], None, "agent2.key (agent/2's key) is missing"),
    ("run without the authority", ["run"], ["ca.pem"], None, "ca.pem (the authority's certificate) is missing"),
    ("run --router without the router's", ["run", "--router"], ["router.pem"], None, "router.pem (router's certificate) is missing"),
    ("plant without its certificate", ["plant"], ["plant.pem"], None, "plant.pem (plant's certificate) is missing"),
    ("coordinator without its key", ["coordinator"], ["coordinator.key"], None, "coordinator.key (coordinator's key) is missing"),
    ("agent without its certificate", ["agent", "--id", "3"], ["agent3.pem"], None, "agent3.pem (agent/3's certificate) is missing"),
    ("router without its key", ["router"], ["router.key"], None, "router.key (router's key) is missing"),
    ("another agent's certificate", ["agent", "--id", "2"], [], "agent1.pem>agent2.pem", "agent2.pem is the certificate of 'agent/1', not of 'agent/2'"),
    ("another authority's certificate", ["plant"], [], "stranger:plant.pem", "plant.pem is not signed by the authority of ca.pem"),
    ("a tcp endpoint", ["plant", "--listen", "tcp/127.0.0.1:7447"], [], None, "listen endpoint 'tcp/127.0.0.1:7447' is not tls/"),
]


@pytest.mark.parametrize("argv,drop,change,named", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_a_secure_directory_that_cannot_be_used_is_refused_in_one_line_before_anything_starts(
    fleet, stranger, tmp_path, argv, drop, change, named, nothing_starts, capsys
):
    directory = tmp_path / "nowhere" if change == "nowhere" else _partial(fleet, tmp_path, drop or [])
    if change and ">" in change:
        source, target = change.split(">")
        (directory / target).write_bytes((fleet / source).read_bytes())
    elif change and change.startswith("stranger:"):
        name = change.split(":")[1]
        (directory / name).write_bytes((stranger / name).read_bytes())
    out = tmp_path / "out"
    extra = ["--out", str(out)] if argv[0] == "run" else []
    code = cli.main([*argv, *extra, "--secure", str(directory)])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("cfot: ") and len(err.strip().splitlines()) == 1, err
    assert named in err, err
    assert not out.exists(), "the run's directory was made for a refused --secure"


# ---------------------------------------------------------------------------------------
# Live runs
# ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def plain_run(rotterdam_in_process) -> dict[str, np.ndarray]:
    """The run unattacked: cfot simulate's Rotterdam, which a plain lockstep cfot run repeats (tests/test_launch.py)."""
    return rotterdam_in_process


def test_plain_mode_needs_no_certificate(tmp_path):
    """Plain mode, as for a first run on one machine: no certificates anywhere (the short leg)."""
    out = tmp_path / "run"
    results = finished(cfot_run(out, "plain", "--scenario", str(short_leg(tmp_path))), out)
    assert bool(results["complete"]) and bool(results["reached_goal"])


def _session(directory: Path, name: str | None, connect: Sequence[str], listen: Sequence[str] = (), mode: str = "peer") -> zenoh.Config:
    """A config holding ``name``'s certificate from ``directory``; with no name, only the
    authority's certificate of ``directory`` (it can check a listener, not prove itself)."""
    settings = ConnectionSettings(mode=mode, listen=tuple(listen), connect=tuple(connect), multicast_scouting=False)
    config = zenoh_config(settings)
    if name is None:
        config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(directory / "ca.pem")))
        return config
    return apply_secure(config, credentials(directory, name))


def _free_tls_endpoint() -> str:
    from cfot.launch import free_ports  # below the ephemeral range (see LISTEN_PORTS)

    return f"tls/127.0.0.1:{free_ports(1)[0]}"


def _forgeries(monitor: Monitor, run: str) -> dict[str, bytes]:
    """What the issue's attacker sent, made from the newest real message on each victim's key,
    with the next sequence number (so that an inbox would take it over the real one)."""

    keys = {
        f"cfot/{run}/agent/2/command": {"tau": lambda p: p.tau + np.array([40.0, 0.0, 0.0])},
        f"cfot/{run}/agent/2/prediction": {"states": lambda p: p.states + 1.0},
        f"cfot/{run}/coordinator/plan": {"stop": True},
        f"cfot/{run}/coordinator/command": {"tau": lambda p: 2.0 * p.tau},
        f"cfot/{run}/plant/state": {"done": True},
    }
    out = {}
    for key, changes in keys.items():
        data = monitor.last(key)
        if data is not None:
            out[key] = forge(data, key, changes)
    return out


def _refused(config: zenoh.Config) -> bool:
    """True if a client with ``config`` cannot open a session (the TLS handshake fails)."""
    try:
        with zenoh.open(config):
            return False
    except zenoh.ZError:
        return True


def _open_all(configs: dict[str, zenoh.Config], stack: contextlib.ExitStack) -> dict[str, zenoh.Session]:
    """The sessions opened at once (a peer's opening waits for its links), each closed by ``stack``."""
    with ThreadPoolExecutor(len(configs)) as pool:
        futures = {name: pool.submit(zenoh.open, config) for name, config in configs.items()}
    sessions = {name: stack.enter_context(f.result()) for name, f in futures.items() if f.exception() is None}
    for name, f in futures.items():
        if f.exception() is not None:
            raise AssertionError(f"{name}'s session did not open: {f.exception()}")
    return sessions


def _refusals(every: list[str], fleet: Path, stranger: Path) -> list[str]:
    """The endpoints that took a link without a certificate, or with another authority's."""
    taken = []
    for endpoint in every:
        if not _refused(_session(fleet, None, [endpoint], mode="client")):
            taken.append(f"{endpoint} without a certificate")
        if not _refused(_session(stranger, "agent/1", [endpoint], mode="client")):
            taken.append(f"{endpoint} with another authority's agent/1")
    return taken


@pytest.mark.slow
@pytest.mark.parametrize("router", [False, True], ids=["peer-to-peer", "router"])
def test_a_secure_run_under_attack_is_the_plain_run(fleet, stranger, plain_run, tmp_path, router):
    """While the run goes on, valid messages forged from the newest real ones (agent/2's command
    and prediction, the coordinator's plan with stop and its command, the plant's state with done,
    each with the next seq) are sent every 10 ms by agent/1's certificate, a monitor's, another
    authority's and (peer to peer) the router's; each also declares others' liveliness tokens.
    None arrives, and the run is the plain run."""
    run = "secure-router" if router else "secure-peers"
    out = tmp_path / "run"
    proc = cfot_run(out, run, "--secure", str(fleet), *(["--router"] if router else []))
    try:
        names = {"plant", "coordinator", *(f"agent/{i}" for i in range(1, AGENTS + 1))} | ({"router"} if router else set())
        listen = endpoints(proc, names)
        every = [listen["router"]] if router else sorted(listen.values())
        mode = "client" if router else "peer"
        monitor_listen = [] if router else [_free_tls_endpoint()]
        attack_at = every + monitor_listen  # the attackers link to the legitimate monitor too
        outsider = _session(stranger, "agent/2", attack_at)
        outsider.insert_json5("scouting/delay", "100")  # ms: its links fail, it need not wait long for them
        configs = {"monitor/1": _session(fleet, "monitor/1", every, monitor_listen, mode)}
        with contextlib.ExitStack() as stack:
            watching = _open_all(configs, stack)["monitor/1"]
            monitor = Monitor(watching, run, PROBE_RUN)
            configs = {
                "agent/1": _session(fleet, "agent/1", attack_at, mode=mode),
                "monitor/2": _session(fleet, "monitor/2", attack_at, mode=mode),
                "outsider": outsider,
            }
            if not router:  # a router's certificate, where no router is used
                configs["router"] = _session(fleet, ROUTER, attack_at)
            sessions = _open_all(configs, stack)
            agent1, monitor2, outsider = sessions["agent/1"], sessions["monitor/2"], sessions["outsider"]
            attackers = [session for name, session in sessions.items() if name != "agent/1"] + [agent1]
            refusals: list[list[str]] = []
            checker = threading.Thread(target=lambda: refusals.append(_refusals(every, fleet, stranger)), daemon=True)
            checker.start()
            read_only = []
            reading = monitor2.declare_subscriber(f"cfot/{run}/plant/state", lambda s: read_only.append(1))
            tokens = [agent1.liveliness().declare_token(f"cfot/{PROBE_RUN}/alive/{name}") for name in ("agent/2", "plant", "coordinator", "agent/1")]
            tokens += [monitor2.liveliness().declare_token(f"cfot/{PROBE_RUN}/alive/monitor/2")]
            tokens += [session.liveliness().declare_token(f"cfot/{PROBE_RUN}/alive/agent/2") for session in attackers if session is not agent1]
            monitor.wait_for(f"cfot/{run}/plant/state")
            linked = {name: len(list(session.info.routers_zid() if router else session.info.peers_zid())) for name, session in sessions.items()}
            steps_before_attack = _steps(monitor, run)
            forged: set[bytes] = set()
            own_heartbeat = _heartbeat(run, "agent/1")
            monitor_heartbeat = _heartbeat(run, "monitor/2")
            while proc.poll() is None:
                for key, data in _forgeries(monitor, run).items():
                    for attacker in attackers:
                        attacker.put(key, data)
                    forged.add(data)
                monitor2.put(f"cfot/{run}/monitor/2/heartbeat", monitor_heartbeat)  # even on its own key
                forged.add(monitor_heartbeat)
                agent1.put(f"cfot/{run}/agent/1/heartbeat", own_heartbeat)  # allowed: the links are up
                time.sleep(FORGE_PERIOD)
            steps_under_attack = _steps(monitor, run) - steps_before_attack
            checker.join(WAIT_S)
            linked["outsider"] += len(list(outsider.info.peers_zid()))
            for token in tokens:
                token.undeclare()
            reading.undeclare()
            received = monitor.received()
            tokens_seen = set(monitor.tokens)
        results = finished(proc, out)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()

    assert refusals == [[]], f"links taken: {refusals}"
    nodes = len(attack_at)  # the router, or every participant and the monitor
    expected = {"agent/1": nodes, "monitor/2": nodes, "outsider": 0} | ({} if router else {"router": nodes})
    assert linked == expected, f"links of each attacker: {linked} (of {nodes})"
    assert steps_under_attack >= MIN_STEPS_UNDER_ATTACK, f"the attack overlapped only {steps_under_attack} steps of the run"
    kinds = {decode(data).kind.name for data in forged}
    assert kinds == {"ASV_COMMAND", "ASV_PREDICTION", "COORDINATOR_PLAN", "OBJECT_COMMAND", "PLANT_STATE", "HEARTBEAT"}, kinds
    assert not forged & {data for _, data in received}, "a forged message reached the legitimate monitor"
    assert (f"cfot/{run}/agent/1/heartbeat", own_heartbeat) in received, "agent/1's own heartbeat did not arrive: the monitor could see nothing"
    assert tokens_seen == {"agent/1"}, f"liveliness tokens that arrived: {sorted(tokens_seen)} (agent/1's own only)"
    assert read_only, "a monitor's certificate could not even read"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["link"]["refused"] == {}, f"the participants' inboxes refused {summary['link']['refused']}: forged messages reached them"
    left = deviation(results, plain_run)
    assert left <= MAX_DEVIATION, f"the secure run left the plain run's trajectories by {left:.3g} m"


def _steps(monitor: Monitor, run: str) -> int:
    return sum(1 for key, _ in monitor.received() if key == f"cfot/{run}/plant/state")


def _heartbeat(run: str, sender: str) -> bytes:
    role = sender.partition("/")[0]
    message = Message.create(Heartbeat(role=Role(role), status="forged"), run=run, sender=sender, step=0, seq=time.time_ns() // 1000)
    return encode(message)
