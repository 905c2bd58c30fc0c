"""``cfot certs DIR``: a certificate authority, and a certificate and key per participant.

The authority signs one certificate per participant of a secure run (``plant``,
``coordinator``, ``agent/1``..``agent/N``, ``monitor/1``..``monitor/M``, ``router``),
whose common name is the participant's name: Zenoh's access control matches it
(``cfot.protocol.secure``). The files are laid out as ``cfot.protocol.secure``
reads them::

    DIR/ca.pem             the authority's certificate (every participant has a copy)
    DIR/ca.key             the authority's key: it stays where certificates are issued
    DIR/<file>.pem, .key   each participant's, <file> its name without "/" (agent1)

Keys are ECDSA P-256 (what rustls, under Zenoh's TLS, verifies), written PKCS#8 PEM
with mode 0600. Each certificate names ``localhost``, ``127.0.0.1``, ``::1`` and its
compose service (``agent1``, ``router``) as subject alternative names, for Zenoh's
check of a listener's name (``verify_name_on_connect``), plus the hosts given.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from cfot.protocol.keys import MAX_ASVS, MAX_MONITORS
from cfot.protocol.secure import CA_CERTIFICATE, CA_KEY, Credentials, credential_files, file_stem, participant_names

CA_DAYS = 5 * 365  # days an authority is valid: a fleet's lifetime, renewed with every certificate
CERTIFICATE_DAYS = 365  # days a participant's certificate is valid: a season at sea, then re-issued
KEY_MODE = 0o600  # a private key is readable by its owner only
CLOCK_SKEW = datetime.timedelta(minutes=5)  # certificates are valid from a little before now
ORGANISATION = "cfot"
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")


class CertificateError(Exception):
    """The directory cannot hold the certificates (exists with them, cannot be written)."""


@dataclass(frozen=True)
class CertificateSettings:
    """What ``cfot certs`` issues."""

    agents: int
    """N: certificates for agent/1..agent/N."""
    monitors: int = 1
    """M: certificates for monitor/1..monitor/M (read-only observers)."""
    days: int = CERTIFICATE_DAYS
    """Days each participant's certificate is valid."""
    ca_days: int = CA_DAYS
    """Days the authority is valid (at least ``days``)."""
    hosts: Mapping[str, Sequence[str]] = field(default_factory=dict)
    """Extra host names or addresses, by participant name ("*": every participant)."""

    def __post_init__(self) -> None:
        if not 1 <= self.agents <= MAX_ASVS:
            raise ValueError(f"--agents must be 1..{MAX_ASVS}, got {self.agents}")
        if not 0 <= self.monitors <= MAX_MONITORS:
            raise ValueError(f"--monitors must be 0..{MAX_MONITORS}, got {self.monitors}")
        if self.days < 1 or self.ca_days < self.days:
            raise ValueError(f"--days {self.days} must be at least 1 and at most --ca-days {self.ca_days}")
        names = participant_names(self.agents, self.monitors)
        for name, hosts in self.hosts.items():
            if name != "*" and name not in names:
                raise ValueError(f"--host {name}={hosts[0]}: {name!r} is not one of {', '.join(names)}")
            if not all(hosts):
                raise ValueError(f"--host {name}=: no host given")


def _key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _name(common_name: str) -> x509.Name:
    return x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANISATION),
        x509.NameAttribute(NameOID.COMMON_NAME, common_name),
    ])


def _alternative_names(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in dict.fromkeys(hosts):  # in order, once each
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _authority(now: datetime.datetime, days: int) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _key()
    name = _name(f"{ORGANISATION} authority")
    certificate = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - CLOCK_SKEW)
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=False, content_commitment=False, key_encipherment=False, data_encipherment=False,
                key_agreement=False, key_cert_sign=True, crl_sign=True, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, certificate


def _participant(
    name: str, hosts: Iterable[str], ca_key: ec.EllipticCurvePrivateKey, ca: x509.Certificate, now: datetime.datetime, days: int
) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _key()
    certificate = (
        x509.CertificateBuilder()
        .subject_name(_name(name))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - CLOCK_SKEW)
        .not_valid_after(min(now + datetime.timedelta(days=days), ca.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, content_commitment=False, key_encipherment=False, data_encipherment=False,
                key_agreement=False, key_cert_sign=False, crl_sign=False, encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        # every participant both listens (a TLS server) and connects (a TLS client)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(_alternative_names([*LOOPBACK_NAMES, file_stem(name), *hosts]), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, certificate


def _write_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, KEY_MODE)  # never readable by others, not even for a moment
    with os.fdopen(descriptor, "wb") as file:
        file.write(data)
    os.chmod(path, KEY_MODE)  # whatever the umask did


def _write_certificate(path: Path, certificate: x509.Certificate) -> None:
    path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))


def issue(directory: Path, settings: CertificateSettings) -> list[str]:
    """Write a new authority and every participant's certificate and key into ``directory``.

    Returns the participants' names. Raises CertificateError, before writing anything,
    if ``directory`` already holds any of the files (a new authority is a new fleet:
    move the old one away first) or cannot be created.
    """
    names = participant_names(settings.agents, settings.monitors)
    paths = [directory / CA_CERTIFICATE, directory / CA_KEY]
    for name in names:
        paths += credential_files(directory, name)[1:]
    existing = [p.name for p in paths if p.exists()]
    if existing:
        raise CertificateError(f"{directory} already holds {', '.join(existing[:3])}{' ...' if len(existing) > 3 else ''}: "
                               "certificates are issued into a new directory (a new authority)")
    try:
        directory.mkdir(parents=True, exist_ok=True)
        now = datetime.datetime.now(datetime.UTC)
        ca_key, ca = _authority(now, settings.ca_days)
        _write_key(directory / CA_KEY, ca_key)
        _write_certificate(directory / CA_CERTIFICATE, ca)
        for name in names:
            hosts = [*settings.hosts.get("*", ()), *settings.hosts.get(name, ())]
            key, certificate = _participant(name, hosts, ca_key, ca, now, settings.days)
            _, certificate_path, key_path = credential_files(directory, name)
            _write_key(key_path, key)
            _write_certificate(certificate_path, certificate)
    except OSError as err:
        raise CertificateError(f"{directory}: cannot be written ({err.strerror or err})") from None
    return names


def _common_name(certificate: x509.Certificate) -> str | None:
    names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else None


def verify(creds: Credentials, now: datetime.datetime | None = None) -> None:
    """Raise CertificateError unless ``creds`` would be accepted by the other participants:
    the certificate signed by the authority, named ``creds.name``, valid now, and the key its own.

    What the TLS handshake would find (and zenoh only log), said before anything starts.
    """
    now = now or datetime.datetime.now(datetime.UTC)
    where = f"--secure {creds.certificate.parent}"
    try:
        authority = x509.load_pem_x509_certificate(creds.authority.read_bytes())
        certificate = x509.load_pem_x509_certificate(creds.certificate.read_bytes())
        key = serialization.load_pem_private_key(creds.private_key.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as err:
        raise CertificateError(f"{where}: {creds.certificate.name}, {creds.private_key.name} or {creds.authority.name} cannot be read: {err}") from None
    name = creds.certificate.name
    try:
        certificate.verify_directly_issued_by(authority)
    except (ValueError, TypeError, InvalidSignature):
        raise CertificateError(f"{where}: {name} is not signed by the authority of {creds.authority.name}") from None
    if _common_name(certificate) != creds.name:
        raise CertificateError(f"{where}: {name} is the certificate of {_common_name(certificate)!r}, not of {creds.name!r}")
    for what, cert in ((name, certificate), (creds.authority.name, authority)):
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            raise CertificateError(f"{where}: {what} is valid from {cert.not_valid_before_utc:%Y-%m-%d %H:%M} to {cert.not_valid_after_utc:%Y-%m-%d %H:%M} UTC, not now")
    if key.public_key().public_numbers() != certificate.public_key().public_numbers():
        raise CertificateError(f"{where}: {creds.private_key.name} is not the key of {name}")
