"""``clarkeflow bench``: benchmarks of the framework against in-run baselines; JSON report + plot.

Runs the suite of :mod:`services.tools.bench` (it ships with the package):

    math       samples/s of the vectorised sampler vs a Python loop and a joint-space rejection
               sampler; encode/decode for n = 3..64 and batch 1..10^6; frames/s; plan; controller
    messages   msgpack encode/decode µs per message type (vs plain msgpack) and bytes per tick
    transport  raw Zenoh round trip between two processes, through the router and peer-to-peer
    realtime   4 segments at 100 Hz and 500 Hz: loop latency, missed deadlines, CPU per service
    lockstep   ticks/s for 1..16 segments and n = 3..64, vs real time and the transport limit
    soak       ``clarkeflow up --moves 0`` for ``--minutes`` M: RSS slope per process, recording
               bytes per minute, missed deadlines per minute (only with ``--only soak``, or
               15 s with ``--quick``)
    secure     the cost of secure mode: realtime latency, missed deadlines, CPU and lockstep ticks/s
               of plain (peers), client (through the router) and secure (mutual TLS + access control)
    demo       one realtime ``clarkeflow demo`` (the logger included): CPU of the chain and of the
               observers over the move, against issue 11's budgets

and writes ``DIR/bench.json`` (format: README "Benchmarks"), ``DIR/bench.png`` (scaling curves) and
prints a table. ``--quick`` is the same report from tiny counts (seconds; for CI's smoke test).
Benchmarks report figures, they do not pass or fail on them: the exit status is non-zero only when
a section could not be measured. The machine section records the load average and the CPU time
a hypervisor took (steal, :mod:`services.tools.host_cpu`) around each section, and how fast a core
ran (a fixed Python loop timed every second): figures taken while other work runs on the machine,
or on its host, are noisy, and CPU figures scale with the core's speed.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Callable

from services.tools.bench import demo_cpu, lockstep, math_core, messages, realtime, secure, soak, system, transport
from services.tools.bench.realtime import chain_cpu_percent
from services.tools.host_cpu import STEAL_NOTE_PERCENT, HostMeter, speed_text
from services.tools.process_cpu import BUDGET_PERCENT

SECTIONS = ("math", "messages", "transport", "realtime", "lockstep", "secure", "demo", "soak")
ON_REQUEST = ("soak",)
"""Sections a full run leaves out unless ``--only`` names them (the soak runs for an hour)."""


# --------------------------------------------------------------------------- derived figures

def _slope(xs: list[float], ys: list[float]) -> float | None:
    """Least-squares slope of log y over log x (the exponent a of y ~ x^a)."""
    pts = [(math.log(x), math.log(y)) for x, y in zip(xs, ys) if x and y and x > 0 and y > 0]
    if len(pts) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    return round(sum((p[0] - mx) * (p[1] - my) for p in pts) / sxx, 2) if sxx else None


def scaling(report: dict) -> dict:
    """Exponents a of cost ~ size^a (1 = linear) from the lockstep and math sections."""
    out: dict[str, Any] = {}
    rows = report.get("lockstep") or []
    if isinstance(rows, list) and rows:
        by_k = sorted((r for r in rows if r.get("n") == 5 and r.get("ticks_per_s")), key=lambda r: r["segments"])
        by_n = sorted((r for r in rows if r.get("segments") == 4 and r.get("ticks_per_s")), key=lambda r: r["n"])
        if len(by_k) >= 2:
            ks = [r["segments"] for r in by_k]
            out["lockstep_tick_time_vs_segments"] = _slope(ks, [1 / r["ticks_per_s"] for r in by_k])
            out["lockstep_cpu_per_tick_vs_segments"] = _slope(ks, [r["cpu_ms_per_tick"] for r in by_k])
        if len(by_n) >= 2:
            ns = [r["n"] for r in by_n]
            out["lockstep_tick_time_vs_n"] = _slope(ns, [1 / r["ticks_per_s"] for r in by_n])
            out["lockstep_cpu_per_tick_vs_n"] = _slope(ns, [r["cpu_ms_per_tick"] for r in by_n])
    m = report.get("math") or {}
    enc = m.get("encode_per_s") if isinstance(m, dict) else None
    if enc:
        batch = max(int(b) for b in next(iter(enc.values())))
        ns = sorted(int(n) for n in enc)
        out["encode_time_per_sample_vs_n"] = _slope(ns, [1 / enc[str(n)][str(batch)] for n in ns])
        out["encode_time_per_sample_vs_n_batch"] = batch
    out["note"] = "exponent a of cost ~ size^a over the sweep (1 = linear, < 1 = sublinear)"
    return out


def missed_percent(row: dict) -> float | None:
    """Missed segment-ticks of a realtime row, % of its segment-ticks."""
    ticks, segments = row.get("ticks"), row.get("segments")
    return round(100.0 * row["missed"] / (ticks * segments), 2) if ticks and segments else None


def targets(report: dict) -> list[dict]:
    """The issue's targets against this run's figures (``met`` is None when not measured)."""
    m = report.get("math") if isinstance(report.get("math"), dict) else {}
    rt = report.get("realtime") if isinstance(report.get("realtime"), list) else []
    ls = report.get("lockstep") if isinstance(report.get("lockstep"), list) else []
    sc = report.get("scaling") or {}
    rt100 = next((r for r in rt if r.get("rate_hz") == 100), {})
    rt250 = next((r for r in rt if r.get("rate_hz") == 250), {})
    ls4 = next((r for r in ls if r.get("segments") == 4 and r.get("n") == 5), {})
    dm = report.get("demo")
    demo = (dm.get("cpu") or {}) if isinstance(dm, dict) else {}  # a failed section has no "cpu"
    rows: list[dict] = []
    sections = (report.get("machine") or {}).get("sections") or {}

    def add(name: str, value: Any, bound: str, ok: Callable[[Any], bool]) -> None:
        section = name.split()[0] if name.split()[0] in ("realtime", "lockstep", "demo") else None
        rows.append({"target": name, "value": value, "bound": bound,
                     "met": None if value is None else bool(ok(value)),
                     "host_steal_percent": (sections.get(section) or {}).get("steal_percent") if section else None})

    add("JointLayout.encode batch 1 [us]", m.get("encode_us_batch1"), "< 10", lambda v: v < 10)
    add("JointLayout.decode batch 1 [us]", m.get("decode_us_batch1"), "< 10", lambda v: v < 10)
    add("ClarkeController.update [us]", m.get("controller_us"), "< 10", lambda v: v < 10)
    add("plan, 4 segments [us]", m.get("plan4_us"), "< 200", lambda v: v < 200)
    add("replan from a moving state, 4 segments [us]", m.get("replan4_us"), "< 1000", lambda v: v < 1000)
    add("sample_clarke [samples/s]", m.get("sampler_per_s"), ">= 1e7", lambda v: v >= 1e7)
    add("sample_clarke / Python loop", m.get("sampler_speedup_over_loop"), ">= 100", lambda v: v >= 100)
    add("sample_clarke / per-call loop", m.get("sampler_speedup_over_call_loop"), ">= 100", lambda v: v >= 100)
    add("realtime 100 Hz missed deadlines", rt100.get("missed"), "== 0", lambda v: v == 0)
    add("realtime 100 Hz p99 latency [ms]", (rt100.get("latency_ms") or {}).get("p99"), "< 2", lambda v: v < 2)
    add("realtime 100 Hz max latency [ms]", (rt100.get("latency_ms") or {}).get("max"), "< 5", lambda v: v < 5)
    add("realtime 100 Hz chain CPU [% of a core]", chain_cpu_percent(rt100), "<= 35", lambda v: v <= 35)
    add("realtime 250 Hz missed deadlines", rt250.get("missed"), "== 0", lambda v: v == 0)
    for r in rt:
        if r.get("rate_hz", 0) >= 500:
            add(f"realtime {r['rate_hz']} Hz x {r['segments']} missed [%]", missed_percent(r), "< 1 (aim)",
                lambda v: v < 1)
    add("demo chain CPU [% of a core]", demo.get("chain"), f"<= {BUDGET_PERCENT['chain']:g}",
        lambda v: v <= BUDGET_PERCENT["chain"])
    add("demo observers CPU [% of a core]", demo.get("observers"), f"<= {BUDGET_PERCENT['observers']:g}",
        lambda v: v <= BUDGET_PERCENT["observers"])
    add("lockstep 4x5 speed-up over real time", ls4.get("speedup"), ">= 8", lambda v: v >= 8)
    add("lockstep 4x5 vs minimal chain", ls4.get("vs_minimal"), "<= 1.5", lambda v: v <= 1.5)
    add("tick time vs segments exponent", sc.get("lockstep_tick_time_vs_segments"), "<= ~1.1 (linear)",
        lambda v: v <= 1.1)
    add("tick time vs n exponent", sc.get("lockstep_tick_time_vs_n"), "<= ~1.1 (at most linear)",
        lambda v: v <= 1.1)
    return rows


# --------------------------------------------------------------------------- table and plot

def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if v and (abs(v) >= 1e6 or abs(v) < 1e-2):
            return f"{v:.3g}"
        return f"{v:,.2f}" if abs(v) < 100 else f"{v:,.0f}"
    return str(v)


def table(report: dict) -> str:
    lines = []
    mach = report.get("machine", {})
    lines.append(f"clarkeflow bench ({'quick' if report.get('quick') else 'full'}) on {mach.get('cores')} cores, "
                 f"load {mach.get('loadavg_start')} -> {mach.get('loadavg_end')}, host steal "
                 f"{mach.get('steal_percent')} % of the CPU time (per section: "
                 + ", ".join(f"{k} {v.get('steal_percent')} %" for k, v in mach.get("sections", {}).items()) + ")")
    speeds = [(k, speed_text(v.get("speed_ns_per_op"))) for k, v in mach.get("sections", {}).items()]
    if any(text for _, text in speeds):
        lines.append("core speed per section (the host may slow a core without steal): "
                     + "; ".join(f"{k}: {text}" for k, text in speeds if text))
    m = report.get("math")
    if isinstance(m, dict) and "error" not in m:
        lines.append("\nmath")
        for k in ("sampler_per_s", "sampler_loop_per_s", "sampler_call_loop_per_s", "rejection_per_s",
                  "rejection_success_rate", "encode_us_batch1", "decode_us_batch1", "controller_us",
                  "controller_command_us", "plan4_us", "replan4_us", "replan4_us_max", "stop_then_plan4_us",
                  "replan4_brake_share", "frames_per_s", "backbone_frames_per_s"):
            lines.append(f"  {k:<28} {_fmt(m.get(k))}")
    msgs = report.get("messages")
    if isinstance(msgs, dict) and "error" not in msgs:
        lines.append("\nmessages            encode µs  decode µs  bytes   (plain msgpack pack/unpack µs)")
        for name, v in msgs.items():
            lines.append(f"  {name:<17} {_fmt(v['encode_us']):>9}  {_fmt(v['decode_us']):>9}  {v['bytes']:>5}"
                         f"   ({_fmt(v['msgpack_pack_us'])} / {_fmt(v['msgpack_unpack_us'])})")
    tr = report.get("transport")
    if isinstance(tr, dict) and "error" not in tr:
        lines.append("\ntransport (64 B round trip, µs)      p50      p99")
        for k in ("rtt_router_us", "rtt_peer_us", "rtt_router_paced_us", "rtt_peer_paced_us"):
            if k in tr:
                lines.append(f"  {k:<30} {_fmt(tr[k]['p50']):>8} {_fmt(tr[k]['p99']):>8}")
    rt = report.get("realtime")
    if isinstance(rt, list):
        lines.append("\nrealtime   rate  seg  seconds  missed  latency ms p50 / p99 / max   x RTT   CPU % total")
        for r in rt:
            lat = r["latency_ms"]
            lines.append(f"  {r['rate_hz']:>10} {r['segments']:>4} {r['seconds']:>8} {r['missed']:>7}  "
                         f"{_fmt(lat['p50']):>8} / {_fmt(lat['p99'])} / {_fmt(lat['max'])}   "
                         f"{_fmt(r['latency_over_rtt']):>6}   {_fmt(r['cpu_percent'].get('total'))}")
        for r in rt:
            mini = r.get("minimal_chain_same_messages")
            if mini:
                lat = mini["latency_ms"]
                lines.append(f"  {r['rate_hz']} Hz x {r['segments']}, minimal chain (same messages, SCHED_FIFO), "
                             f"run after it: missed {mini['missed']}, latency ms {_fmt(lat['p50'])} / "
                             f"{_fmt(lat['p99'])} / {_fmt(lat['max'])}, CPU {_fmt(mini['cpu_percent'])} %; "
                             f"the chain's CPU {_fmt(chain_cpu_percent(r))} % = x {_fmt(r['chain_cpu_vs_minimal'])}")
    ls = report.get("lockstep")
    if isinstance(ls, list):
        lines.append("\nlockstep  seg    n  ticks/s  speed-up  limit t/s  limit ratio  CPU ms/tick  bytes/tick"
                     "  x minimal (its t/s, CPU ms/tick); same messages")
        for r in ls:
            vs = ""
            for name in ("", "_same_messages"):
                mini = r.get(f"minimal_chain{name}")
                if mini:
                    vs += (f"{';' if name else ''}  {_fmt(r['vs_minimal' + name])} ({_fmt(mini['ticks_per_s'])}, "
                           f"{_fmt(mini['cpu_ms_per_tick'])})")
            lines.append(f"  {r['segments']:>11} {r['n']:>4} {_fmt(r['ticks_per_s']):>8} {_fmt(r['speedup']):>9} "
                         f"{_fmt(r['limit_ticks_per_s']):>10} {_fmt(r['limit_ratio']):>12} "
                         f"{_fmt(r['cpu_ms_per_tick']):>12} {r['bytes_per_tick']:>11}{vs}")
        for r in ls:
            counted = r.get("instructions") or {}
            if "chain" in counted:
                roles = lambda d: ", ".join(f"{k} {_fmt(v)}" for k, v in d.items() if k != "total")  # noqa: E731
                lines.append(f"  {r['segments']} x {r['n']}, M user instructions per tick: chain "
                             f"{_fmt(counted['chain']['total'])} ({roles(counted['chain'])}); minimal chain "
                             f"{_fmt(counted['minimal_chain']['total'])}; same messages "
                             f"{_fmt(counted['minimal_chain_same_messages']['total'])} "
                             f"({roles(counted['minimal_chain_same_messages'])}): "
                             f"x {_fmt(r['vs_minimal_same_messages_instructions'])}")
            elif counted:
                lines.append(f"  {r['segments']} x {r['n']}, instructions not counted: {counted['unavailable']}")
            same = r.get("minimal_chain_same_messages") or {}
            if r.get("cpu_ms_per_tick_by_group") and same.get("cpu_ms_per_tick_by_group"):
                split = lambda g: f"{_fmt(g.get('main'))} / {_fmt(g.get('zenoh'))}"  # noqa: E731
                lines.append(f"  {r['segments']} x {r['n']}, CPU ms/tick in the service loops / Zenoh's threads: chain "
                             f"{split(r['cpu_ms_per_tick_by_group'])}, minimal chain (same messages) "
                             f"{split(same['cpu_ms_per_tick_by_group'])}")
    dm = report.get("demo")
    if isinstance(dm, dict) and "error" not in dm:
        cpu = dm["cpu"]
        per = ", ".join(f"{k} {_fmt(v)}" for k, v in sorted(cpu["percent"].items(), key=lambda kv: -kv[1])
                        if k != "total")
        lines.append(f"\ndemo (realtime, logger included, {dm['ticks']} ticks, missed {dm['missed']}): CPU % of one "
                     f"core over the move: chain {_fmt(cpu['chain'])}, observers {_fmt(cpu['observers'])}")
        lines.append(f"  {per}")
    sk = report.get("soak")
    if isinstance(sk, dict) and "error" not in sk:
        r = sk["recording"]
        lines.append(f"\nsoak ({sk['minutes']:g} min, after {sk['warmup_s']:g} s warm-up)   recording "
                     f"{_fmt(r['mb_per_h'])} MB/h in {r['parts']} part(s), missed {_fmt(sk['missed_per_min'])}/min")
        lines.append("  process          RSS MiB start -> end   slope MiB/h   of part means "
                     f"({sk.get('whole_parts', 0)} whole parts)")
        for name, v in sk["rss_mib"].items():
            lines.append(f"  {name:<16} {_fmt(v['start']):>9} -> {_fmt(v['end']):<8} {_fmt(v['slope_mib_per_h']):>10}"
                         f"   {_fmt(v.get('slope_whole_parts_mib_per_h')):>10}")
    sec = report.get("secure")
    if isinstance(sec, list):
        lines.append("\nsecure     variant  missed  latency ms p50 / p99 / max  (x plain)   CPU %   lockstep t/s (x plain)")
        for r in sec:
            lat, vs = r["latency_ms"], r["vs_plain"]
            lines.append(f"  {r['variant']:>16} {r['missed']:>7}  {_fmt(lat['p50']):>8} / {_fmt(lat['p99'])} / "
                         f"{_fmt(lat['max'])}  ({_fmt(vs['latency_p50'])} / {_fmt(vs['latency_p99'])})   "
                         f"{_fmt(r['cpu_percent_total'])}   {_fmt(r['lockstep_ticks_per_s'])} "
                         f"({_fmt(vs['lockstep_ticks_per_s'])})")
    tg = report.get("targets") or []
    if tg:
        lines.append("\ntargets")
        for t in tg:
            mark = {True: "met", False: "NOT met", None: "n/a"}[t["met"]]
            steal = t.get("host_steal_percent")
            busy = steal is not None and steal >= STEAL_NOTE_PERCENT
            note = f"  (host steal {steal} % in that section)" if busy else ""
            lines.append(f"  {t['target']:<40} {_fmt(t['value']):>10}  {t['bound']:<18} {mark}{note}")
    errors = {k: v["error"] for k, v in report.items() if isinstance(v, dict) and "error" in v}
    for k, e in errors.items():
        lines.append(f"\n{k}: FAILED: {e.splitlines()[-1] if e else e}")
    return "\n".join(lines)


def plot(report: dict, path: Path) -> bool:
    """Scaling curves as a PNG; False when matplotlib is missing (the ``bench`` extra)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(2, 2, figsize=(12, 9))
    m = report.get("math") if isinstance(report.get("math"), dict) else {}
    ax = axes[0][0]
    for i, (n, by_b) in enumerate((m.get("encode_per_s") or {}).items()):
        bs = sorted(int(b) for b in by_b)
        ax.loglog(bs, [by_b[str(b)] for b in bs], "o-", color=f"C{i}", label=f"encode n={n}")
        dec = (m.get("decode_per_s") or {}).get(n)
        if dec:
            ax.loglog(bs, [dec[str(b)] for b in bs], "x--", color=f"C{i}", alpha=0.6, label=f"decode n={n}")
    ax.set(title="JointLayout encode / decode", xlabel="batch size", ylabel="samples / s")
    ax.grid(True, which="both", alpha=0.3)
    ls = report.get("lockstep") if isinstance(report.get("lockstep"), list) else []
    for ax, key, fixed, label in ((axes[0][1], "segments", ("n", 5), "segments K (n = 5)"),
                                  (axes[1][0], "n", ("segments", 4), "joints per segment n (K = 4)")):
        rows = sorted((r for r in ls if r.get(fixed[0]) == fixed[1]), key=lambda r: r[key])
        if rows:
            xs = [r[key] for r in rows]
            ax.plot(xs, [r["ticks_per_s"] for r in rows], "o-", label="measured ticks/s")
            if rows[0].get("cpu_bound_ticks_per_s"):
                ax.plot(xs, [r["cpu_bound_ticks_per_s"] for r in rows], "s:", label="CPU bound (cores / CPU per tick)")
            if rows[0].get("limit_ticks_per_s"):
                ax.axhline(rows[0]["limit_ticks_per_s"], color="r", ls="--", label="transport limit (3 hops)")
                ax.axhline(rows[0]["limit_ticks_per_s"] / 2, color="r", ls=":", label="target: limit / 2")
            ax.axhline(20 / 0.01, color="g", ls="--", label="target: 20x real time (dt 10 ms)")
            ax.set_xscale("log", base=2)
            ax.set_yscale("log")
            ax.set_xticks(xs, [str(x) for x in xs])
        ax.set(title=f"lockstep throughput vs {label}", xlabel=label, ylabel="ticks / s")
        if rows:
            ax.legend(fontsize=7)
        ax.grid(True, which="both", alpha=0.3)
    ax = axes[1][1]
    rows = sorted((dict(r) for r in ls if r.get("n") == 5), key=lambda r: r["segments"])
    for r in rows:  # reports without the per-service split: per-instance role figures x instances
        if "cpu_ms_per_tick_by_service" not in r and r.get("cpu_ms_per_tick_by_role"):
            r["cpu_ms_per_tick_by_service"] = {
                role: v.get("total", 0.0) * (r["segments"] if role in ("encoder", "controller") else 1)
                for role, v in r["cpu_ms_per_tick_by_role"].items()}
    if rows and rows[0].get("cpu_ms_per_tick_by_service"):
        xs = list(range(len(rows)))
        bottom = [0.0] * len(rows)
        roles = sorted({role for r in rows for role in r["cpu_ms_per_tick_by_service"]})
        for role in roles:
            vals = [r["cpu_ms_per_tick_by_service"].get(role, 0.0) for r in rows]
            ax.bar(xs, vals, bottom=bottom, label=role)
            bottom = [b + v for b, v in zip(bottom, vals)]
        ax.set_xticks(xs, [str(r["segments"]) for r in rows])
        ax.set(title="lockstep CPU per tick by service (all instances, n = 5)", xlabel="segments K",
               ylabel="CPU ms / tick")
        ax.legend(fontsize=7)
    if m.get("encode_per_s"):
        axes[0][0].legend(fontsize=6, ncol=2)
    mach = report.get("machine", {})
    fig.suptitle(f"clarkeflow bench ({'quick' if report.get('quick') else 'full'}), {mach.get('cores')} cores, "
                 f"load {mach.get('loadavg_start')} -> {mach.get('loadavg_end')}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


# --------------------------------------------------------------------------- orchestration

def run_bench(quick: bool, only: list[str], out: Path, log_dir: Path | None = None,
              say: Callable[[str], None] = lambda text: None, minutes: float | None = None) -> dict:
    """Run the chosen sections (all by default, the soak only when named or ``quick``); the report
    (also written to ``out``). ``minutes``: the soak's duration."""
    chosen = [s for s in SECTIONS if (s in only if only else (quick or s not in ON_REQUEST))]
    report: dict[str, Any] = {"version": 1, "quick": quick, "machine": system.machine_info()}
    whole = HostMeter()
    report["machine"]["sections"] = {}
    rtt_peer: dict | None = None

    def section(name: str, fn: Callable[[], Any]) -> Any:
        say(f"[bench] {name} ...")
        t0 = time.monotonic()
        load0 = system.loadavg()
        host = HostMeter(speed=True)
        try:
            value = fn()
        except Exception:  # noqa: BLE001 - one failed section must not lose the others
            value = {"error": traceback.format_exc()}
            say(f"[bench] {name} FAILED:\n{value['error']}")
        figures = host.figures()
        report["machine"]["sections"][name] = {"seconds": round(time.monotonic() - t0, 1),
                                               "loadavg_start": load0, "loadavg_end": system.loadavg(),
                                               "steal_percent": figures["steal_percent"],
                                               "speed_ns_per_op": figures["speed_ns_per_op"]}
        return value

    def logs(name: str) -> Path | None:
        return (log_dir / name) if log_dir else None

    for name in chosen:
        if name == "math":
            report["math"] = section("math", lambda: math_core.run(quick))
        elif name == "messages":
            report["messages"] = section("messages", lambda: messages.run(quick))
        elif name == "transport":
            report["transport"] = section("transport", lambda: transport.run(quick, logs("transport")))
        elif name == "secure":
            report["secure"] = section("secure", lambda: secure.run(quick, log_dir=logs("secure")))
        elif name in ("realtime", "lockstep"):
            if rtt_peer is None:
                tr = report.get("transport")
                if not isinstance(tr, dict) or "rtt_peer_us" not in tr:  # the limit is measured in the same run
                    report["transport"] = tr = section("transport", lambda: transport.run(True, logs("transport")))
                rtt_peer = tr.get("rtt_peer_us") if isinstance(tr, dict) else None
            mod = realtime if name == "realtime" else lockstep
            report[name] = section(name, lambda: mod.run(quick, rtt_us=rtt_peer, log_dir=logs(name)))
        elif name == "demo":
            report["demo"] = section("demo", lambda: demo_cpu.run(quick, logs("demo")))
        elif name == "soak":
            report["soak"] = section("soak", lambda: soak.run(quick, minutes, logs("soak"), say))
    report["scaling"] = scaling(report)
    report["targets"] = targets(report)
    if isinstance(report.get("messages"), dict) and "Joints" in report["messages"]:
        report["messages_chain_codec_us_per_tick"] = messages.chain_codec_us_per_tick(report["messages"])
    report["machine"]["loadavg_end"] = system.loadavg()
    report["machine"]["steal_percent"] = whole.figures()["steal_percent"]
    report["machine"]["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps(report, indent=1))
    return report


def main(argv: list[str], prog: str = "clarkeflow bench") -> int:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny counts, 1-2 s realtime runs: same report in seconds")
    p.add_argument("--out", default="out", help="output directory for bench.json and bench.png (default: out)")
    p.add_argument("--only", action="append", metavar="SECTION", choices=SECTIONS,
                   help=f"run only this section (repeatable): {', '.join(SECTIONS)}")
    p.add_argument("--logs", metavar="DIR", help="keep the service logs of every run here")
    p.add_argument("--minutes", type=float, metavar="M",
                   help=f"duration of the soak section (default {soak.FULL_MIN:g}, {soak.QUICK_MIN:g} with --quick)")
    p.add_argument("--no-plot", action="store_true", help="do not write bench.png")
    args = p.parse_args(argv)
    out = Path(args.out)
    say = lambda text: print(text, file=sys.stderr, flush=True)  # noqa: E731
    t0 = time.monotonic()
    try:
        report = run_bench(args.quick, args.only or [], out, Path(args.logs) if args.logs else None, say,
                           minutes=args.minutes)
    except RuntimeError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    if not args.no_plot and not plot(report, out / "bench.png"):
        say("[bench] matplotlib is not installed (pip install -e '.[bench]'): no bench.png")
    print(table(report))
    print(f"\nreport: {out / 'bench.json'}" + ("" if args.no_plot else f", plot: {out / 'bench.png'}")
          + f"  ({time.monotonic() - t0:.0f} s)")
    failed = [k for k, v in report.items() if isinstance(v, dict) and "error" in v]
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
