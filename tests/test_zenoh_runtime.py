"""Zenoh's runtimes in a clarkeflow process: receiving and accepting on the network runtime's one
worker thread unless ``$ZENOH_RUNTIME`` says otherwise.

Each variant runs in a fresh process (Zenoh reads ``$ZENOH_RUNTIME`` once, when the process opens
its first session) with two sessions linked over loopback TCP (one listens, one connects: both the
accept and the connect path), and lists the process's Zenoh runtime threads by name (``rx-<i>``,
``acc-<i>``, ``net-<i>``).
"""

import json
import os
import subprocess
import sys
import textwrap

from common.runtime.session import RUNTIME
from services.tools.demo import free_port

PROBE = textwrap.dedent('''
    import json, os, sys, time, zenoh
    from common.runtime.session import zenoh_config
    from common.wire.config import BusSettings

    ep = f"tcp/127.0.0.1:{sys.argv[1]}"
    a = zenoh.open(zenoh_config(BusSettings(mode="peer", connect=(), listen=(ep,))))
    b = zenoh.open(zenoh_config(BusSettings(mode="peer", connect=(ep,), listen=())))
    sub = b.declare_subscriber("probe/x", zenoh.handlers.FifoChannel(100))
    pub = a.declare_publisher("probe/x")
    deadline = time.monotonic() + 10.0
    while sub.try_recv() is None and time.monotonic() < deadline:  # the link carries samples
        pub.put(b"x")
        time.sleep(0.05)
    names = [open(f"/proc/self/task/{t}/comm").read().strip() for t in os.listdir("/proc/self/task")]
    print(json.dumps({p: sorted(n for n in names if n.startswith(p + "-")) for p in ("rx", "acc", "net")}
                     | {"env": os.environ.get("ZENOH_RUNTIME")}))
    sub.undeclare(); pub.undeclare(); b.close(); a.close()
''')


def probe(env_runtime: str | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if env_runtime is not None:
        env["ZENOH_RUNTIME"] = env_runtime
    out = subprocess.run([sys.executable, "-c", PROBE, str(free_port())], capture_output=True, text=True,
                         timeout=60, check=True, env=env).stdout
    return json.loads(out.strip().splitlines()[-1])


def test_samples_are_received_on_the_network_runtime_by_default():
    r = probe(None)
    assert r["env"] == RUNTIME
    assert r["rx"] == [] and r["acc"] == [], r  # handed over: no receive or accept runtime of their own
    assert "net-0" in r["net"], r


def test_the_environment_wins():
    r = probe("(rx: (worker_threads: 3))")
    assert r["env"] == "(rx: (worker_threads: 3))"
    assert r["rx"] == ["rx-0", "rx-1", "rx-2"], r
    assert "acc-0" in r["acc"], r  # its own runtime again (acc-1...: its blocking threads)
