"""``clarkeflow <command> ...``: one entry point, one module per command (imported on demand)."""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    "router": ("services.router", "embedded Zenoh router (eclipse-zenoh in router mode)"),
    "sim": ("services.sim", "hardware-abstraction layer: simulated PT1 actuators with noise, owns the clock"),
    "encoder": ("services.encoder", "joint values -> Clarke coordinates, one per segment (--external: other designs)"),
    "controller": ("services.controller", "P controller with pre-compensation on the manifold, one per segment"),
    "trajectory": ("services.trajectory", "synchronised heptic trajectories on the manifold"),
    "planner": ("services.planner", "samples feasible goals with the paper's sampler"),
    "logger": ("services.logger.service", "Rerun recording of every stream"),
    "up": ("services.tools.launcher", "start every service as its own process, supervised"),
    "demo": ("services.tools.demo", "the paper's four-segment demonstration on an embedded router"),
    "inject": ("services.tools.inject", "example external client: joint streams of another robot design"),
    "goto": ("services.tools.goto", "send the robot to a bending angle and plane now (replanning), or stop it"),
    "bench": ("services.tools.bench.report", "benchmarks, JSON report"),
}


def usage() -> str:
    lines = ["usage: clarkeflow <command> [options]   (clarkeflow <command> --help)", "", "commands:"]
    lines += [f"  {name:<11} {text}" for name, (_, text) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"clarkeflow: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return int(module.main(rest, prog=f"clarkeflow {name}") or 0)


if __name__ == "__main__":
    sys.exit(main())
