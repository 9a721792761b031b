"""The Zenoh configuration of a service's session, from :class:`~common.wire.config.BusSettings`."""

from __future__ import annotations

import json

import zenoh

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


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """Build the Zenoh config; multicast scouting is off unless a config file turns it on.

    Precedence for mode and endpoints: command-line flags (``settings.explicit``), then the Zenoh
    config file (``--zenoh-config`` or ``$ZENOH_CONFIG``), then the TOML values in ``settings``.
    """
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
    for key, value in TRANSPORT_DEFAULTS.items():
        if not file or conf.get_json(key) == unset.get_json(key):
            conf.insert_json5(key, value)
    return conf
