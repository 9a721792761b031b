"""Raw Zenoh ping-pong between two processes: the transport limit of the control chain.

    python -m services.tools.bench.pingpong pong --connect EP --mode peer|client
    python -m services.tools.bench.pingpong ping --connect EP --mode peer|client --count N --out FILE
    python -m services.tools.bench.pingpong sink --connect EP [--channel]    (counts what arrives)
    python -m services.tools.bench.pingpong source --connect EP --count N --rate HZ --out FILE

``pong`` echoes every payload of ``bench/ping`` on ``bench/pong`` from its subscriber callback.
``ping`` sends a 64-byte msgpack payload, waits for the echo, and repeats: back to back
(``--count``) and then paced (``--paced`` pings, one every ``--period`` s, like a 100 Hz loop).
Both use the publishers the services use (express, REAL_TIME priority, DROP congestion control)
and the default (indirect) callback subscriber. Client mode goes through the router; peer mode
uses the services' layout (peers gossip through the router and link directly).
Writes RTTs in µs as JSON to ``--out``.

``source``/``sink`` measure CPU per message instead of latency: the source publishes ``--count``
64-byte payloads at ``--rate`` Hz (the bench reads both processes' CPU from /proc); the sink's
callback only counts, or with ``--channel`` the main thread takes every sample from a Zenoh ring
channel with a blocking ``recv()``, exactly as a service's inputs do (common.runtime.inputs).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import msgpack
import zenoh

from common.runtime.session import zenoh_config
from common.wire.config import BusSettings

PING_KEY = "bench/ping"
PONG_KEY = "bench/pong"
PAYLOAD_BYTES = 64
TIMEOUT_S = 1.0


def payload(seq: int) -> bytes:
    """A msgpack map of exactly ``PAYLOAD_BYTES`` bytes carrying ``seq``."""
    base = {"seq": seq, "stamp_ns": time.time_ns(), "pad": b""}
    pad = PAYLOAD_BYTES - len(msgpack.packb(base, use_bin_type=True))
    base["pad"] = b"\0" * pad
    out = msgpack.packb(base, use_bin_type=True)
    if len(out) != PAYLOAD_BYTES:  # the bin header grows past 31 bytes of padding: not with 64 B
        raise RuntimeError(f"payload is {len(out)} bytes, wanted {PAYLOAD_BYTES}")
    return out


def publisher(session: zenoh.Session, key: str):
    return session.declare_publisher(key, priority=zenoh.Priority.REAL_TIME, express=True,
                                     congestion_control=zenoh.CongestionControl.DROP)


def handler(fn, direct: bool):
    """``fn`` as a subscriber handler: on a Python thread of its own (default) or, with ``direct``,
    on Zenoh's receive thread (``indirect=False``)."""
    return zenoh.handlers.Callback(fn, indirect=False) if direct else fn


def pong(session: zenoh.Session, stop: threading.Event, direct: bool = False) -> None:
    pub = publisher(session, PONG_KEY)
    sub = session.declare_subscriber(PING_KEY, handler(lambda s: pub.put(s.payload.to_bytes()), direct))
    stop.wait()
    sub.undeclare()
    pub.undeclare()


def ping(session: zenoh.Session, count: int, warmup: int, paced: int, period: float, direct: bool = False) -> dict:
    got = threading.Event()
    box: list[bytes] = []

    def on_pong(sample: zenoh.Sample) -> None:
        box.append(sample.payload.to_bytes())
        got.set()

    sub = session.declare_subscriber(PONG_KEY, handler(on_pong, direct))
    pub = publisher(session, PING_KEY)
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
    if not matched.wait(30.0) and not pub.matching_status.matching:
        raise RuntimeError("no pong subscriber within 30 s")
    lost = 0

    def one(seq: int) -> float | None:
        nonlocal lost
        data = payload(seq)
        box.clear()
        got.clear()
        t0 = time.perf_counter_ns()
        pub.put(data)
        if not got.wait(TIMEOUT_S):
            lost += 1
            return None
        return (time.perf_counter_ns() - t0) / 1e3

    for i in range(warmup):  # route set-up, peer links, caches
        one(i)
    lost = 0
    b2b = [r for r in (one(i) for i in range(count)) if r is not None]
    paced_rtts = []
    next_at = time.monotonic()
    for i in range(paced):
        next_at += period
        time.sleep(max(0.0, next_at - time.monotonic()))
        r = one(count + i)
        if r is not None:
            paced_rtts.append(r)
    peers = [str(z) for z in session.info.peers_zid()]
    routers = [str(z) for z in session.info.routers_zid()]
    listener.undeclare()
    sub.undeclare()
    pub.undeclare()
    return {"payload_bytes": PAYLOAD_BYTES, "rtt_us": b2b, "paced_rtt_us": paced_rtts, "paced_period_s": period,
            "lost": lost, "peers": peers, "routers": routers}


def sink(session: zenoh.Session, stop: threading.Event, channel: bool) -> None:
    """Count samples of ``bench/ping``: in a callback, or (``channel``) as a service's loop takes
    them: a Zenoh ring channel read by a blocking ``recv()`` in the main thread (common.runtime.inputs)."""
    count = [0]
    if channel:
        sub = session.declare_subscriber(PING_KEY, zenoh.handlers.RingChannel(64))
        try:
            while not stop.is_set():
                sub.recv().payload.to_bytes()
                count[0] += 1
        except (KeyboardInterrupt, zenoh.ZError):
            pass
    else:
        def on(sample: zenoh.Sample) -> None:
            sample.payload.to_bytes()
            count[0] += 1
        sub = session.declare_subscriber(PING_KEY, on)
        stop.wait()
    sub.undeclare()
    print(f"received {count[0]}", file=sys.stderr)


def source(session: zenoh.Session, count: int, rate: float, started: str | None = None) -> dict:
    """Publish ``count`` payloads at ``rate`` Hz once a subscriber matches (writes the file
    ``started`` just before the first one, so CPU can be read around the stream alone)."""
    pub = publisher(session, PING_KEY)
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda st: matched.set() if st.matching else None)
    if not matched.wait(30.0) and not pub.matching_status.matching:
        raise RuntimeError("no sink within 30 s")
    time.sleep(0.3)  # let the sink's side settle before the measured window
    data = payload(0)
    period = 1.0 / rate
    if started:
        with open(started, "w") as f:
            f.write(str(time.time_ns()))
    t0 = time.monotonic()
    next_at = t0
    for _ in range(count):
        pub.put(data)
        next_at += period
        delay = next_at - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    wall = time.monotonic() - t0
    listener.undeclare()
    pub.undeclare()
    return {"count": count, "rate_hz": rate, "wall_s": wall}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.tools.bench.pingpong", description=__doc__.splitlines()[0])
    p.add_argument("role", choices=("ping", "pong", "sink", "source"))
    p.add_argument("--connect", required=True)
    p.add_argument("--mode", choices=("peer", "client"), default="peer")
    p.add_argument("--count", type=int, default=2000)
    p.add_argument("--warmup", type=int, default=200)
    p.add_argument("--paced", type=int, default=0)
    p.add_argument("--period", type=float, default=0.01)
    p.add_argument("--direct", action="store_true", help="run callbacks on Zenoh's thread (indirect=False)")
    p.add_argument("--rate", type=float, default=2000.0, help="source: messages per second")
    p.add_argument("--channel", action="store_true", help="sink: a ring channel read by recv() in the main loop, "
                                                           "as every service receives")
    p.add_argument("--out")
    args = p.parse_args(argv)
    stop = threading.Event()
    def on_signal(*_: object) -> None:
        stop.set()
        if args.role == "sink" and args.channel:
            raise KeyboardInterrupt  # ends the blocking recv() (signals are checked every 100 ms)
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    with zenoh.open(zenoh_config(BusSettings(mode=args.mode, connect=(args.connect,)))) as session:
        if args.role == "pong":
            pong(session, stop, args.direct)
            return 0
        if args.role == "sink":
            sink(session, stop, args.channel)
            return 0
        if args.role == "source":
            result = source(session, args.count, args.rate, f"{args.out}.started" if args.out else None)
        else:
            result = ping(session, args.count, args.warmup, args.paced, args.period, args.direct)
    result["mode"] = args.mode
    result["direct"] = args.direct
    text = json.dumps(result)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    else:
        print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
