"""``clarkeflow <command> ...``: one entry point, one module per command (imported on demand).

Clean stop at any moment: for the services and ``up`` (:data:`CLEAN_STOP`), SIGINT/SIGTERM
exits 0 whatever the process is doing. Before the command has opened anything (while Python
imports the service: numpy, zenoh, rerun take a second or more on a loaded machine) there is
nothing to close, so the first handler exits at once with status 0 (``os._exit``); the service's
:class:`common.runtime.node.Node` then installs its own handler, which stops the loop and closes
the session. ``clarkeflow up`` starts its children with SIGINT/SIGTERM blocked (pending, not lost)
and :func:`main` unblocks them once that first handler is in, so even a signal that arrives while
the interpreter itself starts ends in exit 0 (this module imports nothing of the project before
that handler is in). Once the command has returned, further signals are ignored: the process is
already on its way out with its status.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
from typing import NoReturn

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
    "secure": ("services.tools.secure", "secure mode keystore: CA, certificates, router access control (init, renew)"),
    "bench": ("services.tools.bench.report", "benchmarks, JSON report"),
}
CLEAN_STOP = frozenset({"router", "sim", "encoder", "controller", "trajectory", "planner", "logger", "up"})
"""Commands that exit 0 on SIGINT/SIGTERM at any moment (``demo`` and the tools report an
interrupted run as a failure instead)."""
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _exit_before_start(signum: int, frame) -> None:
    """SIGINT/SIGTERM while the command is still importing: nothing is open yet, exit 0 now.

    ``os._exit``, not ``SystemExit``: a signal handler runs wherever the main thread is, and an
    exception raised inside an import machinery callback (a module lock's weakref callback) is
    printed as "ignored" and lost, so the process would run on with its stop request consumed."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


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
    if name not in CLEAN_STOP:
        return _run(name, rest)
    for sig in STOP_SIGNALS:
        signal.signal(sig, _exit_before_start)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)  # a signal held back by `up` arrives here
    try:
        code = _run(name, rest)
    finally:
        for sig in STOP_SIGNALS:  # stopped: a second stop request during interpreter shutdown changes nothing
            signal.signal(sig, signal.SIG_IGN)
    _exit_now(code)


def _exit_now(code: int) -> NoReturn:
    """The end of a clean-stop command whose main has returned: its sessions are closed and its
    files flushed, so the interpreter's finalization has nothing left to do, yet it can hang (it
    joins the threads of Zenoh's callbacks, middleware.md section 0.1) while the stop signals are
    ignored and the node's stop deadline no longer runs. Flush the standard streams and exit."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def _run(name: str, rest: list[str]) -> int:
    from common.runtime.session import BusConnectError  # here: its imports (zenoh, cryptography) take a while
    module = importlib.import_module(COMMANDS[name][0])
    try:
        return int(module.main(rest, prog=f"clarkeflow {name}") or 0)
    except BusConnectError as e:
        print(f"clarkeflow {name}: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
