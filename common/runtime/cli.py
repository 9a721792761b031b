"""What every service's command line shares: ``--config`` and the bus options."""

from __future__ import annotations

import argparse
import os

from common.wire.config import DEFAULT_ENDPOINT, BusSettings, Config, ConfigError, default_config_path, load_config
from common.wire.keys import DEFAULT_ROBOT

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
    return args, config, settings
