"""Section ``secure``: what secure mode costs, against plain mode in the same run.

Three variants of the same chain (:mod:`services.tools.bench.chain`), run back to back:

- ``plain``: the default, services as peers that link directly (the router brokers discovery);
- ``client``: plain TCP, every service a client through the router (secure mode's topology
  without TLS and access control: what routing every message through the router costs);
- ``secure``: ``--secure DIR``, clients over mutual TLS through a router enforcing the access
  control of ``DIR/router.json5`` (a keystore written for the run by ``clarkeflow secure init``).

Per variant: realtime at 100 Hz with 4 segments (tick latency p50/p99/max, missed deadlines, CPU)
and lockstep ticks per second (4 x 5). ``vs_plain`` gives each figure over the plain one.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from common.wire.config import load_config
from services.tools.bench.chain import run_chain
from services.tools.bench.system import config_copy, summary
from services.tools.secure import init

RATE_HZ = 100
SEGMENTS = 4
FULL_S = 30.0
QUICK_S = 1.5
LOCKSTEP_TICKS = (40, 1500)
"""(quick, full) ticks of the lockstep run."""
VARIANTS = ("plain", "client", "secure")


def _ms(stats: dict) -> dict:
    return {k: (round(v / 1e3, 3) if isinstance(v, float) else v) for k, v in stats.items()}


def _ratio(a: float | None, b: float | None) -> float | None:
    return round(a / b, 2) if a is not None and b else None


def run(quick: bool = False, rtt_us: dict | None = None, log_dir: Path | None = None) -> list[dict]:
    """The ``secure`` section: one row per variant (``rtt_us`` unused, accepted like the other chain sections)."""
    seconds = QUICK_S if quick else FULL_S
    ticks_ls = LOCKSTEP_TICKS[0] if quick else LOCKSTEP_TICKS[1]
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-secure-") as tmp:
        base = Path(log_dir) if log_dir else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        cfg = config_copy(base, "secure", robot={"segments": SEGMENTS}, sim={"dt": 1.0 / RATE_HZ})
        keystore = Path(tmp) / "keys"
        init(keystore, load_config(cfg), ["localhost", "127.0.0.1"])
        for variant in VARIANTS:
            opts = {"secure_dir": keystore if variant == "secure" else None,
                    "service_args": ("--mode", "client") if variant == "client" else ()}
            ticks = int(round(seconds * RATE_HZ))
            rt = run_chain(cfg, base / f"{variant}-rt", lockstep=False, max_ticks=ticks,
                           run_timeout_s=seconds * 3 + 60, **opts)
            tick_lat, incomplete = rt.tick_latency_us(1)
            ls = run_chain(cfg, base / f"{variant}-ls", lockstep=True, max_ticks=ticks_ls,
                           run_timeout_s=ticks_ls * 0.25 + 120, **opts)
            rows.append({
                "variant": variant, "rate_hz": RATE_HZ, "segments": SEGMENTS, "ticks": len(rt.pub_ns),
                "missed": rt.missed,
                "missed_ticks": incomplete + sum(1 for lat in tick_lat if lat > 1e6 / RATE_HZ),
                "latency_ms": _ms(summary(tick_lat, 1)),
                "cpu_percent_total": rt.cpu_percent.get("total"),
                "cpu_percent": rt.cpu_percent,
                "lockstep_ticks_per_s": round(ls.ticks_per_s(ls.warmup()), 1),
                "nonzero_exits": {k: v for k, v in {**rt.exit_codes, **ls.exit_codes}.items() if v not in (0, None)},
            })
    plain = rows[0]
    for r in rows:
        r["vs_plain"] = {"latency_p50": _ratio(r["latency_ms"]["p50"], plain["latency_ms"]["p50"]),
                         "latency_p99": _ratio(r["latency_ms"]["p99"], plain["latency_ms"]["p99"]),
                         "lockstep_ticks_per_s": _ratio(r["lockstep_ticks_per_s"], plain["lockstep_ticks_per_s"]),
                         "cpu_percent_total": _ratio(r["cpu_percent_total"], plain["cpu_percent_total"])}
    return rows
