"""Secure mode: TLS with mutual authentication on every link, and Zenoh's access control.

A process started with ``--secure DIR`` reads, from DIR, the authority's certificate
and its own certificate and key (``credentials``); every link it opens or accepts is
TLS (``tls/host:port`` endpoints, no other protocol), each side proving who it is with
a certificate the authority signed. The certificate's common name is the
participant's name (``plant``, ``coordinator``, ``agent/3``, ``monitor/1``,
``router``), and the access control that every node applies to what it receives and
sends (``access_control``) is written in those names:

- a participant may put only on its own keys (``cfot/*/agent/3/...``) and declare only
  its own liveliness token (``cfot/*/alive/agent/3``);
- it may subscribe only to what its role reads, and is sent only that;
- a monitor may subscribe to everything and publish nothing;
- a router relays anyone's messages, and only the nodes that use one (clients and
  routers) trust it: in peer mode its certificate opens nothing.

The rules hold for every run id (``cfot/*/``): a certificate is a vessel's, not a run's.
Peers link directly, so every node applies them, not only a router. What a key carries
is still checked by each inbox (the sender named in a message must be the key's).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from cfot.protocol import zconfig
from cfot.protocol.errors import ConfigError
from cfot.protocol.keys import (
    ALIVE,
    MAX_ASVS,
    MAX_INDEX,
    MAX_MONITORS,
    ROOT,
    TOPICS,
    agent_command_selector,
    command_selector,
    coordinator_plan_key,
    plant_state_key,
    prediction_selector,
    run_selector,
    sender_name,
    upstream_selector,
)
from cfot.protocol.messages import all_kinds

CA_CERTIFICATE = "ca.pem"  # the authority's certificate, in every participant's directory
CA_KEY = "ca.key"  # the authority's key: never distributed
ROUTER = "router"  # the common name of a router's certificate (a node, not a role of the protocol)
TLS = "tls"  # the only link protocol of secure mode
WATCHERS = ("plant", "coordinator", "monitor")  # the roles that watch the run's liveliness tokens

_RUN = "RUN"  # stands for the run id in the keys below, then made a wildcard


def file_stem(name: str) -> str:
    """The stem of a participant's files: its name without "/" (``agent/1`` -> ``agent1``)."""
    return name.replace("/", "")


def credential_files(directory: str | Path, name: str) -> tuple[Path, Path, Path]:
    """``(authority certificate, certificate, private key)`` of participant ``name`` in ``directory``."""
    directory = Path(directory)
    stem = file_stem(name)
    return directory / CA_CERTIFICATE, directory / f"{stem}.pem", directory / f"{stem}.key"


def participant_names(agents: int, monitors: int = 1) -> list[str]:
    """Every certificate's common name: plant, coordinator, agent/1..N, monitor/1..M, router."""
    if not 1 <= agents <= MAX_ASVS or not 0 <= monitors <= MAX_MONITORS:
        raise ConfigError(f"agents must be 1..{MAX_ASVS} and monitors 0..{MAX_MONITORS}, got {agents} and {monitors}")
    return (
        ["plant", "coordinator"]
        + [sender_name("agent", i) for i in range(1, agents + 1)]
        + [sender_name("monitor", i) for i in range(1, monitors + 1)]
        + [ROUTER]
    )


@dataclass(frozen=True)
class Credentials:
    """Who a process is in secure mode, and the files that prove it."""

    name: str
    """The participant's name, the common name of its certificate (``agent/1``, ``router``)."""
    authority: Path
    """The authority's certificate: a peer's certificate must be signed by it."""
    certificate: Path
    """The participant's certificate (PEM)."""
    private_key: Path
    """The participant's private key (PEM)."""


def credentials(directory: str | Path, name: str) -> Credentials:
    """The credentials of ``name`` in ``directory``; ConfigError naming what is missing.

    Checked here, before any session opens: the directory, and each file readable.
    """
    where = f"--secure {directory}"
    if not Path(directory).is_dir():
        raise ConfigError(f"{where}: no such directory (make one with: cfot certs DIR)")
    authority, certificate, key = credential_files(directory, name)
    for path, what in ((authority, "the authority's certificate"), (certificate, f"{name}'s certificate"), (key, f"{name}'s key")):
        if not path.is_file():
            raise ConfigError(f"{where}: {path.name} ({what}) is missing")
        if not os.access(path, os.R_OK):
            raise ConfigError(f"{where}: {path.name} ({what}) cannot be read")
    return Credentials(name, authority.resolve(), certificate.resolve(), key.resolve())


def tls_settings(creds: Credentials) -> dict[str, Any]:
    """``transport/link/tls``: the same certificate to listen and to connect, the peer's required."""
    return {
        "root_ca_certificate": str(creds.authority),
        "listen_private_key": str(creds.private_key),
        "listen_certificate": str(creds.certificate),
        "enable_mtls": True,
        "connect_private_key": str(creds.private_key),
        "connect_certificate": str(creds.certificate),
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


# ---------------------------------------------------------------------------------------
# Access control
# ---------------------------------------------------------------------------------------

def _any_run(key: str) -> str:
    """``cfot/RUN/...`` -> ``cfot/*/...``."""
    prefix = f"{ROOT}/{_RUN}/"
    assert key.startswith(prefix), key
    return f"{ROOT}/*/{key[len(prefix):]}"


SUBSCRIPTIONS: dict[str, tuple[Callable[[str], str], ...]] = {
    "plant": (command_selector, coordinator_plan_key),  # the plans: whether the coordinator has opened a step
    "coordinator": (plant_state_key, prediction_selector),
    "agent": (upstream_selector, agent_command_selector),  # the plant's and the coordinator's keys, in one queue
    "monitor": (run_selector,),
}
"""The selectors each role's process subscribes to (a declaration is allowed if one includes it)."""


def _received(role: str) -> list[str]:
    """The keys of every kind that ``role`` listens to (protocol.messages), any run."""
    keys = []
    for info in all_kinds():
        if role in info.listeners:
            for publisher in info.publishers:
                path = f"{publisher}/*" if publisher in MAX_INDEX else publisher
                keys.append(f"{ROOT}/*/{path}/{info.topic}")
    return sorted(set(keys))


def _own_keys(name: str, role: str) -> list[str]:
    if role == "monitor":  # read-only: it publishes nothing, not even a heartbeat
        return []
    return [f"{ROOT}/*/{name}/{topic}" for topic in TOPICS[role]]


def _rule(rule_id: str, flow: str | list[str], messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    flows = [flow] if isinstance(flow, str) else flow
    return {"id": rule_id, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}


def access_control(trust_router: bool) -> dict[str, Any]:
    """Zenoh's ``access_control`` for every node of a secure run (default: deny).

    Ingress (what a node accepts from a subject): its puts on its own keys, its own
    liveliness token, subscriptions to what its role reads, liveliness watching for
    the roles that watch. Egress (what a node sends to a subject): puts on the keys its
    role listens to, liveliness tokens to the watchers, and every node's own
    declarations (subscriptions, liveliness interests), which reveal no data.
    ``trust_router``: a ``router`` subject relays everything (clients and routers).
    """
    everything = f"{ROOT}/**"
    alive = f"{ROOT}/*/{ALIVE}/**"
    rules = [
        _rule("declarations", "egress", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], [everything]),
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role in ("plant", "coordinator", "agent", "monitor"):
        rules.append(_rule(f"subscribe/{role}", "ingress", ["declare_subscriber"], [_any_run(s(_RUN)) for s in SUBSCRIPTIONS[role]]))
        rules.append(_rule(f"receive/{role}", "egress", ["put"], _received(role)))
        if role in WATCHERS:
            rules.append(_rule(f"watch/{role}", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [alive]))
            rules.append(_rule(f"tokens/{role}", "egress", ["liveliness_token"], [alive]))

    def subject(subject_id: str, names: list[str], role: str, own: list[str]) -> None:
        subjects.append({"id": subject_id, "cert_common_names": names})
        role_rules = [f"subscribe/{role}", f"receive/{role}"] + ([f"watch/{role}", f"tokens/{role}"] if role in WATCHERS else [])
        policies.append({"id": subject_id, "rules": ["declarations", *own, *role_rules], "subjects": [subject_id]})

    for name, role in [("plant", "plant"), ("coordinator", "coordinator")] + [(sender_name("agent", i), "agent") for i in range(1, MAX_ASVS + 1)]:
        rules.append(_rule(f"publish/{name}", "ingress", ["put"], _own_keys(name, role)))
        rules.append(_rule(f"alive/{name}", "ingress", ["liveliness_token"], [f"{ROOT}/*/{ALIVE}/{name}"]))
        subject(name, [name], role, [f"publish/{name}", f"alive/{name}"])
    subject("monitors", [sender_name("monitor", i) for i in range(1, MAX_MONITORS + 1)], "monitor", [])
    if trust_router:
        relayed = ["put", "liveliness_token", "declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
        rules.append(_rule("relay", ["ingress", "egress"], relayed, [everything]))
        subjects.append({"id": ROUTER, "cert_common_names": [ROUTER]})
        policies.append({"id": ROUTER, "rules": ["declarations", "relay"], "subjects": [ROUTER]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# ---------------------------------------------------------------------------------------
# The config
# ---------------------------------------------------------------------------------------



def check_tls(endpoints: Iterable[str], what: str) -> None:
    """Raise ConfigError naming the first endpoint that is not ``tls/``."""
    for endpoint in endpoints:
        if not endpoint.startswith(f"{TLS}/"):
            raise ConfigError(f"--secure: {what} endpoint {endpoint!r} is not {TLS}/<host>:<port> (secure mode opens TLS links only)")


def apply_secure(config: zenoh.Config, creds: Credentials) -> zenoh.Config:
    """Make ``config`` (modified and returned) secure: TLS only, mutual, and the access control.

    Refuses (ConfigError) an endpoint that is not ``tls/``: secure mode opens no other link.
    """
    mode = zconfig.read(config, "mode") or "peer"
    for key in ("listen/endpoints", "connect/endpoints"):
        endpoints = zconfig.read(config, key)
        if isinstance(endpoints, dict):  # zenoh's default, one list per mode
            endpoints = endpoints.get(mode, [])
            if key.startswith("listen"):  # zenoh would listen on tcp by default: on nothing instead
                zconfig.write(config, key, [], f"--secure: {key}")
                endpoints = []
        check_tls(endpoints or (), key.split("/")[0])
    for key, value in secure_settings(creds, mode).items():
        zconfig.write(config, key, value, f"--secure: {key} of {creds.name}")
    return config


def secure_settings(creds: Credentials, mode: str) -> dict[str, Any]:
    """The config keys secure mode sets, by path, for a node of ``mode`` holding ``creds``."""
    return {
        "transport/link/protocols": [TLS],
        "transport/link/tls": tls_settings(creds),
        "access_control": access_control(trust_router=mode in ("client", "router")),
    }
