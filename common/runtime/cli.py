"""What every service's command line shares: ``--config`` and the bus options."""

from __future__ import annotations

import argparse
import os
from dataclasses import replace

from common.runtime.session import secure_settings
from common.runtime.tls import SecureConfigError, check_identity, check_keystore

from common.wire.config import DEFAULT_ENDPOINT, BusSettings, Config, ConfigError, default_config_path, load_config
from common.wire.keys import DEFAULT_ROBOT
from common.wire.permissions import default_identity

RESTART_ENV = "CLARKEFLOW_RESTART"
"""Environment variable the launcher gives every process it starts: its restart count (0 = first start)."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the bus options every service takes (``--connect`` is repeatable)."""
    g = parser.add_argument_group("bus")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"Zenoh endpoint to connect to (repeatable; default from the config, "
                        f"else {DEFAULT_ENDPOINT})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable)")
    g.add_argument("--mode", choices=("peer", "client", "router"), help="Zenoh session mode")
    g.add_argument("--robot", help=f"robot name, the <robot> of every key (default {DEFAULT_ROBOT})")
    g.add_argument("--zenoh-config", metavar="JSON5",
                   help="Zenoh config file (default: $ZENOH_CONFIG if set); flags override it")
    g.add_argument("--secure", metavar="DIR",
                   help="secure mode: connect as a client over mutual TLS with a certificate of the keystore "
                        "DIR (clarkeflow secure init); tcp/ endpoints become tls/")
    g.add_argument("--identity", metavar="NAME",
                   help="secure mode: the certificate to use (default from the service and --segment, "
                        "e.g. controller-2)")


def bus_settings_from_args(args: argparse.Namespace, defaults: BusSettings | None = None) -> BusSettings:
    """Combine CLI flags over ``defaults`` (usually from the TOML config)."""
    d = defaults or BusSettings()
    return BusSettings(
        mode=args.mode or d.mode,
        connect=tuple(args.connect) if args.connect else d.connect,
        listen=tuple(args.listen) if args.listen else d.listen,
        robot=args.robot or d.robot,
        config_file=args.zenoh_config or d.config_file or os.environ.get("ZENOH_CONFIG"),
        heartbeat_timeout_s=d.heartbeat_timeout_s,
        explicit=frozenset(name for name in ("mode", "connect", "listen") if getattr(args, name))
        | d.explicit,
        secure_dir=getattr(args, "secure", None) or d.secure_dir,
        identity=getattr(args, "identity", None) or d.identity,
    )


def service_parser(prog: str, description: str, segment: bool = False) -> argparse.ArgumentParser:
    """A parser with ``--config`` (and ``--segment`` for per-segment services) and the bus options."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--config", default=str(default_config_path()),
                   help="system configuration TOML (default: deploy/demo.toml)")
    if segment:
        p.add_argument("--segment", type=int, required=True, metavar="K", help="segment index, 0 = base")
    add_bus_arguments(p)
    return p


def load(parser: argparse.ArgumentParser, argv: list[str]) -> tuple[argparse.Namespace, Config, BusSettings]:
    """Parse ``argv``, load the config; exits with a clear message (status 2) on a bad config."""
    args = parser.parse_args(argv)
    try:
        config = load_config(args.config)
    except ConfigError as e:
        parser.exit(2, f"{parser.prog}: {e}\n")
    if args.robot:
        config = config.with_values(robot={"name": args.robot})
    settings = bus_settings_from_args(args, config.bus())
    segment = getattr(args, "segment", None)
    if segment is not None and not 0 <= segment < config.K:
        parser.exit(2, f"{parser.prog}: --segment {segment} is not in 0..{config.K - 1}\n")
    if settings.secure_dir:
        if not settings.identity:
            command = parser.prog.split()[-1]
            settings = replace(settings, identity=default_identity(command, segment, getattr(args, "external", False)))
        try:  # every error Zenoh would report late or vaguely, now and by name
            secure_settings(settings)
            check_identity(settings.secure_dir, settings.identity)
            check_keystore(settings.secure_dir, config.robot.name, config.K)
        except SecureConfigError as e:
            parser.exit(2, f"{parser.prog}: {e}\n")
    return args, config, settings
