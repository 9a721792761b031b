"""Section ``lockstep``: ticks per wall second of the whole chain in lockstep, and how it scales.

Robots of 1, 2, 4, 8, 16 segments (n = 5) and of n = 3, 5, 16, 64 joints (4 segments), each a
config copy (``[robot] segments``/``n``) run with ``sim --lockstep --max-ticks N`` through
:mod:`services.tools.bench.chain`. Per robot:

- ``ticks_per_s`` over the ticks after a 10 % warm-up (from the sim's own publish times);
- ``speedup``: simulated seconds per wall second (ticks_per_s x dt);
- ``limit_ticks_per_s``: the raw-transport limit, 1 / (hops x one-way latency), with the one-way
  latency = half the peer-to-peer p50 round trip of the same run (``transport``) and **3 hops per
  tick**: sim -> encoder -> controller -> sim (the trajectory's sim -> trajectory -> controller
  runs in parallel and is shorter);
- ``limit_ratio``: limit_ticks_per_s / ticks_per_s, i.e. how many times slower than the transport
  limit the chain runs (1 = at the limit; the issue's target is <= 2);
- ``cpu_ms_per_tick``: CPU per tick summed over every process (``_by_service``: per service,
  all instances; ``_by_role``: per instance, split into the service loop, other Python threads
  and Zenoh's threads, from /proc/<pid>/task: 10 ms resolution per thread, so only the long runs
  give useful splits), which on C cores bounds ticks/s by
  ``cpu_bound_ticks_per_s`` = 1000 C / cpu_ms_per_tick whatever the latency;
- ``idle_cpu_percent_total``: CPU of all services before the first tick (heartbeats, health
  watching: the framework's background cost, which grows with the number of processes);
- ``bytes_per_tick`` / ``messages_per_tick`` on the bus (:func:`services.tools.bench.messages.tick_traffic`);
- for 4 x 5 (the demo's robot), the baseline measured in the same run: ``minimal_chain`` (ticks/s
  and CPU ms per tick of :mod:`services.tools.bench.minimal_chain`, the same 3 hops with nothing
  but msgpack and Zenoh) and ``vs_minimal`` = its ticks/s / the chain's (the issue's target: <= 1.5);
  ``minimal_chain_same_messages`` / ``vs_minimal_same_messages``: the same with the chain's other
  messages (clock, the trajectory's setpoints ``preview_ticks`` ticks per message, the controllers'
  ``command``), 17.8 puts and 13.8 deliveries per tick like the chain's with P = 5: the part of ``vs_minimal`` that is clarkeflow's code, not
  its message pattern;
- for 4 x 5, where ``perf`` can count (:mod:`services.tools.bench.instructions`; not with
  ``--quick``): ``instructions``, millions of user-space instructions per tick per role for the
  chain and both minimal chains, from three more runs with the counters on (they slow a run, so
  its ticks/s are not used), and ``vs_minimal_same_messages_instructions``, the chain's total over
  the same-messages chain's: the gap in work done, which this VM's load does not move (CPU time
  per tick moves by 15-30 % from one minute to the next).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from services.tools.bench import instructions, minimal_chain
from services.tools.bench.chain import run_chain
from services.tools.bench.messages import tick_traffic
from services.tools.bench.realtime import _split
from services.tools.bench.system import config_copy

HOPS_PER_TICK = 3
CORES = os.cpu_count() or 1
SEGMENT_SWEEP = (1, 2, 4, 8, 16)      # n = 5
N_SWEEP = (3, 5, 16, 64)              # 4 segments
QUICK_SEGMENTS = (1, 4)
QUICK_N = (5,)
FULL_TICKS = 3000
QUICK_TICKS = 60
COUNTED_TICKS = 1500


def robots(quick: bool) -> list[tuple[int, int]]:
    """(segments, n) of every run, each once (4 x 5 belongs to both sweeps)."""
    seg, ns = (QUICK_SEGMENTS, QUICK_N) if quick else (SEGMENT_SWEEP, N_SWEEP)
    out = [(k, 5) for k in seg] + [(4, n) for n in ns]
    return list(dict.fromkeys(out))


def ticks_for(segments: int, quick: bool) -> int:
    """Ticks of one run: about the same wall time for every robot size."""
    if quick:
        return QUICK_TICKS
    return max(600, FULL_TICKS * 4 // max(4, segments))


def run(quick: bool = False, rtt_us: dict | None = None, log_dir: Path | None = None) -> list[dict]:
    """The ``lockstep`` section; ``rtt_us`` = the transport section's ``rtt_peer_us``."""
    one_way_us = rtt_us["p50"] / 2 if rtt_us and rtt_us.get("p50") else None
    limit = 1e6 / (HOPS_PER_TICK * one_way_us) if one_way_us else None
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as tmp:
        base = Path(log_dir) if log_dir else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        minimal = minimal_chain.run(4, ticks_for(4, quick), base / "minimal-4")
        same = minimal_chain.run(4, ticks_for(4, quick), base / "minimal-4-same", same_messages=True)
        for segments, n in robots(quick):
            name = f"lockstep-{segments}x{n}"
            cfg = config_copy(base, name, robot={"segments": segments, "n": n})
            ticks = ticks_for(segments, quick)
            r = run_chain(cfg, base / name, lockstep=True, max_ticks=ticks, run_timeout_s=ticks * 0.25 + 120,
                          idle_s=0.5 if quick else 2.0)
            skip = r.warmup()
            tps = r.ticks_per_s(skip)
            traffic = tick_traffic(segments, n)
            cpu = r.cpu_ms_per_tick()
            rows.append({
                "segments": segments, "n": n, "ticks": len(r.pub_ns), "ticks_per_s": round(tps, 1),
                "speedup": round(tps * r.dt, 2),
                "limit_ratio": round(limit / tps, 2) if limit else None,
                "limit_ticks_per_s": round(limit, 1) if limit else None,
                "hops_per_tick": HOPS_PER_TICK, "one_way_us": one_way_us,
                "tick_ms": r.tick_period_ms(skip),
                "latency_split_ms": _split(r, skip),
                "cpu_ms_per_tick": cpu["total"],
                "cpu_bound_ticks_per_s": round(CORES * 1000.0 / cpu["total"], 1) if cpu["total"] else None,
                "cpu_ms_per_tick_by_service": r.cpu_ms_per_tick_by_service(),
                "cpu_ms_per_tick_by_role": r.cpu_by_role_ms_per_tick(),
                "cpu_ms_per_tick_by_group": r.cpu_by_group_ms_per_tick(),
                "cpu_percent_total": r.cpu_percent.get("total"),
                "idle_cpu_percent_total": r.idle_cpu_percent.get("total"),
                "messages_per_tick": traffic["messages"], "bytes_per_tick": traffic["payload_bytes"],
                "missed": r.missed,
                "nonzero_exits": {k: v for k, v in r.exit_codes.items() if v not in (0, None)},
            })
            if (segments, n) == (4, 5):
                rows[-1].update(minimal_chain=minimal, vs_minimal=round(minimal["ticks_per_s"] / tps, 2) if tps else None,
                                minimal_chain_same_messages=same,
                                vs_minimal_same_messages=round(same["ticks_per_s"] / tps, 2) if tps else None)
                if not quick:
                    rows[-1].update(counted_instructions(cfg, base / f"{name}-counted"))
    return rows


def counted_instructions(cfg: Path, log_dir: Path) -> dict:
    """``instructions`` (M per tick per role) of the chain on ``cfg`` and of both minimal chains, and
    the chain's total over the same-messages chain's; or why they could not be counted."""
    why = instructions.available()
    if why:
        return {"instructions": {"unavailable": why}}
    count = instructions.CountFromTickZero()
    r = run_chain(cfg, log_dir, lockstep=True, max_ticks=COUNTED_TICKS, run_timeout_s=COUNTED_TICKS * 3.0 + 120,
                  on_start=count)
    chain = instructions.per_tick_by_role(count.stop(), r.ticks)
    minimal = minimal_chain.run(4, COUNTED_TICKS, log_dir / "minimal", instructions=True)["minstr_per_tick"]
    same = minimal_chain.run(4, COUNTED_TICKS, log_dir / "minimal-same", same_messages=True,
                             instructions=True)["minstr_per_tick"]
    return {"instructions": {"chain": chain, "minimal_chain": minimal, "minimal_chain_same_messages": same},
            "vs_minimal_same_messages_instructions": round(chain["total"] / same["total"], 2)}
