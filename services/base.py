"""What every service's command line shares: ``--config`` and the bus options."""

from __future__ import annotations

import argparse

from common.bus import BusSettings, add_bus_arguments, bus_settings_from_args
from common.config import Config, ConfigError, default_config_path, load_config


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
