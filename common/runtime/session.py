"""The Zenoh configuration of a service's session, from :class:`~common.wire.config.BusSettings`."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import zenoh

from common.runtime.tls import (ROUTER_CONFIG_FILE, SecureConfigError, client_tls_settings, router_tls_settings,
                                secure_endpoint)
from common.wire.config import BusSettings

TRANSPORT_DEFAULTS = {
    # Zenoh's default tx queue holds 2 batches per priority and drops a message after waiting 1 ms
    # for room (CongestionControl.DROP). Express real-time messages are one batch each, so on two
    # loaded cores a lockstep burst lost ticks on the way to the logger. 16 batches (Zenoh's maximum)
    # absorb the bursts; the 1 ms bound on how long a publisher may block stays.
    "transport/link/tx/queue/size": json.dumps({p: 16 for p in (
        "control", "real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low",
        "background")}),
    # Reconnect quickly after the router restarts (peers and clients retry their connect endpoints).
    "connect/retry": json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}),
}
"""Transport settings applied unless a Zenoh config file sets them (README, "Faults and recovery")."""

OBSERVER_TRANSPORT = {
    # A received sample keeps the link's whole receive batch buffer alive until the application takes
    # it: while an observer that subscribes to everything (logger, recorder) falls behind, each queued
    # express sample held 8.4 KiB with Zenoh's default batch size, 2.3 KiB with 2 KiB batches
    # (tests/test_observer_transport.py; a logger slowed down grew by 1.9 GB, now 254 MB, per minute).
    # The batch size of a link is the smaller of its two ends', so this changes the observer's links
    # only; larger messages are fragmented and reassembled by Zenoh.
    "transport/link/tx/batch_size": "2048",
}
"""Transport settings of observers with deep receive queues (README, "Viewing a run in Rerun", soaks)."""

RUNTIME = "(rx: (handover: net), acc: (handover: net))"
"""Zenoh's runtimes in every clarkeflow process unless ``$ZENOH_RUNTIME`` sets them (Zenoh reads it
when the process opens its first session): the receive and accept runtimes handed over to the
network runtime (one worker thread). A link's socket is registered with the reactor of the runtime
that opened or accepted it (net or acc), while Zenoh reads it in a task of the receive runtime: with
separate runtimes every sample woke two threads, the reactor's and the receive worker's (1.2-1.4 and
1.2-1.3 wake-ups per tick in every chain process at 100 Hz, counted). On one runtime the thread
that sees the socket ready reads it. The realtime chain took 0.94x the CPU per tick, Zenoh's
threads 0.78-0.88x in every role, the lockstep chain 0.95x at the same rate
(docs/realtime-chain.md, twentieth session). Before it (sixteenth session): the receive runtime
with one worker instead of Zenoh's two, 0.95-0.97x."""


def zenoh_config(settings: BusSettings, transport: dict[str, str] | None = None) -> zenoh.Config:
    """Build the Zenoh config; multicast scouting is off unless a config file turns it on.
    ``transport`` adds to :data:`TRANSPORT_DEFAULTS` (e.g. :data:`OBSERVER_TRANSPORT`), with the same
    precedence.

    Precedence for mode and endpoints: command-line flags (``settings.explicit``), then the Zenoh
    config file (``--zenoh-config`` or ``$ZENOH_CONFIG``), then the TOML values in ``settings``.
    In secure mode (``settings.secure_dir``) see :func:`secure_settings` first.
    Also sets ``$ZENOH_RUNTIME`` to :data:`RUNTIME` unless the environment sets it.
    """
    os.environ.setdefault("ZENOH_RUNTIME", RUNTIME)
    if settings.secure_dir:
        settings = secure_settings(settings)
    file = settings.config_file
    conf = zenoh.Config.from_file(file) if file else zenoh.Config()
    if not file or conf.get_json("scouting/multicast/enabled") in ("null", None):
        conf.insert_json5("scouting/multicast/enabled", "false")
    unset = zenoh.Config()

    def ours(name: str, key: str) -> bool:
        return not file or name in settings.explicit or conf.get_json(key) == unset.get_json(key)

    if ours("mode", "mode"):
        conf.insert_json5("mode", json.dumps(settings.mode))
    if settings.connect and ours("connect", "connect/endpoints"):
        conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.listen and ours("listen", "listen/endpoints"):
        conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    elif settings.mode == "peer" and not settings.config_file:
        # rmw_zenoh layout: peers listen on an ephemeral loopback port and, told of each other by the
        # router's gossip, link directly; the router then only brokers discovery.
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    for key, value in {**TRANSPORT_DEFAULTS, **(transport or {})}.items():
        if not file or conf.get_json(key) == unset.get_json(key):
            conf.insert_json5(key, value)
    if settings.secure_dir:
        tls = (router_tls_settings(settings.secure_dir) if settings.mode == "router"
               else client_tls_settings(settings.secure_dir, settings.identity or ""))
        for key, value in tls.items():
            conf.insert_json5(key, json.dumps(value))
    return conf


def secure_settings(settings: BusSettings) -> BusSettings:
    """The bus settings of secure mode: a client over TLS (or a router on its keystore's config).

    Peer-to-peer links would bypass the router's access control, so a service is always a client
    (``--mode peer`` is an error) and listens nowhere; every ``tcp/`` endpoint becomes ``tls/`` at
    the same host and port. A router reads ``DIR/router.json5`` unless ``--zenoh-config`` names
    another file, and listens on TLS endpoints only. Raises :class:`SecureConfigError`.
    """
    d = settings.secure_dir
    router = settings.mode == "router"
    if not router and "mode" in settings.explicit and settings.mode != "client":
        raise SecureConfigError(f"--mode {settings.mode} with --secure: secure mode is client mode through "
                                f"routers (peer-to-peer links bypass the router's access control)")
    if not router and settings.listen and "listen" in settings.explicit:
        raise SecureConfigError("--listen with --secure: a secure client listens nowhere (only routers do)")
    if not router and not settings.identity:
        raise SecureConfigError("--secure needs an identity (--identity NAME)")
    config_file = settings.config_file
    if router and not config_file:
        config_file = str(Path(d) / ROUTER_CONFIG_FILE)
        if not Path(config_file).is_file():
            raise SecureConfigError(f"--secure {d}: no {ROUTER_CONFIG_FILE} there (create it with "
                                    f"`clarkeflow secure init {d}`)")
    return replace(settings, mode="client" if not router else "router",
                   connect=tuple(secure_endpoint(e) for e in settings.connect),
                   listen=tuple(secure_endpoint(e) for e in settings.listen) if router else (),
                   config_file=config_file, explicit=settings.explicit | {"mode"})


class BusConnectError(RuntimeError):
    """A session that could not be opened; the message says where it tried to go and as whom."""


def open_session(settings: BusSettings, transport: dict[str, str] | None = None) -> zenoh.Session:
    """``zenoh.open(zenoh_config(settings, transport))``, with a clear :class:`BusConnectError` when it fails.

    A client (so every secure session) fails at once when no router accepts it: in secure mode
    because the router is not there, or one of the two refused the other's certificate (a router
    of another keystore, a certificate re-issued since).
    """
    conf = zenoh_config(settings, transport)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        where = ", ".join(json.loads(conf.get_json("connect/endpoints")) or ["(no endpoint)"])
        if settings.secure_dir:
            raise BusConnectError(
                f"cannot connect to {where} as {settings.identity!r} (keystore {settings.secure_dir}): no router "
                f"there, or the TLS handshake failed (is the router running with this keystore's router.json5, "
                f"the same CA?)") from e
        raise BusConnectError(f"cannot open a {settings.mode} session to {where}: {e}") from e
