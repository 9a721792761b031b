"""Secure mode's TLS material: the files of a keystore directory, their checks, the Zenoh TLS settings.

A keystore ``DIR`` (written by ``clarkeflow secure init``) holds ``ca.pem`` (the project's CA),
``router.pem``/``router.key`` and ``<identity>.pem``/``<identity>.key`` for every identity of
:mod:`common.wire.permissions`. A service in secure mode connects as a Zenoh *client* over mutual
TLS with its identity's certificate; the router admits only certificates signed by ``ca.pem`` and
applies the access control of ``DIR/router.json5`` by the certificate's common name.

:func:`check_identity` finds what Zenoh would report only as a failed handshake (or not at all),
before any session is opened: a missing or unreadable file, a key that does not belong to the
certificate, a certificate not signed by the keystore's CA, an expired or not yet valid one, a
common name that is not the identity. No Zenoh here.
"""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.x509.oid import NameOID

from common.wire.permissions import policy_digest

CA_FILE = "ca.pem"
CA_KEY_FILE = "ca.key"
ROUTER_CONFIG_FILE = "router.json5"
PERMISSIONS_FILE = "permissions.md"
KEYSTORE_FILE = "keystore.json"
"""What the keystore's access control was generated for: ``{"robot": name, "segments": K}``."""
TLS = "transport/link/tls"


class SecureConfigError(ValueError):
    """A keystore, identity or certificate that secure mode cannot use; the message says which and why."""


def identity_files(directory: str | Path, identity: str) -> tuple[Path, Path]:
    """``(DIR/<identity>.pem, DIR/<identity>.key)``."""
    d = Path(directory)
    return d / f"{identity}.pem", d / f"{identity}.key"


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise SecureConfigError(f"{what} {path}: no such file") from None
    except OSError as e:
        raise SecureConfigError(f"{what} {path}: cannot read it ({e.strerror})") from None


def load_certificate(path: Path, what: str = "certificate") -> x509.Certificate:
    """Read a PEM certificate; :class:`SecureConfigError` naming the file if it is missing or not one."""
    try:
        return x509.load_pem_x509_certificate(_read(path, what))
    except ValueError as e:
        raise SecureConfigError(f"{what} {path}: not a PEM certificate ({e})") from None


def common_name(cert: x509.Certificate) -> str:
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(names[0].value) if names else ""


def check_identity(directory: str | Path, identity: str, now: dt.datetime | None = None) -> tuple[Path, Path, Path]:
    """Check that ``identity`` can connect with the keystore ``directory``.

    Returns ``(ca.pem, <identity>.pem, <identity>.key)``. Raises :class:`SecureConfigError` when the
    directory, the CA, the certificate or the key is missing or unreadable, the key does not match
    the certificate, the certificate's common name is not ``identity``, it is not signed by the
    keystore's CA, or ``now`` (default: the current UTC time) is outside its validity.
    """
    d = Path(directory)
    if not d.is_dir():
        raise SecureConfigError(f"--secure {d}: no such keystore directory (create it with "
                                f"`clarkeflow secure init {d}`)")
    ca_path = d / CA_FILE
    cert_path, key_path = identity_files(d, identity)
    if not cert_path.exists():
        known = sorted(p.stem for p in d.glob("*.pem") if p.name != CA_FILE)
        raise SecureConfigError(f"identity {identity!r} has no certificate in {d} ({cert_path.name} missing; "
                                f"identities there: {', '.join(known) or 'none'})")
    ca = load_certificate(ca_path, "CA certificate")
    cert = load_certificate(cert_path)
    try:
        key = serialization.load_pem_private_key(_read(key_path, "private key"), password=None)
    except (ValueError, TypeError) as e:
        raise SecureConfigError(f"private key {key_path}: not an unencrypted PEM private key ({e})") from None
    if key.public_key().public_numbers() != cert.public_key().public_numbers():
        raise SecureConfigError(f"private key {key_path} does not belong to certificate {cert_path}")
    cn = common_name(cert)
    if cn != identity:
        raise SecureConfigError(f"certificate {cert_path}: common name {cn!r}, expected {identity!r}")
    try:
        if cert.issuer != ca.subject:
            raise InvalidSignature
        cert.verify_directly_issued_by(ca)
    except (InvalidSignature, ValueError, TypeError):
        raise SecureConfigError(f"certificate {cert_path} (issuer {cert.issuer.rfc4514_string()!r}) is not signed "
                                f"by the keystore's CA {ca_path} ({ca.subject.rfc4514_string()!r})") from None
    now = now or dt.datetime.now(dt.timezone.utc)
    for c, path in ((cert, cert_path), (ca, ca_path)):
        if now > c.not_valid_after_utc:
            raise SecureConfigError(f"certificate {path} expired on {c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC "
                                    f"(renew it: `clarkeflow secure renew {d} {common_name(c)}`)")
        if now < c.not_valid_before_utc:
            raise SecureConfigError(f"certificate {path} is not valid before {c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC")
    return ca_path, cert_path, key_path


def client_tls_settings(directory: str | Path, identity: str) -> dict[str, object]:
    """Zenoh config items (key -> value) of a mutual-TLS client with ``identity``; checks it first."""
    ca, cert, key = (str(p.resolve()) for p in check_identity(directory, identity))
    return {f"{TLS}/root_ca_certificate": ca, f"{TLS}/enable_mtls": True,
            f"{TLS}/connect_certificate": cert, f"{TLS}/connect_private_key": key,
            f"{TLS}/verify_name_on_connect": True}


def router_tls_settings(directory: str | Path, identity: str = "router") -> dict[str, object]:
    """Zenoh config items of a router: mTLS listener and client side (links to other routers)."""
    ca, cert, key = (str(p.resolve()) for p in check_identity(directory, identity))
    return {f"{TLS}/root_ca_certificate": ca, f"{TLS}/enable_mtls": True,
            f"{TLS}/listen_certificate": cert, f"{TLS}/listen_private_key": key,
            f"{TLS}/connect_certificate": cert, f"{TLS}/connect_private_key": key,
            f"{TLS}/verify_name_on_connect": True}


def secure_endpoint(endpoint: str) -> str:
    """The TLS form of an endpoint: ``tcp/host:port`` -> ``tls/host:port``; ``tls/...`` unchanged.

    Raises :class:`SecureConfigError` for other protocols (secure mode links over TLS only).
    """
    proto, _, rest = endpoint.partition("/")
    if proto == "tls":
        return endpoint
    if proto == "tcp" and rest:
        return f"tls/{rest}"
    raise SecureConfigError(f"endpoint {endpoint!r}: secure mode links over tls/ (or tcp/, turned into tls/) only")


def check_keystore(directory: str | Path, robot: str, K: int) -> None:
    """Check that the keystore's access control covers robot ``robot`` with ``K`` segments.

    The router's rules name the robot's keys and every segment's identities; a config with another
    robot name or more segments would find its messages silently denied, and so would services run
    against rules generated from an older permission table (the keystore records the rules'
    :func:`~common.wire.permissions.policy_digest`). Raises :class:`SecureConfigError` saying what
    the keystore was written for.
    """
    path = Path(directory) / KEYSTORE_FILE
    try:
        meta = json.loads(_read(path, "keystore description"))
    except json.JSONDecodeError as e:
        raise SecureConfigError(f"keystore description {path}: not JSON ({e})") from None
    if meta.get("robot") != robot or not isinstance(meta.get("segments"), int) or meta["segments"] < K:
        raise SecureConfigError(f"keystore {directory} was written for robot {meta.get('robot')!r} with "
                                f"{meta.get('segments')} segments, the config has robot {robot!r} with {K}: "
                                f"its access control would deny this robot's keys (run `clarkeflow secure init` "
                                f"with this config)")
    if meta.get("policy") != policy_digest(meta["segments"], robot):
        raise SecureConfigError(f"keystore {directory}: its access control ({ROUTER_CONFIG_FILE}) was generated from "
                                f"another version of the permission table (common/wire/permissions.py) and may deny "
                                f"what the services now need: run `clarkeflow secure policy {directory}` to rewrite "
                                f"it (keys and certificates stay)")
