"""The shared flags, $ZENOH_CONFIG and config files build the zenoh config they say."""

from __future__ import annotations

import argparse
import json
import socket
import threading

import pytest
import zenoh

from cfot.protocol.errors import ConfigError, SessionError
from cfot.protocol.loopback import endpoint, free_tcp_port
from cfot.protocol.session import (
    ENV_CONFIG,
    ConnectionSettings,
    add_connection_arguments,
    describe_config,
    open_session,
    participant_session,
    zenoh_config,
)


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_connection_arguments(parser)
    return parser.parse_args(list(argv))


def get(config: zenoh.Config, key: str):
    return json.loads(config.get_json(key))


@pytest.fixture(autouse=True)
def no_ambient_config(monkeypatch):
    monkeypatch.delenv(ENV_CONFIG, raising=False)


@pytest.fixture
def config_file(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text(
        """{
          // a comment: this is JSON5
          mode: "client",
          listen: { endpoints: ["tcp/127.0.0.1:7101"] },
          connect: { endpoints: ["tcp/127.0.0.1:7102"] },
          scouting: { multicast: { enabled: true } },
        }"""
    )
    return path


def test_flags_set_mode_endpoints_and_scouting():
    args = parse(
        "--mode", "client", "--listen", "tcp/127.0.0.1:7001",
        "--connect", "tcp/127.0.0.1:7002", "--connect", "tcp/[::1]:7003",
        "--no-multicast-scouting",
    )
    config = zenoh_config(args)
    assert get(config, "mode") == "client"
    assert get(config, "listen/endpoints") == ["tcp/127.0.0.1:7001"]
    assert get(config, "connect/endpoints") == ["tcp/127.0.0.1:7002", "tcp/[::1]:7003"]
    assert get(config, "scouting/multicast/enabled") is False


def test_no_flags_keep_zenoh_defaults():
    config = zenoh_config(parse())
    assert get(config, "mode") is None  # zenoh's default, peer
    assert get(config, "scouting/multicast/enabled") is None


def test_config_file_is_read_and_flags_override_it(config_file):
    from_file = zenoh_config(parse("--zenoh-config", str(config_file)))
    assert get(from_file, "mode") == "client"
    assert get(from_file, "connect/endpoints") == ["tcp/127.0.0.1:7102"]
    overridden = zenoh_config(parse(
        "--zenoh-config", str(config_file), "--mode", "peer",
        "--listen", "tcp/127.0.0.1:7201", "--no-multicast-scouting",
    ))
    assert get(overridden, "mode") == "peer"
    assert get(overridden, "listen/endpoints") == ["tcp/127.0.0.1:7201"]
    assert get(overridden, "connect/endpoints") == ["tcp/127.0.0.1:7102"]  # kept from the file
    assert get(overridden, "scouting/multicast/enabled") is False


def test_zenoh_config_environment_variable_is_honoured(config_file, monkeypatch, tmp_path):
    monkeypatch.setenv(ENV_CONFIG, str(config_file))
    assert get(zenoh_config(parse()), "mode") == "client"
    assert get(zenoh_config(parse("--connect", "tcp/127.0.0.1:7301")), "connect/endpoints") == [
        "tcp/127.0.0.1:7301"
    ]
    other = tmp_path / "other.json5"
    other.write_text('{ mode: "peer" }')
    assert get(zenoh_config(parse("--zenoh-config", str(other))), "mode") == "peer"  # flag wins


def test_missing_config_files_are_named(monkeypatch, tmp_path):
    missing = tmp_path / "nope.json5"
    with pytest.raises(ConfigError, match="nope.json5.*--zenoh-config"):
        zenoh_config(parse("--zenoh-config", str(missing)))
    monkeypatch.setenv(ENV_CONFIG, str(missing))
    with pytest.raises(ConfigError, match=f"nope.json5.*{ENV_CONFIG}"):
        zenoh_config(parse())


@pytest.mark.parametrize(
    "name, text", [("broken.json5", "{ mode: "), ("wrong.json5", '{ mode: "banana" }'),
                   ("config.txt", '{ mode: "peer" }')],
)
def test_unreadable_config_files_are_named(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match=name):
        zenoh_config(parse("--zenoh-config", str(path)))


@pytest.mark.parametrize(
    "flag, bad",
    [("--connect", "tcp/localhost"), ("--connect", "127.0.0.1:7447"),
     ("--listen", "tcp/127.0.0.1:99999"), ("--listen", "tcp/"), ("--connect", "nonsense"),
     ("--connect", "udp/:7447"), ("--listen", "tcp/[::1:7447")],
)
def test_bad_endpoints_are_named(flag, bad):
    with pytest.raises(ConfigError) as caught:
        zenoh_config(parse(flag, bad))
    assert bad in str(caught.value) and flag in str(caught.value)


def test_unknown_protocol_refused_by_zenoh_is_named():
    config = zenoh_config(parse("--listen", "foo/bar", "--no-multicast-scouting"))
    with pytest.raises(SessionError, match="foo/bar"):
        with open_session(config):
            pass


def test_bad_mode_in_settings_is_refused():
    with pytest.raises(ConfigError, match="router"):
        zenoh_config(ConnectionSettings(mode="router"))


def test_listen_on_a_port_in_use_names_the_endpoint():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = endpoint(taken.getsockname()[1])
        config = zenoh_config(parse("--listen", busy, "--no-multicast-scouting"))
        with pytest.raises(SessionError) as caught:
            with open_session(config):
                pass
    assert busy in str(caught.value)


def test_sessions_configured_from_flags_reach_each_other():
    first, second = free_tcp_port(), free_tcp_port()
    config_a = zenoh_config(parse("--mode", "peer", "--listen", endpoint(first),
                                  "--no-multicast-scouting"))
    config_b = zenoh_config(parse("--mode", "peer", "--listen", endpoint(second),
                                  "--connect", endpoint(first), "--no-multicast-scouting"))
    assert endpoint(first) in describe_config(config_b)
    received = threading.Event()
    with open_session(config_a) as a, open_session(config_b) as b:
        subscriber = a.declare_subscriber("cfot/flags/test", lambda sample: received.set())
        publisher = b.declare_publisher("cfot/flags/test")
        for _ in range(100):  # until a's subscription has reached b
            publisher.put(b"x")
            if received.wait(0.05):
                break
        assert received.is_set()
        del subscriber, publisher


class _ClosingSession:
    """Stands for a zenoh session whose close does what ``error`` says (None: closes)."""

    def __init__(self, error: Exception | None) -> None:
        self.error = error
        self.closes = 0

    def close(self) -> None:
        self.closes += 1
        if self.error is not None:
            raise self.error


def test_a_participant_session_that_times_out_closing_is_logged_not_raised(monkeypatch, caplog):
    """zenoh raises ZError("close operation timed out") from close when its transports do not
    end within ~10 s (eclipse-zenoh/zenoh#2675; an agent at the end of a completed run on a
    loaded machine): the participant's process logs it, naming the participant, and goes on
    to exit as its run says; a clean close is one close; an error of the block propagates."""
    import cfot.protocol.session as session_module

    stuck = _ClosingSession(zenoh.ZError("close operation timed out"))
    monkeypatch.setattr(session_module, "open_session", lambda config: stuck)
    with caplog.at_level("WARNING", logger="cfot.protocol.session"):
        with participant_session(zenoh.Config(), "agent/3") as session:
            assert session is stuck
    assert stuck.closes == 1
    assert "agent/3" in caplog.text and "close operation timed out" in caplog.text

    clean = _ClosingSession(None)
    monkeypatch.setattr(session_module, "open_session", lambda config: clean)
    caplog.clear()
    with pytest.raises(RuntimeError, match="the run's own error"):
        with participant_session(zenoh.Config(), "plant"):
            raise RuntimeError("the run's own error")
    assert clean.closes == 1 and "did not close" not in caplog.text


def test_a_participant_session_is_a_real_session_and_closes():
    """Opened for real on loopback, the participant's session works and is closed at the end."""
    port = free_tcp_port()
    settings = ConnectionSettings(mode="peer", listen=(endpoint(port),), connect=(), multicast_scouting=False)
    with participant_session(zenoh_config(settings, "coordinator"), "coordinator") as session:
        assert str(session.zid())
    with pytest.raises(zenoh.ZError):
        session.declare_publisher("cfot/test/after-close")
