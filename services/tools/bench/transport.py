"""Section ``transport``: raw Zenoh round trip between two processes, the limit of our chain.

Two ``services.tools.bench.pingpong`` processes and a real ``clarkeflow router`` on a free loopback port:
through the router (both sessions in client mode: every message crosses the router) and
peer-to-peer (the services' layout: peers gossip through the router and link directly). 64-byte
msgpack payloads, back to back (what lockstep pays per hop), plus a paced run at 100 Hz (what a
realtime loop pays: Zenoh and the OS are slower at low message rates, zenoh#1674).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

from services.tools.bench.system import System, summary, wait_file
from services.tools.process_cpu import cpu_seconds

FULL = {"count": 5000, "warmup": 300, "paced": 500}
QUICK = {"count": 200, "warmup": 50, "paced": 20}
STREAM = {"full": (20000, 4000.0), "quick": (2000, 4000.0)}  # messages, rate (Hz)


def measure(mode: str, log_dir: Path, count: int, warmup: int, paced: int, direct: bool = False) -> dict:
    """Ping-pong in ``mode`` (client = through the router, peer = direct links); raw RTTs in µs.

    ``direct`` runs both callbacks on Zenoh's receive thread (``indirect=False``).
    """
    tag = f"{mode}{'-direct' if direct else ''}"
    out = log_dir / f"ping-{tag}.json"
    flag = ["--direct"] if direct else []
    with System(log_dir / tag) as system:
        system.start_module("pong", "services.tools.bench.pingpong", "pong", "--connect", system.endpoint, "--mode", mode,
                            *flag)
        system.start_module("ping", "services.tools.bench.pingpong", "ping", "--connect", system.endpoint, "--mode", mode,
                            "--count", str(count), "--warmup", str(warmup), "--paced", str(paced),
                            "--out", str(out), *flag)
        ping = system.procs["ping"]
        timeout = 60.0 + count * 0.01 + paced * 0.03
        if not wait_file(out, timeout):
            raise RuntimeError(f"ping ({mode}) wrote no result: {system.tail('ping')}")
        ping.wait(10)
    return json.loads(out.read_text())


def cpu_per_message(log_dir: Path, count: int, rate: float, channel: bool) -> dict:
    """CPU µs per 64-byte message for the sender and the receiver (peer mode, /proc CPU)."""
    tag = f"stream{'-channel' if channel else ''}"
    out = log_dir / f"{tag}.json"
    with System(log_dir / tag) as system:
        sink = system.start_module("sink", "services.tools.bench.pingpong", "sink", "--connect", system.endpoint,
                                   *(["--channel"] if channel else []))
        src = system.start_module("source", "services.tools.bench.pingpong", "source", "--connect", system.endpoint,
                                  "--count", str(count), "--rate", str(rate), "--out", str(out))
        if not wait_file(Path(f"{out}.started"), 60.0, system):
            raise RuntimeError(f"source did not start: {system.tail('source')}")
        c0 = (cpu_seconds(src.pid), cpu_seconds(sink.pid))
        if not wait_file(out, 60.0 + count / rate * 3):
            raise RuntimeError(f"source wrote no result: {system.tail('source')}")
        time.sleep(0.2)  # the last messages reach the sink
        c1 = (cpu_seconds(src.pid), cpu_seconds(sink.pid))
        src.wait(10)
    r = json.loads(out.read_text())
    send = (c1[0] - c0[0]) / count * 1e6 if None not in (c0[0], c1[0]) else None
    recv = (c1[1] - c0[1]) / count * 1e6 if None not in (c0[1], c1[1]) else None
    return {"send_cpu_us": round(send, 1) if send is not None else None,
            "recv_cpu_us": round(recv, 1) if recv is not None else None, "rate_hz": r["rate_hz"], "count": count}


def run(quick: bool = False, log_dir: Path | None = None) -> dict:
    """The ``transport`` section: ``rtt_router_us``/``rtt_peer_us`` {p50, p99, ...} and paced figures."""
    params = QUICK if quick else FULL
    with tempfile.TemporaryDirectory(prefix="bench-transport-") as tmp:
        base = Path(log_dir) if log_dir else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        section: dict = {"payload_bytes": None, "method": (
            "two processes, ping-pong of a 64-byte msgpack payload, express + REAL_TIME publishers, "
            "callback subscribers; back to back after a warm-up; router = both client mode via "
            "the router, peer = peer mode with direct links (the services' layout)")}
        for mode, name in (("client", "router"), ("peer", "peer")):
            r = measure(mode, base, **params)
            section["payload_bytes"] = r["payload_bytes"]
            section[f"rtt_{name}_us"] = summary(r["rtt_us"], 1)
            section[f"rtt_{name}_paced_us"] = {**summary(r["paced_rtt_us"], 1), "period_s": r["paced_period_s"]}
            section[f"{name}_lost"] = r["lost"]
            if mode == "peer":
                section["peer_direct_links"] = len(r["peers"])
        one_way = section["rtt_peer_us"]["p50"] / 2 if section["rtt_peer_us"]["p50"] is not None else None
        section["one_way_peer_us"] = one_way
        count, rate = STREAM["quick" if quick else "full"]
        plain = cpu_per_message(base, count, rate, channel=False)
        via_channel = cpu_per_message(base, count, rate, channel=True)
        section["cpu_per_message_us"] = {
            "send": plain["send_cpu_us"], "recv_callback": plain["recv_cpu_us"],
            "recv_channel": via_channel["recv_cpu_us"], "rate_hz": rate, "count": count,
            "method": "a source publishes 64-byte payloads at rate_hz to a sink (peer mode); CPU of both from "
                      "/proc over the stream / messages. recv_callback: a Python callback only counts; "
                      "recv_channel: a ring channel read by recv() in the main thread, as every service receives"}
    return section
