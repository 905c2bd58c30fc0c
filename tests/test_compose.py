"""The compose deployment: a zenoh router and one container per process, each its client.

No Docker engine runs here, so the files are checked for what the engine and the
processes will rely on: the compose files against the Compose specification's schema,
the zenoh configs by zenoh itself (and by a router and clients opened from them on
loopback), the commands by the project's own parser, the Dockerfile and its context.
docker-compose.secure.yml is the same run in secure mode: TLS to the router, each
container given the authority's certificate and its own certificate and key only.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import re
import shlex
import threading
import time
import tomllib
from importlib.metadata import version
from pathlib import Path

import jsonschema
import pytest
import yaml
import zenoh

from cfot.protocol.session import ConnectionSettings, zenoh_config

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = ROOT / "docker-compose.yml"
SECURE_COMPOSE_FILE = ROOT / "docker-compose.secure.yml"
CERTS_IN_CONTAINER = "/certs"
COMPOSE_SCHEMA = Path(__file__).resolve().parents[2] / "shared/data/compose-spec/compose-spec.json"
PROCESSES = ("plant", "coordinator", "agent1", "agent2", "agent3")
AGENT_IDS = (1, 2, 3)
RUN = "rotterdam"
WAIT_S = 5.0  # s, bound on every zenoh wait below


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE_FILE.read_text())


@pytest.fixture(scope="module")
def secure_compose() -> dict:
    return yaml.safe_load(SECURE_COMPOSE_FILE.read_text())


def _json(config: zenoh.Config, key: str):
    return json.loads(config.get_json(key))


def _bind_mounts(service: dict) -> dict[str, dict]:
    """target -> long-syntax mount, for the service's bind mounts (short syntax read too)."""
    mounts = {}
    for volume in service.get("volumes", []):
        if isinstance(volume, str):
            source, target, *mode = volume.split(":")
            volume = {"type": "bind" if source.startswith((".", "/")) else "volume",
                      "source": source, "target": target, "read_only": mode == ["ro"]}
        if volume["type"] == "bind":
            mounts[volume["target"]] = volume
    return mounts


def _environment(service: dict) -> dict[str, str]:
    env = service.get("environment", {})
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {key: str(value) for key, value in env.items()}


def _depends_on(service: dict) -> set[str]:
    return set(service.get("depends_on", []))  # list form, or the mapping's keys


def _command(service: dict) -> list[str]:
    command = service["command"]
    return shlex.split(command) if isinstance(command, str) else [str(word) for word in command]


def _flag(command: list[str], flag: str) -> str:
    assert command.count(flag) == 1, f"{flag} should appear once in {command}"
    return command[command.index(flag) + 1]


def _client_config_source(compose: dict, name: str) -> Path:
    """The host file that $ZENOH_CONFIG names inside the service's container."""
    service = compose["services"][name]
    target = _environment(service).get("ZENOH_CONFIG")
    assert target, f"{name} does not set ZENOH_CONFIG"
    mounts = _bind_mounts(service)
    assert target in mounts, f"{name}: ZENOH_CONFIG={target} is not a mounted file ({sorted(mounts)})"
    return ROOT / mounts[target]["source"]


@pytest.mark.parametrize("path", [COMPOSE_FILE, SECURE_COMPOSE_FILE], ids=lambda p: p.name)
def test_compose_file_follows_the_compose_specification(path):
    compose = yaml.safe_load(path.read_text())
    if not COMPOSE_SCHEMA.is_file():
        pytest.skip(f"the Compose schema is not beside the checkout (looked for {COMPOSE_SCHEMA})")
    schema = json.loads(COMPOSE_SCHEMA.read_text())
    jsonschema.Draft7Validator.check_schema(schema)  # the draft its $schema names
    errors = sorted(jsonschema.Draft7Validator(schema).iter_errors(compose), key=lambda e: e.json_path)
    assert not errors, "\n".join(f"{e.json_path}: {e.message}" for e in errors)
    assert "version" not in compose, "the Compose spec has no top-level version (it is obsolete)"


def test_there_is_a_router_and_one_container_per_process(compose):
    assert set(compose["services"]) == {"router", *PROCESSES}


def test_the_processes_run_one_scenario_under_one_run_id_with_each_agent_once(compose):
    services = compose["services"]
    commands = {name: _command(services[name]) for name in PROCESSES}
    assert commands["plant"] == [
        "plant", "--run", RUN, "--scenario", "rotterdam", "--config", "constant",
        "--clock", "lockstep", "--out", "/out",
    ]
    assert commands["coordinator"] == ["coordinator", "--run", RUN, "--scenario", "rotterdam", "--config", "constant"]
    ids = []
    for i in AGENT_IDS:
        command = commands[f"agent{i}"]
        assert command[0] == "agent", command
        assert _flag(command, "--id") == str(i), f"service agent{i} runs {command}"
        ids.append(int(_flag(command, "--id")))
    assert sorted(ids) == list(AGENT_IDS), f"agent ids {ids}: each of 1..3 exactly once"
    # one run id keeps them on one key space; one scenario and configuration, one problem
    for flag in ("--run", "--scenario", "--config"):
        values = {name: _flag(command, flag) for name, command in commands.items()}
        assert len(set(values.values())) == 1, f"the processes disagree on {flag}: {values}"
    out = _flag(commands["plant"], "--out")
    assert out in _bind_mounts(services["plant"]), f"the plant writes to {out}, which is not mounted"


def test_every_process_is_a_client_of_the_router_through_its_mounted_config(compose, monkeypatch):
    services = compose["services"]
    router_listen = _json(zenoh.Config.from_file(_router_config_source(compose)), "listen/endpoints")
    router_ports = {endpoint.rsplit(":", 1)[1] for endpoint in router_listen}
    for name in PROCESSES:
        service = services[name]
        assert "router" in _depends_on(service), f"{name} does not depend on the router"
        mount = _bind_mounts(service)[_environment(service)["ZENOH_CONFIG"]]
        assert mount.get("read_only") is True, f"{name} mounts its zenoh config writable"
        # what protocol.session builds when the file comes from $ZENOH_CONFIG and no flag is given
        monkeypatch.setenv("ZENOH_CONFIG", str(_client_config_source(compose, name)))
        config = zenoh_config(ConnectionSettings())
        assert _json(config, "mode") == "client", name
        assert _json(config, "scouting/multicast/enabled") is False, name
        endpoints = _json(config, "connect/endpoints")
        assert endpoints, f"{name}'s zenoh config connects to nothing"
        for endpoint in endpoints:
            host, port = re.fullmatch(r"tcp/([^:]+):([0-9]+)", endpoint).groups()
            assert host == "router" and port in router_ports, (
                f"{name} connects to {endpoint}, not to a port the router service listens on ({router_listen})"
            )
        timeout_ms = _json(config, "connect/timeout_ms")
        assert isinstance(timeout_ms, int) and 0 < timeout_ms <= 60_000, (
            f"{name} waits {timeout_ms} ms for the router: it should retry, for a bounded time"
        )


def _router_config_source(compose: dict) -> Path:
    router = compose["services"]["router"]
    command = _command(router)
    target = _flag(command, "-c")
    mounts = _bind_mounts(router)
    assert target in mounts, f"zenohd reads {target}, which is not mounted ({sorted(mounts)})"
    return ROOT / mounts[target]["source"]


def test_the_router_is_zenohd_of_the_installed_zenoh_version(compose):
    router = compose["services"]["router"]
    installed = version("eclipse-zenoh")
    assert router["image"] == f"eclipse/zenoh:{installed}", (
        f"router image {router['image']} but eclipse-zenoh {installed} is installed: the protocols must match"
    )
    config = zenoh.Config.from_file(_router_config_source(compose))
    assert _json(config, "mode") == "router"
    assert _json(config, "listen/endpoints") == ["tcp/0.0.0.0:7447"]
    assert _json(config, "scouting/multicast/enabled") is False


def test_every_mounted_zenoh_config_is_in_the_repository_and_zenoh_reads_it(compose):
    checked = set()
    for name, service in compose["services"].items():
        for target, mount in _bind_mounts(service).items():
            if not target.startswith("/zenoh/"):
                continue
            source = ROOT / mount["source"]
            assert source.is_file(), f"{name} mounts {mount['source']}, which is not in the repository"
            zenoh.Config.from_file(str(source))  # zenoh refuses unknown keys, so this checks their names
            checked.add(source)
    assert {p.name for p in checked} == {"router.json5", "client.json5"}


def _free_port() -> int:
    from cfot.launch import free_ports  # below the ephemeral range (see LISTEN_PORTS)

    return free_ports(1)[0]


def test_a_process_started_before_the_router_still_joins_it_and_hears_the_others(compose):
    """depends_on waits for the router's container, not for its listener: a client
    opened first must retry until the router listens, then reach the other clients."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"  # the compose endpoints, moved to loopback
    router_config = zenoh.Config.from_file(str(_router_config_source(compose)))
    router_config.insert_json5("listen/endpoints", json.dumps([endpoint]))

    def client_config() -> zenoh.Config:
        config = zenoh.Config.from_file(str(_client_config_source(compose, "plant")))
        config.insert_json5("connect/endpoints", json.dumps([endpoint]))
        return config

    routers: list[tuple[float, zenoh.Session]] = []  # (time the router began to open, session)
    starter = threading.Timer(0.5, lambda: routers.append((time.monotonic(), zenoh.open(router_config))))  # s
    starter.start()
    try:
        with zenoh.open(client_config()) as plant, zenoh.open(client_config()) as agent:
            clients_open = time.monotonic()
            starter.join(WAIT_S)
            assert routers, "the router did not open"
            assert clients_open >= routers[0][0], "the client opened before the router started: with whom?"
            received = threading.Event()
            with plant.declare_subscriber("cfot/test/agent/1/prediction", lambda sample: received.set()):
                time.sleep(0.2)  # s, for the subscription to reach the router
                agent.put("cfot/test/agent/1/prediction", b"x")
                assert received.wait(WAIT_S), f"a put did not reach the other client within {WAIT_S} s"
    finally:
        starter.cancel()
        starter.join(WAIT_S)
        for _, router in routers:
            router.close()


def _dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined."""
    text = re.sub(r"\\\n", " ", (ROOT / "Dockerfile").read_text())
    lines = (line.strip() for line in text.splitlines())
    return [tuple(line.split(None, 1)) for line in lines if line and not line.startswith("#")]


def test_the_image_installs_the_project_and_runs_cfot(compose):
    instructions = _dockerfile()
    assert instructions[0] == ("FROM", "python:3.11-slim")
    entrypoints = [args for op, args in instructions if op == "ENTRYPOINT"]
    assert entrypoints and json.loads(entrypoints[-1]) == ["cfot"]
    copies = [args.split() for op, args in instructions if op == "COPY"]
    context_dirs = {words[-1].rstrip("/") for words in copies if words[0] == "."}
    assert context_dirs, "the Dockerfile does not COPY the project (COPY . DIR)"
    installs = [args for op, args in instructions if op == "RUN" and "pip install" in args]
    project = [i for i in installs if any(re.search(rf"pip install {re.escape(d)}(\s|$)", i) for d in context_dirs)]
    assert project, f"no RUN pip installs the copied project ({sorted(context_dirs)}): {installs}"
    assert not any(re.search(r"\s(-e|--editable)\s", i) for i in installs), "the install should not be editable"
    runs = " ".join(args for op, args in instructions if op == "RUN")
    assert re.search(r"apt-get install[^&]*\bgcc\b", runs), "no gcc: CasADi functions would not be compiled"
    env = " ".join(args for op, args in instructions if op == "ENV")
    assert re.search(r"\bCFOT_CACHE=/cache\b", env)
    assert re.search(r"mkdir -p (\"?\$CFOT_CACHE\"?|/cache)", runs), "the cache directory is not created"
    for name in PROCESSES:
        service = compose["services"][name]
        assert service["build"] in (".", {"context": "."}), f"{name} is not built from the Dockerfile"
        volumes = [v for v in service["volumes"] if isinstance(v, dict) and v["type"] == "volume"]
        assert any(v["target"] == "/cache" for v in volumes), f"{name} does not share the compiled-function cache"


def test_the_build_context_keeps_what_pip_install_needs():
    ignored = [
        line.strip().removeprefix("**/").rstrip("/")
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    folders = project["tool"]["setuptools"]["package-dir"].values()
    needed = ["pyproject.toml", project["project"]["readme"], *folders]
    for name in needed:
        assert (ROOT / name).exists(), name
        assert not [p for p in ignored if fnmatch.fnmatch(name, p)], f".dockerignore leaves {name} out of the image"


def _subcommands(parser: argparse.ArgumentParser) -> set[str]:
    return {
        name
        for action in parser._actions  # argparse has no public accessor for its subcommands
        if isinstance(action, argparse._SubParsersAction)
        for name in action.choices
    }


def test_the_commands_parse_with_the_cfot_command_line(compose, monkeypatch):
    from cfot.cli import parser

    assert {"plant", "coordinator", "agent"} <= _subcommands(parser())
    for name in PROCESSES:
        command = _command(compose["services"][name])
        try:
            args = parser().parse_args(command)
        except SystemExit:
            pytest.fail(f"cfot {' '.join(command)} (service {name}) does not parse")
        assert args.command == command[0]
        monkeypatch.setenv("ZENOH_CONFIG", str(_client_config_source(compose, name)))
        assert _json(zenoh_config(args), "mode") == "client", f"{name} would not be a client of the router"


# ---------------------------------------------------------------------------------------
# docker-compose.secure.yml
# ---------------------------------------------------------------------------------------

PARTICIPANTS = {"router": "router", "plant": "plant", "coordinator": "coordinator", **{f"agent{i}": f"agent/{i}" for i in AGENT_IDS}}
"""Each service of the secure file, and the participant whose certificate it holds."""


@pytest.fixture(scope="module")
def certificates(tmp_path_factory) -> Path:
    """What `cfot certs certs` makes, here in a temporary directory."""
    from cfot.cli import main

    directory = tmp_path_factory.mktemp("compose") / "certs"
    assert main(["certs", str(directory), "--agents", str(len(AGENT_IDS))]) == 0
    return directory


def test_the_secure_run_is_the_plain_run_with_secure_and_certificates_only(compose, secure_compose):
    assert set(secure_compose["services"]) == set(compose["services"])
    for name in PROCESSES:
        plain, secure = _command(compose["services"][name]), _command(secure_compose["services"][name])
        assert secure[-2:] == ["--secure", CERTS_IN_CONTAINER], f"{name} runs {secure}"
        assert secure[:-2] == plain, f"{name}: the secure run is not the plain run"
    assert secure_compose["services"]["router"]["image"] == compose["services"]["router"]["image"]


def test_each_container_holds_the_authority_and_its_own_certificate_and_key_read_only_and_nothing_else(secure_compose):
    for service, participant in PARTICIPANTS.items():
        mounts = _bind_mounts(secure_compose["services"][service])
        certificates = {target: m for target, m in mounts.items() if target.startswith(CERTS_IN_CONTAINER + "/")}
        stem = participant.replace("/", "")
        assert set(certificates) == {f"{CERTS_IN_CONTAINER}/{f}" for f in ("ca.pem", f"{stem}.pem", f"{stem}.key")}, (
            f"{service} mounts {sorted(certificates)}"
        )
        for target, mount in certificates.items():
            assert mount.get("read_only") is True, f"{service} mounts {target} writable"
            assert mount["source"] == f"./certs/{Path(target).name}", f"{service}: {target} from {mount['source']}"
            assert "create_host_path" not in str(mount.get("bind", {})), f"{service}: a missing {target} must stop compose, not be made"
        assert not any(m["source"].endswith("ca.key") for m in mounts.values()), f"{service} is given the authority's key"


def test_the_certificates_stay_out_of_the_image_and_the_repository():
    ignored = {line.strip().rstrip("/") for line in (ROOT / ".dockerignore").read_text().splitlines()}
    assert "certs" in ignored, "the build context (COPY .) would carry the keys into an image layer"
    assert "certs" in {line.strip().rstrip("/") for line in (ROOT / ".gitignore").read_text().splitlines()}


def _in_container(path: str, certificates: Path) -> str:
    """``path`` as the container sees it, its /certs being ``certificates``."""
    if path == CERTS_IN_CONTAINER or path.startswith(CERTS_IN_CONTAINER + "/"):
        return str(certificates / Path(path).relative_to(CERTS_IN_CONTAINER))
    return path


def test_the_secure_router_config_is_what_cfot_router_writes(secure_compose, tmp_path):
    """zenohd gets the same TLS settings and access control as cfot router --secure (one code)."""
    from cfot.cli import main

    path = _router_config_source(secure_compose)
    written = tmp_path / "router.json5"
    listen = _json(zenoh.Config.from_file(str(path)), "listen/endpoints")
    assert listen == ["tls/0.0.0.0:7447"]
    assert main(["router", "--listen", listen[0], "--secure", CERTS_IN_CONTAINER, "--write-config", str(written)]) == 0
    assert path.read_text() == written.read_text(), (
        f"{path.relative_to(ROOT)} is not what cfot router writes now; make it again with: "
        f"cfot router --listen {listen[0]} --secure {CERTS_IN_CONTAINER} --write-config {path.relative_to(ROOT)}"
    )
    config = zenoh.Config.from_file(str(path))
    assert _json(config, "transport/link/protocols") == ["tls"]
    tls = _json(config, "transport/link/tls")
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == f"{CERTS_IN_CONTAINER}/ca.pem"
    mounts = _bind_mounts(secure_compose["services"]["router"])
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate", "connect_private_key"):
        assert tls[key] in mounts, f"zenohd reads {tls[key]} ({key}), which is not mounted"
    assert _json(config, "access_control")["enabled"] is True


def _secure_client(secure_compose, name: str, certificates: Path, monkeypatch, endpoint: str | None = None) -> zenoh.Config:
    """The config service ``name``'s process builds, its /certs being ``certificates``."""
    from cfot.cli import parser

    monkeypatch.setenv("ZENOH_CONFIG", str(_client_config_source(secure_compose, name)))
    command = [_in_container(word, certificates) for word in _command(secure_compose["services"][name])]
    if endpoint is not None:
        command += ["--connect", endpoint]  # the router's endpoint, moved to loopback
    args = parser().parse_args(command)
    return zenoh_config(args, f"agent/{args.id}" if args.command == "agent" else args.command)


def test_every_secure_process_is_a_tls_client_of_the_router_by_the_name_in_its_certificate(secure_compose, certificates, monkeypatch):
    from cryptography import x509

    router_certificate = x509.load_pem_x509_certificate((certificates / "router.pem").read_bytes())
    router_names = router_certificate.extensions.get_extension_for_class(x509.SubjectAlternativeName).value.get_values_for_type(x509.DNSName)
    for name in PROCESSES:
        config = _secure_client(secure_compose, name, certificates, monkeypatch)
        assert _json(config, "mode") == "client", name
        for endpoint in _json(config, "connect/endpoints"):
            host, port = re.fullmatch(r"tls/([^:]+):([0-9]+)", endpoint).groups()
            assert host == "router" and port == "7447", f"{name} connects to {endpoint}"
            assert host in router_names, f"the router's certificate does not name {host}: verify_name_on_connect would fail"
        assert _json(config, "transport/link/tls")["enable_mtls"] is True


def test_the_secure_router_and_its_clients_carry_a_put_and_refuse_a_forged_one(secure_compose, certificates, monkeypatch):
    """The compose files' configs on loopback: plant and agent1 clients of the zenohd config."""
    endpoint = f"tls/127.0.0.1:{_free_port()}"
    text = _router_config_source(secure_compose).read_text().replace(f'"{CERTS_IN_CONTAINER}/', f'"{certificates}/')
    router_file = certificates.parent / "router.json5"
    router_file.write_text(text.replace("tls/0.0.0.0:7447", endpoint))
    configs = {}
    for name in ("plant", "agent1"):
        configs[name] = _secure_client(secure_compose, name, certificates, monkeypatch, endpoint)
        configs[name].insert_json5("connect/endpoints", json.dumps([endpoint]))
    received = []
    with zenoh.open(zenoh.Config.from_file(str(router_file))), zenoh.open(configs["plant"]) as plant, zenoh.open(configs["agent1"]) as agent:
        with plant.declare_subscriber("cfot/test/**/command", lambda sample: received.append(str(sample.key_expr))):
            time.sleep(0.3)  # s, for the subscription to reach the router
            agent.put("cfot/test/agent/2/command", b"forged")
            agent.put("cfot/test/agent/1/command", b"own")
            deadline = time.monotonic() + WAIT_S
            while not received and time.monotonic() < deadline:
                time.sleep(0.01)
            time.sleep(0.2)  # s, for a forged put that would follow
    assert received == ["cfot/test/agent/1/command"], f"the plant got {received}: agent/1's own command only"


@pytest.mark.parametrize("secure", [False, True], ids=["plain", "secure"])
def test_the_run_can_be_joined_from_the_host_s_loopback_only_by_the_monitor_s_own_flags(compose, secure_compose, secure, monkeypatch):
    """The router's port is published on the host's loopback, and what the compose file's
    comment tells a watcher to run parses and names that port (issue 13)."""
    from cfot.cli import parser

    services = (secure_compose if secure else compose)["services"]
    assert services["router"]["ports"] == ["127.0.0.1:7447:7447"]
    router_config = _router_config_source(secure_compose if secure else compose)
    listen = _json(zenoh.Config.from_file(str(router_config)), "listen/endpoints")
    assert [e.rsplit(":", 1)[1] for e in listen] == ["7447"]
    text = (SECURE_COMPOSE_FILE if secure else COMPOSE_FILE).read_text()
    said = re.search(r"# The run can be joined from this host only: cfot (monitor .*)", text).group(1)
    args = parser().parse_args(shlex.split(said))
    assert args.command == "monitor" and args.run == RUN
    assert args.connect == [f"{'tls' if secure else 'tcp'}/127.0.0.1:7447"]
    assert (args.secure is not None) is secure
