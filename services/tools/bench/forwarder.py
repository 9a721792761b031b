"""CPU per message of one forwarding service, against the minimal chain's forwarder (a developer tool).

    python -m services.tools.bench.forwarder [--round-trips 3000] VARIANT [VARIANT ...]

A driver session sends ``joints/measured`` of segment 0 and waits for the ``measured`` it causes,
``--round-trips`` times back to back after a warm-up, while one forwarder runs alone on its own
router: ``minimal`` (the minimal chain's encoder, :mod:`services.tools.bench.minimal_chain`) or the
real encoder service with the patches of :mod:`services.tools.bench.experiment` (``base`` = none;
``a+b`` combines; ``bare-encoder`` with ``BARE_STEPS`` in the environment bisects its per-message
code). Per variant it prints the round trip and the CPU of the forwarder (``/proc``, µs per round
trip = one message in and one out). Variants run in the order given: alternate them (``minimal base
minimal base``) to see the spread of the machine.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import zenoh

from common.runtime.session import zenoh_config
from common.wire.config import BusSettings, load_config
from common.wire.keys import Keys
from services.tools.bench.experiment import ENV
from services.tools.bench.minimal_chain import ROOT_KEY
from services.tools.process_cpu import CpuMeter
from services.tools.bench.system import System, config_copy

WARMUP = 200


def drive(system: System, in_key: str, out_key: str, round_trips: int) -> tuple[float, dict[str, float]]:
    """Round trips through the forwarder: (mean round trip µs, CPU µs per round trip per process)."""
    session = zenoh.open(zenoh_config(BusSettings(mode="peer", connect=(system.endpoint,))))
    try:
        sub = session.declare_subscriber(out_key, zenoh.handlers.FifoChannel(64))
        pub = session.declare_publisher(in_key, express=True, priority=zenoh.Priority.REAL_TIME)
        time.sleep(2.0)  # the direct link to the forwarder

        def once(seq: int) -> None:
            pub.put(msgpack.packb({"v": 1, "seq": seq, "t": seq * 0.01, "stamp_ns": time.time_ns(), "q": [0.0] * 5}))
            while msgpack.unpackb(sub.recv().payload.to_bytes())["seq"] != seq:
                pass

        for seq in range(WARMUP):
            once(seq)
        meter = CpuMeter(system.pids())
        meter.start()
        t0 = time.perf_counter()
        for seq in range(WARMUP, WARMUP + round_trips):
            once(seq)
        wall = time.perf_counter() - t0
        meter.stop()
        return 1e6 * wall / round_trips, {k: round(1e6 * v / round_trips, 1) for k, v in meter.seconds.items()}
    finally:
        session.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.tools.bench.forwarder", description=__doc__.splitlines()[0])
    p.add_argument("variants", nargs="+", help="minimal, base, or experiment patches (a+b)")
    p.add_argument("--round-trips", type=int, default=3000)
    args = p.parse_args(argv)
    out = Path(tempfile.mkdtemp(prefix="bench-forwarder-"))
    cfg = config_copy(out, "forwarder", robot={"segments": 1, "n": 5})
    keys = Keys(load_config(cfg).robot.name)
    for i, variant in enumerate(args.variants):
        with System(out / f"{i}-{variant}", cfg) as system:
            if variant == "minimal":
                system.start_module("forwarder", "services.tools.bench.minimal_chain", "encoder",
                                    "--connect", system.endpoint, "--segment", "0")
                time.sleep(3.0)
                keys_io = (f"{ROOT_KEY}/0/joints", f"{ROOT_KEY}/0/measured")
            else:
                patches = ",".join(p for p in variant.split("+") if p != "base")
                system.start_service("encoder", segment=0, module="services.tools.bench.experiment",
                                     env={ENV: patches})
                system.wait_alive({"encoder/0"}, timeout=60.0)
                time.sleep(1.0)
                keys_io = (keys.joints_measured(0), keys.measured(0))
            rtt, cpu = drive(system, *keys_io, args.round_trips)
            cpu.pop("router", None)
            print(f"{variant:24s} round trip {rtt:7.1f} µs   forwarder CPU {next(iter(cpu.values()), 0.0):6.1f} µs "
                  f"per message in and out", flush=True)
            system.stop_all()
    return 0


if __name__ == "__main__":
    sys.exit(main())
