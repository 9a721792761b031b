"""``clarkeflow secure``: the keystore of secure mode (a small PKI and the router's policy).

``clarkeflow secure init DIR`` writes a CA (``ca.pem``, ``ca.key``), the routers' certificate
(``router.pem``/``router.key``, subjectAltName for every ``--hosts`` entry and every host the config
and launch descriptor connect to), one certificate per identity (``<identity>.pem``/``.key``, the
common name being the identity, :func:`common.wire.permissions.identities`), the router's complete
Zenoh config ``router.json5`` (mTLS listener, default-deny access control generated from the key
contract), ``permissions.md`` and ``keystore.json`` (the robot and segment count it was written for,
and the digest of its access control). Keys are EC P-256, private keys mode 0600. An existing
non-empty DIR is never overwritten without ``--force``.

``clarkeflow secure renew DIR NAME...`` re-issues the named certificates (new key pair, same CA):
rotating one identity's certificate needs no other change anywhere.

``clarkeflow secure policy DIR`` rewrites ``router.json5``, ``permissions.md`` and ``keystore.json``
from this version's permission table, keeping the CA, keys and certificates: what a keystore
needs after the table changed (every secure process refuses a keystore whose digest differs).
"""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import os
import sys
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from common.runtime.tls import (CA_FILE, CA_KEY_FILE, KEYSTORE_FILE, PERMISSIONS_FILE, ROUTER_CONFIG_FILE, SecureConfigError,
                                identity_files, load_certificate, router_tls_settings, secure_endpoint)
from common.wire.config import Config, ConfigError, default_config_path, load_config
from common.wire.permissions import ROUTER_IDENTITY, access_control, identity_names, permissions_markdown, policy_digest

DEFAULT_HOSTS = ("localhost", "127.0.0.1")
DEFAULT_DAYS = 365
CA_DAYS = 3650
BACKDATE = dt.timedelta(minutes=5)
"""Certificates are valid from a little before now (clocks of two hosts differ)."""


def new_key() -> ec.EllipticCurvePrivateKey:
    """A fresh EC P-256 key (accepted by Zenoh's rustls; middleware.md section 6)."""
    return ec.generate_private_key(ec.SECP256R1())


def write_private(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    """Write ``key`` as unencrypted PKCS#8 PEM, created with mode 0600 (never readable by others)."""
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    if path.exists():
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def write_certificate(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "clarkeflow"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def make_ca(days: int = CA_DAYS, now: dt.datetime | None = None) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A self-signed CA (basicConstraints CA:TRUE, critical; may sign certificates only)."""
    now = now or dt.datetime.now(dt.timezone.utc)
    key = new_key()
    cert = (x509.CertificateBuilder().subject_name(_name("clarkeflow CA")).issuer_name(_name("clarkeflow CA"))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - BACKDATE).not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def san_entries(hosts: list[str]) -> list[x509.GeneralName]:
    """subjectAltName entries: an IP address entry for an address, a DNS name otherwise."""
    out: list[x509.GeneralName] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def issue(ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate, cn: str, *, hosts: list[str] = (),
          days: int = DEFAULT_DAYS, not_before: dt.datetime | None = None,
          key: ec.EllipticCurvePrivateKey | None = None) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A certificate with common name ``cn`` signed by the CA, valid ``days`` from ``not_before``.

    With ``hosts`` it is a server and client certificate (a router: subjectAltName for every host,
    extended key usage serverAuth and clientAuth); without, a client certificate (clientAuth).
    """
    start = not_before or dt.datetime.now(dt.timezone.utc) - BACKDATE
    key = key or new_key()
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH] + ([ExtendedKeyUsageOID.SERVER_AUTH] if hosts else [])
    b = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_cert.subject)
         .public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(start).not_valid_after(start + dt.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                      data_encipherment=False, key_agreement=True, key_cert_sign=False,
                                      crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
         .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
         .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False))
    if hosts:
        b = b.add_extension(x509.SubjectAlternativeName(san_entries(list(hosts))), critical=False)
    return key, b.sign(ca_key, hashes.SHA256())


def _endpoint_host(endpoint: str) -> str | None:
    rest = endpoint.partition("/")[2]
    host = rest.rsplit(":", 1)[0].strip("[]") if ":" in rest else rest
    return host or None


def router_hosts(hosts: list[str], config: Config, launch_connect: list[str]) -> list[str]:
    """``hosts`` plus every host the config and launch descriptor connect to (the routers' names)."""
    wanted = list(hosts) + [h for e in list(config.zenoh.connect) + launch_connect
                            if (h := _endpoint_host(e)) and h not in ("0.0.0.0", "::")]
    return list(dict.fromkeys(wanted))


def router_config(directory: Path, config: Config, listen: list[str] | None = None,
                  connect: list[str] | None = None) -> dict:
    """The routers' complete Zenoh config: mTLS on TLS endpoints only, multicast and gossip off,
    default-deny access control from :mod:`common.wire.permissions`.

    ``listen`` defaults to the config's ``[zenoh] router_listen`` (tcp/ turned into tls/);
    ``connect`` (other routers) to none.
    """
    tls: dict = {}
    for key, value in router_tls_settings(directory, ROUTER_IDENTITY).items():
        *_, leaf = key.split("/")
        tls[leaf] = value
    return {
        "mode": "router",
        "listen": {"endpoints": [secure_endpoint(e) for e in (listen or config.zenoh.router_listen)]},
        "connect": {"endpoints": [secure_endpoint(e) for e in (connect or [])]},
        # peers found by scouting or gossip link directly and bypass the router's access control:
        # secure mode is clients through routers only
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": tls}},
        "access_control": access_control(config.K, config.robot.name),
    }


def write_router_config(directory: Path, config: Config) -> Path:
    path = directory / ROUTER_CONFIG_FILE
    header = ("// Zenoh router config of a clarkeflow keystore (clarkeflow secure init); run with\n"
              f"// `clarkeflow router --secure {directory}` (re-points the TLS files to DIR) or "
              f"`zenohd -c {path}`.\n// Access control: see permissions.md (generated from "
              "common/wire/permissions.py).\n")
    path.write_text(header + json.dumps(router_config(directory, config), indent=2) + "\n")
    return path


def init(directory: Path, config: Config, hosts: list[str], force: bool = False, days: int = DEFAULT_DAYS) -> list[Path]:
    """Write the keystore (see the module docstring); returns the files written."""
    if directory.exists() and not directory.is_dir():
        raise SecureConfigError(f"{directory}: exists and is not a directory")
    if directory.is_dir() and any(directory.iterdir()) and not force:
        raise SecureConfigError(f"{directory}: exists and is not empty; pass --force to overwrite it")
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    ca_key, ca_cert = make_ca()
    written = []
    write_private(directory / CA_KEY_FILE, ca_key)
    write_certificate(directory / CA_FILE, ca_cert)
    written += [directory / CA_FILE, directory / CA_KEY_FILE]
    for name in [ROUTER_IDENTITY] + identity_names(config.K):
        key, cert = issue(ca_key, ca_cert, name, hosts=hosts if name == ROUTER_IDENTITY else (), days=days)
        pem, key_path = identity_files(directory, name)
        write_private(key_path, key)
        write_certificate(pem, cert)
        written += [pem, key_path]
    return written + write_policy(directory, config)


def write_policy(directory: Path, config: Config) -> list[Path]:
    """Write what the permission table generates: ``router.json5``, ``permissions.md`` and the
    keystore description with the rules' digest (``init``, and ``policy`` after the table changed)."""
    written = [write_router_config(directory, config)]
    (directory / PERMISSIONS_FILE).write_text(permissions_markdown(config.K, config.robot.name))
    (directory / KEYSTORE_FILE).write_text(json.dumps({
        "robot": config.robot.name, "segments": config.K,
        "policy": policy_digest(config.K, config.robot.name)}) + "\n")
    return written + [directory / PERMISSIONS_FILE, directory / KEYSTORE_FILE]


def rewrite_policy(directory: Path, config: Config) -> list[Path]:
    """``secure policy``: regenerate the access control of an existing keystore from this version's
    table, keeping the CA, keys and certificates; the config must name the keystore's robot, and
    every identity of its segments must have a certificate there."""
    if not (directory / CA_FILE).is_file():
        raise SecureConfigError(f"{directory}: no keystore there ({CA_FILE} missing; create one with `secure init`)")
    for name in [ROUTER_IDENTITY] + identity_names(config.K):
        pem, _ = identity_files(directory, name)
        if not pem.is_file():
            raise SecureConfigError(f"{directory}: no certificate of {name!r} ({pem.name}): the keystore was "
                                    f"written for fewer segments than the config has; use `secure init --force`")
    return write_policy(directory, config)


def renew(directory: Path, names: list[str], days: int = DEFAULT_DAYS) -> list[Path]:
    """Re-issue the certificates ``names`` with new keys, signed by the keystore's CA (kept)."""
    ca_cert = load_certificate(directory / CA_FILE, "CA certificate")
    try:
        ca_key = serialization.load_pem_private_key((directory / CA_KEY_FILE).read_bytes(), password=None)
    except (OSError, ValueError) as e:
        raise SecureConfigError(f"CA key {directory / CA_KEY_FILE}: cannot use it ({e})") from None
    written = []
    for name in names:
        pem, key_path = identity_files(directory, name)
        old = load_certificate(pem)
        hosts: list[str] = []
        try:
            san = old.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
            hosts = [str(v) for v in san.get_values_for_type(x509.DNSName)] + \
                    [str(v) for v in san.get_values_for_type(x509.IPAddress)]
        except x509.ExtensionNotFound:
            pass
        key, cert = issue(ca_key, ca_cert, name, hosts=hosts, days=days)
        write_private(key_path, key)
        write_certificate(pem, cert)
        written += [pem, key_path]
    return written


def main(argv: list[str], prog: str = "clarkeflow secure") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="action", required=True)
    pi = sub.add_parser("init", help="write a CA, the router's and every identity's certificate, router.json5")
    pi.add_argument("dir", metavar="DIR", help="keystore directory (created; 0700)")
    pi.add_argument("--config", default=str(default_config_path()), help="system configuration TOML (segments, robot)")
    pi.add_argument("--launch", help="launch descriptor: the hosts its entries connect to go into the router's SAN")
    pi.add_argument("--hosts", default=",".join(DEFAULT_HOSTS),
                    help="router host names and addresses for its subjectAltName, comma-separated "
                         f"(default {','.join(DEFAULT_HOSTS)})")
    pi.add_argument("--days", type=int, default=DEFAULT_DAYS, help=f"validity of the certificates (default {DEFAULT_DAYS})")
    pi.add_argument("--force", action="store_true", help="overwrite an existing keystore")
    pp = sub.add_parser("policy", help="rewrite router.json5 and permissions.md from this version's permission table "
                                       "(keys and certificates stay)")
    pp.add_argument("dir", metavar="DIR")
    pp.add_argument("--config", default=str(default_config_path()), help="system configuration TOML (segments, robot)")
    pr = sub.add_parser("renew", help="re-issue certificates (new keys, same CA): rotation")
    pr.add_argument("dir", metavar="DIR")
    pr.add_argument("names", nargs="+", metavar="NAME", help="identities (or router) to re-issue")
    pr.add_argument("--days", type=int, default=DEFAULT_DAYS)
    args = p.parse_args(argv)
    if getattr(args, "days", 1) <= 0:
        p.exit(2, f"{prog}: --days {args.days}: must be > 0\n")
    directory = Path(args.dir)
    try:
        if args.action == "init":
            config = load_config(args.config)
            launch_connect: list[str] = []
            if args.launch:
                from services.tools.launcher import load_launch
                launch_connect = [e for s in load_launch(args.launch, config.K) for e in s.connect]
            hosts = router_hosts([h.strip() for h in args.hosts.split(",") if h.strip()], config, launch_connect)
            written = init(directory, config, hosts, force=args.force, days=args.days)
            print(f"{prog}: wrote {len(written)} files to {directory} (router subjectAltName: {', '.join(hosts)}; "
                  f"{len(identity_names(config.K))} identities; see {directory / PERMISSIONS_FILE})", file=sys.stderr)
        elif args.action == "policy":
            written = rewrite_policy(directory, load_config(args.config))
            print(f"{prog}: rewrote {', '.join(p.name for p in written)} in {directory}; restart its router",
                  file=sys.stderr)
        else:
            written = renew(directory, args.names, args.days)
            print(f"{prog}: re-issued {', '.join(args.names)} in {directory}", file=sys.stderr)
    except (SecureConfigError, ConfigError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    return 0
