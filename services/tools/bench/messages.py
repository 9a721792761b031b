"""Section ``messages``: msgpack encode/decode cost per message type, and bytes per tick.

For each type of ``common.wire.messages`` (plus the variants the chain really sends: Joints of n = 5
and n = 64, Joints with a layout), a representative message is encoded with ``messages.encode``
and decoded (and validated) with ``messages.decode``; the baseline in the same run is plain
``msgpack.packb``/``unpackb`` of the same map, i.e. what the schema layer costs on top of msgpack.

Bytes per tick count the payloads one lockstep/realtime tick puts on the bus for a robot of K
segments x n joints: K ``joints/measured`` + 1 ``clock`` (sim), K ``measured`` (encoders), K
``setpoint`` (trajectory), K ``joints/command`` + K ``command`` (controllers). Zenoh adds its own
framing per message (a few tens of bytes, not counted).
"""

from __future__ import annotations

import time

import msgpack

from common.wire import messages as msg
from common.clarke import JointLayout
from services.tools.bench.math_core import best_time

STAMP = 1_765_000_000_000_000_000  # a realistic wall-clock stamp (ns): 9 bytes on the wire


def examples(n: int = 5, K: int = 4) -> dict[str, msg.Message]:
    """One representative message per type (values like the demo's, tick 1234)."""
    lay = JointLayout.symmetric(n, 0.01)
    q = tuple((lay.decode([0.0031234567, -0.0012345678]) + 1.234e-5).tolist())
    seq, t = 1234, 12.34
    segs = tuple(msg.PlanSegment(start=(0.001 * k, -0.002 * k), goal=(0.0051234, 0.0081234 - k * 1e-3),
                                 T_own=2.345 + k) for k in range(K))
    return {
        "Tick": msg.Tick(seq=seq, t=t, stamp_ns=STAMP, dt=0.01, lockstep=True),
        "Clarke": msg.Clarke(seq=seq, t=t, stamp_ns=STAMP, rho=(0.0031234567, -0.0012345678)),
        "Setpoint": msg.Setpoint(seq=seq, t=t, stamp_ns=STAMP, rho=(0.0031234567, -0.0012345678),
                                 rho_dot=(0.00123, 0.000456), rho_ddot=(1.2e-5, -3.4e-6)),
        "Joints": msg.Joints(seq=seq, t=t, stamp_ns=STAMP, q=q),
        "Plan": msg.Plan(seq=3, t=t, stamp_ns=STAMP, t0=t, T=5.678, mode=msg.PlanMode.PAPER, segments=segs, goal_seq=3),
        "Source": msg.Source(seq=2, t=t, stamp_ns=STAMP, source=msg.SetpointSource.EXTERNAL),
        "Status": msg.Status(seq=99, t=t, stamp_ns=STAMP, service="controller", segment=2, state=msg.State.RUNNING,
                             rate_hz=100.0, missed=0, last_error="", detail={"source": msg.SetpointSource.TRAJECTORY}),
        "Error": msg.Error(seq=1, t=t, stamp_ns=STAMP, key="clarke/demo/seg/1/joints/external",
                           reason="q[3]: must be finite, got nan", input_seq=77),
    }


def variants() -> dict[str, tuple[type[msg.Message], msg.Message]]:
    ex = examples()
    out = {name: (type(m), m) for name, m in ex.items()}
    lay64 = JointLayout.symmetric(64, 0.01)
    q64 = tuple((lay64.decode([0.0031234567, -0.0012345678]) + 1.234e-5).tolist())
    out["Joints[n=64]"] = (msg.Joints, msg.Joints(seq=1234, t=12.34, stamp_ns=STAMP, q=q64))
    lay5 = JointLayout.symmetric(5, 0.01)
    j = ex["Joints"]
    out["Joints+layout"] = (msg.Joints, msg.Joints(seq=j.seq, t=j.t, stamp_ns=STAMP, q=j.q,
                                                   layout={"psi": tuple(lay5.psi.tolist()),
                                                           "d": tuple(lay5.d.tolist())}))
    return out


def tick_traffic(K: int, n: int) -> dict:
    """Messages and payload bytes one tick puts on the bus for K segments x n joints."""
    ex = examples(n, K)
    size = {name: len(msg.encode(m)) for name, m in ex.items()}
    per_tick = {"joints/measured": (K, size["Joints"]), "clock": (1, size["Tick"]),
                "measured": (K, size["Clarke"]), "setpoint": (K, size["Setpoint"]),
                "joints/command": (K, size["Joints"]), "command": (K, size["Clarke"])}
    return {"messages": sum(c for c, _ in per_tick.values()),
            "payload_bytes": sum(c * b for c, b in per_tick.values()),
            "by_key": {k: {"count": c, "bytes": b} for k, (c, b) in per_tick.items()}}


def run(quick: bool = False) -> dict:
    """The ``messages`` section: ``{type: {encode_us, decode_us, bytes, ...}}``."""
    mt = 0.002 if quick else 0.05
    out: dict = {}
    for name, (cls, m) in variants().items():
        payload = msg.encode(m)
        wire = msgpack.unpackb(payload, raw=False)
        decoded = msg.decode(cls, payload)
        if msg.encode(decoded) != payload:
            raise RuntimeError(f"{name}: decode(encode(m)) does not re-encode to the same bytes")
        out[name] = {
            "encode_us": round(best_time(lambda: msg.encode(m), mt) * 1e6, 3),
            "decode_us": round(best_time(lambda: msg.decode(cls, payload), mt) * 1e6, 3),
            "bytes": len(payload),
            "msgpack_pack_us": round(best_time(lambda: msgpack.packb(wire, use_bin_type=True), mt) * 1e6, 3),
            "msgpack_unpack_us": round(best_time(lambda: msgpack.unpackb(payload, raw=False), mt) * 1e6, 3),
        }
    return out


def chain_codec_us_per_tick(section: dict, K: int = 4) -> float:
    """Encode + decode µs one tick costs the whole chain (K segments, n = 5), from ``section``.

    Per tick: the sim encodes K Joints + 1 Tick and decodes K Joints; each encoder decodes a Joints
    and encodes a Clarke; each controller decodes a Clarke, a Setpoint and a Tick and encodes a
    Joints and a Clarke; the trajectory decodes a Tick and encodes K Setpoints; the planner decodes
    a Tick.
    """
    e = {k: v["encode_us"] for k, v in section.items()}
    d = {k: v["decode_us"] for k, v in section.items()}
    sim = K * e["Joints"] + e["Tick"] + K * d["Joints"]
    enc = K * (d["Joints"] + e["Clarke"])
    ctl = K * (d["Clarke"] + d["Setpoint"] + d["Tick"] + e["Joints"] + e["Clarke"])
    traj = d["Tick"] + K * e["Setpoint"]
    return round(sim + enc + ctl + traj + d["Tick"], 1)


if __name__ == "__main__":
    import json
    t0 = time.perf_counter()
    sec = run(quick=False)
    print(json.dumps(sec, indent=1))
    print("chain codec us/tick:", chain_codec_us_per_tick(sec), f"({time.perf_counter() - t0:.1f} s)")
