"""common.runtime.health.PeerHealth on two real Zenoh sessions (no router): dead, frozen, resumed, stopped."""

from __future__ import annotations

import time

import msgpack
import pytest
import zenoh

from common.runtime.node import wait_for
from common.runtime.session import zenoh_config
from common.wire.config import BusSettings
from common.wire.keys import Keys
from common.wire.messages import State
from common.runtime.health import PeerHealth
from services.tools.demo import free_port

ROOT = Keys("healthtest").root


@pytest.fixture
def pair():
    """A watcher session listening on a free port and a peer session connected to it."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = zenoh.open(zenoh_config(BusSettings(mode="peer", connect=(), listen=(ep,))))
    b = zenoh.open(zenoh_config(BusSettings(mode="peer", connect=(ep,), listen=())))
    yield a, b
    b.close()
    a.close()


def status(state: State) -> bytes:
    return msgpack.packb({"v": 1, "seq": 1, "t": 0.0, "service": "x", "segment": None, "state": state})


def test_dead_frozen_resumed_restarted(pair):
    a, b = pair
    events = []
    health = PeerHealth(a, ROOT, self_name="me", timeout_s=0.3, on_change=events.append)
    try:
        own = a.liveliness().declare_token(f"{ROOT}/@alive/me")  # ignored: it is the watcher itself
        token = b.liveliness().declare_token(f"{ROOT}/@alive/controller/1")
        assert wait_for(lambda: health.alive() == ["controller/1"], 5.0), health.alive()
        pub = b.declare_publisher(f"{ROOT}/@status/controller/1")
        # a beating peer is never frozen
        for _ in range(10):
            pub.put(status(State.RUNNING))
            silent_from = time.monotonic()
            time.sleep(0.05)
        assert health.frozen() == []
        # silence: frozen after the timeout, not before; the latency is reported
        assert wait_for(lambda: health.frozen() == ["controller/1"], 2.0)
        detected = time.monotonic() - silent_from
        assert 0.29 <= detected < 0.3 + 0.2, detected
        frozen = [e for e in events if e.kind == "frozen"]
        assert len(frozen) == 1 and 0.3 < frozen[0].silent_s < 0.4
        # a heartbeat again: resumed
        pub.put(status(State.RUNNING))
        assert wait_for(lambda: health.frozen() == [], 2.0)
        assert events[-1].kind == "resumed"
        # token lost without a clean stop: dead, at once
        t0 = time.monotonic()
        token.undeclare()
        assert wait_for(lambda: health.dead() == ["controller/1"], 2.0, poll=0.002)
        assert time.monotonic() - t0 < 0.2
        assert events[-1].kind == "dead"
        # back: restarted, no longer dead
        token = b.liveliness().declare_token(f"{ROOT}/@alive/controller/1")
        assert wait_for(lambda: health.dead() == [] and health.alive() == ["controller/1"], 2.0)
        assert events[-1].kind == "restarted"
        # a clean stop (final Status "stopped", then the token goes) is not a death
        pub.put(status(State.STOPPED))
        time.sleep(0.05)
        token.undeclare()
        assert wait_for(lambda: events[-1].kind == "stopped", 2.0), events[-1]
        assert health.dead() == []
        assert "me" not in {e.peer for e in events}
        d = health.detail()
        assert d["timeout_s"] == 0.3 and d["events"][-1]["kind"] == "stopped"
        own.undeclare()
        pub.undeclare()
    finally:
        health.close()
        health.close()  # idempotent


def test_check_is_pure_on_time(pair):
    a, _ = pair
    health = PeerHealth(a, ROOT, timeout_s=10.0)
    try:
        tok = a.liveliness().declare_token(f"{ROOT}/@alive/sim")
        assert wait_for(lambda: health.alive() == ["sim"], 5.0)
        now = time.monotonic()
        # the checker sleeps until the peer's deadline (its token's arrival + the timeout), no polling
        assert now - 5.0 < health.next_deadline(now) - 10.0 <= now
        assert health.check(now + 5.0) == []
        found = health.check(now + 10.5)
        assert [e.peer for e in found] == ["sim"] and found[0].silent_s > 10.0
        assert health.check(now + 20.0) == []  # reported once
        assert health.next_deadline(now + 20.0) == now + 30.0  # nobody due: one timeout ahead
        assert 5.0 <= health.silent_s("sim", now + 5.0) < 6.0  # counted from the token (no Status yet)
        assert health.silent_s("planner") is None  # never seen
        tok.undeclare()
        assert wait_for(lambda: health.silent_s("sim") is None, 5.0)  # token gone: nothing to time
    finally:
        health.close()


def test_rejects_bad_timeout(pair):
    with pytest.raises(ValueError, match="timeout_s"):
        PeerHealth(pair[0], ROOT, timeout_s=0.0)
