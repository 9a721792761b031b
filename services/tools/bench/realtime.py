"""Section ``realtime``: the control loop on wall time: 4 segments at 100 Hz (60 s), 250 Hz and 500 Hz
(30 s each), and 1 segment at 1 kHz (30 s).

The whole chain runs as real processes (:mod:`services.tools.bench.chain`); the sim is the real one with
a probe in its own process (:mod:`services.tools.bench.sim_probe`). Figures per rate:

- ``latency_ms``: per tick (from tick 1; tick 0 is the start handshake), measured joints published (just before the sim stamps and puts
  ``joints/measured``) -> the last of the K joint commands of that tick taken in by the sim's
  loop. ``command_latency_ms`` gives the same per command, ``arrival_latency_ms`` per command up
  to the moment the sim's loop took it from Zenoh (before decoding); ``latency_split_ms`` splits that per
  command at the controller's publish (its ``stamp_ns``): sim -> encoder -> controller publish
  (two hops and two services' work) and controller -> sim (one hop);
- ``missed``: the sim's own missed-deadline count (segment-ticks whose command had not arrived by
  the next tick; the sim held the last command), ``missed_ticks`` the ticks with any such segment;
  ``steal_by_tick`` the sim's count of them with host steal around them, against all ticks
  (:class:`common.runtime.steal.StealWindows`; None where the steal is unknown);
- ``cpu_percent``: per process from /proc/<pid>/stat over the ticking window (100 = one core);
- ``latency_over_rtt``: p50 tick latency over the raw peer-to-peer p50 round trip of the same run
  (``transport``), ``latency_over_rtt_p99`` the same for p99;
- ``minimal_chain_same_messages`` (the runs at :data:`BASELINE_RATES`): the baseline of the row, run
  right after it for as long: :mod:`services.tools.bench.minimal_chain` with clarkeflow's messages
  per tick (17.8 puts, 13.8 deliveries for 4 segments with ``preview_ticks`` = 5), on wall time at the same rate and under
  ``SCHED_FIFO`` like the chain, its missed commands, tick latency and CPU (all its processes, %
  of one core) measured the same way; what the transport and Python's hand-offs cost on this
  machine at that moment with no validation, control or planning. ``chain_cpu_vs_minimal``: the
  chain's CPU over the baseline's.

Every run uses a config copy with ``[sim] dt`` = 1 / rate and ``[controller] setpoint_wait_s``
scaled with dt (0.4 dt up to 4 ms: at 500 Hz 4 ms would exceed the 2 ms deadline by itself).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from services.tools.bench import minimal_chain
from services.tools.bench.chain import run_chain
from services.tools.bench.system import config_copy, summary
from services.tools.process_cpu import budget_groups

RUNS = ((100, 4, 60.0), (250, 4, 30.0), (500, 4, 30.0), (1000, 1, 30.0))
"""(rate in Hz, segments, seconds of a full run) of every realtime run."""
BASELINE_RATES = (100, 250)
"""The rates whose row also runs the minimal chain with the same messages (the targets' rates)."""


def chain_cpu_percent(row: dict) -> float | None:
    """CPU of the control chain's processes in a realtime row (% of one core), None if not measured
    (:data:`services.tools.process_cpu.CHAIN_ROLES`)."""
    return budget_groups(row.get("cpu_percent") or {})["chain"]


QUICK_S = 1.5


def _ms(stats: dict) -> dict:
    return {k: (round(v / 1e3, 3) if isinstance(v, float) else v) for k, v in stats.items()}


def _split(run_, skip: int) -> dict:
    up, down = run_.latency_split_us(skip)
    return {"sim_to_controller_publish": _ms(summary(up, 1)), "controller_to_sim": _ms(summary(down, 1))}


def run(quick: bool = False, rtt_us: dict | None = None, log_dir: Path | None = None) -> list[dict]:
    """The ``realtime`` section; ``rtt_us`` = the transport section's ``rtt_peer_us``."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as tmp:
        base = Path(log_dir) if log_dir else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        for rate, segments, full_s in RUNS:
            seconds = QUICK_S if quick else full_s
            dt = 1.0 / rate
            cfg = config_copy(base, f"realtime-{rate}hz-{segments}", robot={"segments": segments},
                              sim={"dt": dt}, controller={"setpoint_wait_s": min(0.004, 0.4 * dt)})
            ticks = int(round(seconds * rate))
            run_ = run_chain(cfg, base / f"rt{rate}-{segments}", lockstep=False, max_ticks=ticks,
                             run_timeout_s=seconds * 3 + 60)
            # tick 0 is the sim's start handshake (re-published until every segment answered it)
            tick_lat, incomplete = run_.tick_latency_us(1)
            late = sum(1 for lat in tick_lat if lat > dt * 1e6)
            lat = _ms(summary(tick_lat, 1))
            row = {
                "rate_hz": rate, "segments": segments, "n": run_.n, "seconds": round(len(run_.pub_ns) * dt, 3),
                "ticks": len(run_.pub_ns), "missed": run_.missed, "missed_ticks": incomplete + late,
                "latency_ms": lat,
                "command_latency_ms": _ms(summary(run_.command_latency_us(1), 1)),
                "arrival_latency_ms": _ms(summary(run_.command_latency_us(1, arrival=True), 1)),
                "latency_split_ms": _split(run_, 1),
                "tick_period_ms": run_.tick_period_ms(1),
                "latency_over_rtt": None, "latency_over_rtt_p99": None,
                "cpu_percent": run_.cpu_percent,
                "cpu_ms_per_tick": run_.cpu_by_role_ms_per_tick(),
                "nonzero_exits": {k: v for k, v in run_.exit_codes.items() if v not in (0, None)},
                "steal_by_tick": None if run_.steal is None else {k: v for k, v in run_.steal.items()
                                                                   if k != "missed_steal_ms"},
            }
            if rate in BASELINE_RATES:
                base_run = minimal_chain.run(segments, ticks, log_dir=base / f"minimal{rate}-{segments}",
                                             same_messages=True, rate_hz=float(rate))
                row["minimal_chain_same_messages"] = {
                    **{k: base_run[k] for k in ("ticks", "missed", "cpu_percent", "cpu_ms_per_tick",
                                                "cpu_ms_per_tick_by_group")},
                    "latency_ms": _ms(base_run["latency_us"])}
                chain_cpu = chain_cpu_percent(row)
                row["chain_cpu_vs_minimal"] = round(chain_cpu / base_run["cpu_percent"], 2) \
                    if chain_cpu and base_run["cpu_percent"] else None
            if rtt_us and rtt_us.get("p50") and lat["p50"] is not None:
                row["latency_over_rtt"] = round(lat["p50"] * 1e3 / rtt_us["p50"], 1)
                row["latency_over_rtt_p99"] = round(lat["p99"] * 1e3 / rtt_us["p99"], 1)
            rows.append(row)
    return rows
