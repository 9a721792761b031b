"""Observers' transport: small batches, so that a deep receive queue does not pin large buffers.

A queued Zenoh sample keeps the receive batch buffer it arrived in alive. The test queues express
samples (as the chain publishes them) in an undrained FIFO channel of a real session linked to a
publisher's session over loopback TCP, in a fresh process per variant, and compares the resident
memory each queued sample costs with Zenoh's defaults and with :data:`OBSERVER_TRANSPORT`.
"""

import json
import subprocess
import sys
import textwrap

from common.runtime.session import OBSERVER_TRANSPORT, TRANSPORT_DEFAULTS, zenoh_config
from common.wire.config import BusSettings
from services.tools.demo import free_port

PROBE = textwrap.dedent('''
    import json, os, sys, time, zenoh
    from common.runtime.session import OBSERVER_TRANSPORT, zenoh_config
    from common.wire.config import BusSettings
    from services.tools.bench.soak import rss_mib

    port, observer = int(sys.argv[1]), sys.argv[2] == "observer"
    ep = f"tcp/127.0.0.1:{port}"
    pub_session = zenoh.open(zenoh_config(BusSettings(mode="peer", connect=(), listen=(ep,))))
    sub_session = zenoh.open(zenoh_config(BusSettings(mode="peer", connect=(ep,), listen=()),
                                          OBSERVER_TRANSPORT if observer else None))
    sub = sub_session.declare_subscriber("probe/x", zenoh.handlers.FifoChannel(100000))
    pub = pub_session.declare_publisher("probe/x", express=True, priority=zenoh.Priority.REAL_TIME)
    time.sleep(1.0)
    before = rss_mib(os.getpid())
    for i in range(12000):
        pub.put(b"x" * 120)
        if i % 100 == 0:
            time.sleep(0.002)
    time.sleep(1.0)
    after = rss_mib(os.getpid())
    queued = 0
    while sub.try_recv() is not None:
        queued += 1
    print(json.dumps({"queued": queued, "kib": 1024 * (after - before)}))
    sub.undeclare(); pub.undeclare(); sub_session.close(); pub_session.close()
''')


def kib_per_queued_sample(variant: str) -> float:
    out = subprocess.run([sys.executable, "-c", PROBE, str(free_port()), variant], capture_output=True,
                         text=True, timeout=60, check=True).stdout
    r = json.loads(out.strip().splitlines()[-1])
    assert r["queued"] > 5000, r  # most samples queued (express puts may drop a few)
    return r["kib"] / r["queued"]


def test_observer_config_sets_small_batches_and_a_file_still_wins(tmp_path):
    plain = zenoh_config(BusSettings(mode="peer"))
    observer = zenoh_config(BusSettings(mode="peer"), OBSERVER_TRANSPORT)
    key = "transport/link/tx/batch_size"
    assert key not in TRANSPORT_DEFAULTS
    assert json.loads(observer.get_json(key)) == 2048 != json.loads(plain.get_json(key))
    f = tmp_path / "z.json5"
    f.write_text("{ transport: { link: { tx: { batch_size: 4096 } } } }")
    assert json.loads(zenoh_config(BusSettings(mode="peer", config_file=str(f)), OBSERVER_TRANSPORT).get_json(key)) == 4096


def test_a_queued_sample_costs_less_memory_on_an_observer_session():
    default = kib_per_queued_sample("default")
    observer = kib_per_queued_sample("observer")
    print(f"resident memory per queued express sample: default {default:.1f} KiB, observer {observer:.1f} KiB")
    assert observer < default / 2, (default, observer)
