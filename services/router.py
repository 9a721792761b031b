"""``clarkeflow router``: an embedded Zenoh router (eclipse-zenoh in router mode).

It forwards pub/sub, queries and liveliness between the services' sessions, and gossips the
peers' locators so that peers on one host link directly. Where the control chain's traffic passes
through the router (secure mode and client mode: every service is the router's client), run it
with ``--realtime`` so that it relays at the chain's real-time priority. On several machines use ``zenohd``
with ``deploy/zenoh-router.json5`` or this command with ``--connect`` to the other routers.

SIGINT/SIGTERM close the session and exit 0; a close that hangs ends at the stop deadline of every
service (:data:`~common.runtime.stop_deadline.STOP_DEADLINE_S`, exit 0, each thread's stack on stderr).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import zenoh

from common.runtime.scheduling import Scheduling, apply_scheduling
from common.runtime.session import zenoh_config
from common.runtime.stop_deadline import STOP_DEADLINE_S, STOP_SIGNALS, StopDeadline, dump_stacks_on_signal
from common.runtime.tls import SecureConfigError
from common.wire.config import BusSettings
from common.wire.config import ConfigError, default_config_path, load_config


WAIT_BEFORE_DROP_KEY = "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
ROUTER_WAIT_BEFORE_DROP_US = 20_000
"""How long the router waits for room in a link's queue before dropping a sample (µs; Zenoh's
default is 1000). On one machine the services link directly, so the router carries only observers
(recorders, viewers, clients) and other machines' traffic: a client that stalls for a few ms on a
loaded core then loses nothing, and nobody's control loop waits on it."""


def check_secure_router(conf: zenoh.Config) -> tuple[str, ...]:
    """A secure router listens on TLS only, requires client certificates and enforces access
    control; returns its listen endpoints or raises :class:`SecureConfigError` saying what is off."""
    listen = tuple(json.loads(conf.get_json("listen/endpoints")) or ())
    plain = [e for e in listen if not e.startswith("tls/")]
    if plain or not listen:
        raise SecureConfigError(f"a secure router listens on tls/ endpoints only, got {list(listen)}")
    if json.loads(conf.get_json("transport/link/tls/enable_mtls")) is not True:
        raise SecureConfigError("a secure router requires client certificates (transport/link/tls/enable_mtls)")
    acl = json.loads(conf.get_json("access_control"))
    if not acl.get("enabled") or acl.get("default_permission") != "deny":
        raise SecureConfigError("a secure router enforces default-deny access control (access_control)")
    return listen


def main(argv: list[str], prog: str = "clarkeflow router") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(default_config_path()), help="system configuration TOML")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on (repeatable; default [zenoh] router_listen)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="other routers (repeatable)")
    p.add_argument("--zenoh-config", metavar="JSON5", help="Zenoh config file; flags override it")
    p.add_argument("--robot", help="ignored (accepted like every service)")
    p.add_argument("--realtime", action="store_true",
                   help="run at the control chain's [realtime] scheduling (SCHED_FIFO by default): for a router "
                        "that relays the chain itself (secure mode, client mode), not only observers")
    p.add_argument("--secure", metavar="DIR",
                   help="secure mode: DIR/router.json5 (mTLS, access control; clarkeflow secure init) with the "
                        "TLS files of DIR; tcp/ endpoints become tls/")
    args = p.parse_args(argv)
    try:
        config = load_config(args.config)
    except ConfigError as e:
        p.exit(2, f"{prog}: {e}\n")
    listen = tuple(args.listen or config.zenoh.router_listen)
    explicit = {"mode"} | {name for name in ("connect", "listen") if getattr(args, name)}
    settings = BusSettings(mode="router", connect=tuple(args.connect or ()), listen=listen,
                           config_file=args.zenoh_config, explicit=frozenset(explicit), secure_dir=args.secure)
    stop = threading.Event()
    for sig in STOP_SIGNALS:
        signal.signal(sig, lambda *_: stop.set())
    StopDeadline(STOP_DEADLINE_S, "router")  # a close that hangs still ends (exit 0), as every service's
    dump_stacks_on_signal()
    try:
        conf = zenoh_config(settings)
        if args.secure:
            listen = check_secure_router(conf)
    except SecureConfigError as e:
        p.exit(2, f"{prog}: {e}\n")
    if not args.zenoh_config:
        conf.insert_json5(WAIT_BEFORE_DROP_KEY, str(ROUTER_WAIT_BEFORE_DROP_US))
    if args.realtime:  # before the session: Zenoh's threads inherit it
        outcome = apply_scheduling(Scheduling.from_config(config, "chain"))
        if outcome.warning:
            print(f"[router] {outcome.warning}", file=sys.stderr, flush=True)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        print(f"[router] cannot open router on {list(listen)}: {e}", file=sys.stderr)
        return 1
    try:
        print(f"[router] listening on {', '.join(listen)} (zid {session.info.zid()})", file=sys.stderr, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0
