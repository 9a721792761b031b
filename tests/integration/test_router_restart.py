"""The router is killed mid-run and restarted on the same port: every service reconnects, the run ends.

The services are peers: told of each other by the router's gossip they have direct links, so the
lockstep chain keeps running while the router is down (a peer without a router still reaches the
peers it already knows). What needs the router is everything that goes through it: client sessions
(the test's recorder, a remote logger) and discovery of newcomers. ``connect/retry`` in
``common.runtime.session.TRANSPORT_DEFAULTS`` (100 ms, doubling, at most 1 s) makes every session dial the router
again; the test proves it with a *fresh* client session on the restarted router that must see every
service's liveliness token, and with the run completing after the restart.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from common.wire import messages as msg
from common.runtime.node import alive_services
from common.runtime.session import zenoh_config
from common.wire.config import BusSettings
from common.wire.keys import Keys
from services.tools.demo import free_port, wait_port
from tests.integration.faults import K, FaultRun
from tests.integration.harness import DEMO_CONFIG, ROOT, planner_done, wait_until


def start_router(endpoint: str, log_path) -> subprocess.Popen:
    log = open(log_path, "a")
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--config", str(DEMO_CONFIG),
                          "--listen", endpoint], cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log,
                         stderr=subprocess.STDOUT)
    log.close()
    assert wait_port(endpoint), log_path.read_text()
    return p


@pytest.fixture
def router(tmp_path):
    """A router on a free port that the test may kill and restart: yields [endpoint, Popen]."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    state = [ep, start_router(ep, tmp_path / "router.log")]
    yield state
    p = state[1]
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def test_router_killed_and_restarted_mid_run(router, tmp_path):
    endpoint = router[0]
    with FaultRun(endpoint, tmp_path, moves=2) as run:
        run.wait_mid_move(0.3)
        wanted = {p.spec.alive_name for p in run.sup.procs}
        router[1].send_signal(signal.SIGKILL)
        router[1].wait()
        killed_at = time.monotonic()
        ticks_at_kill = len(run.rec.get("clock"))
        down_s = 1.0
        time.sleep(down_s)  # the fault's duration, not a synchronisation
        router[1] = start_router(endpoint, tmp_path / "router.log")
        restarted_at = time.monotonic()
        # a fresh client on the new router must see every service: they all reconnected
        fresh = zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))
        try:
            wait_until(lambda: wanted <= alive_services(fresh, Keys("demo"), 0.5), 20,
                       what=f"every service back on the restarted router: {sorted(wanted)}")
            reconnected_s = time.monotonic() - restarted_at
        finally:
            fresh.close()
        # the recorder (a client of the router) reconnected too and sees the run go on
        wait_until(lambda: len(run.rec.get("clock")) > ticks_at_kill + 10 or planner_done(run.rec), 20,
                   what="the recorder to see ticks after the restart")
        run.wait_done(120)
        run.check_no_crash()
        # the second move was planned (perhaps while the router was down): ask the latch for it
        replies = [r.ok for r in run.rec.session.get(run.rec.keys.plan, timeout=2.0) if r.ok is not None]
        plan = max((msg.decode(msg.Plan, r.payload.to_bytes()) for r in replies), key=lambda p: p.seq)
        assert plan.goal_seq == 2
        for k in range(K):
            sp = run.rec.get("setpoint", k)[-1]
            np.testing.assert_allclose(sp.rho, plan.segments[k].goal, atol=1e-12)
    print(f"FIGURE router restart: down {down_s} s, every service back {reconnected_s:.3f} s after the "
          f"restart ({time.monotonic() - killed_at:.1f} s wall in total)")
