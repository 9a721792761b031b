"""Smoke test of ``clarkeflow bench --quick``: the report is produced and has every contract field.

Benchmarks are not timed tests: nothing here looks at how fast anything was, only that each
figure of the contract (issue 6, README "Benchmarks") is present and of the right kind.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from services.tools.bench.realtime import BASELINE_RATES, RUNS

ROOT = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.integration, pytest.mark.slow]

MATH_FIELDS = ("sampler_per_s", "sampler_loop_per_s", "rejection_per_s", "rejection_success_rate",
               "encode_us_batch1", "decode_us_batch1", "controller_us", "plan4_us", "replan4_us",
               "replan4_exact_us", "frames_per_s")
REALTIME_FIELDS = ("rate_hz", "segments", "seconds", "missed", "latency_ms", "latency_over_rtt", "cpu_percent")
LOCKSTEP_FIELDS = ("segments", "n", "ticks_per_s", "speedup", "limit_ratio")
MESSAGE_TYPES = ("Tick", "Clarke", "Setpoint", "Joints", "Plan", "Source", "Status", "Error")


def number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def percentiles(d, keys=("p50", "p99")) -> list[str]:
    if not isinstance(d, dict):
        return [f"not a map: {d!r}"]
    return [f"{k} = {d.get(k)!r}" for k in keys if not number(d.get(k))]


def contract_problems(report: dict) -> list[str]:
    """Every way ``report`` misses the contract of out/bench.json (empty = well-formed)."""
    bad: list[str] = []
    for section in ("machine", "math", "transport", "realtime", "lockstep", "messages", "secure", "demo"):
        if section not in report:
            bad.append(f"missing section {section!r}")
        elif isinstance(report[section], dict) and "error" in report[section]:
            bad.append(f"{section} failed: {report[section]['error'][-400:]}")
    if bad:
        return bad
    if not isinstance(report["machine"], dict) or not report["machine"].get("loadavg_start"):
        bad.append("machine: no loadavg_start")
    elif "steal_percent" not in report["machine"] or any(
            "steal_percent" not in v for v in report["machine"].get("sections", {}).values()):
        bad.append("machine: no steal_percent (the whole run and each section)")
    m = report["math"]
    bad += [f"math.{k} = {m.get(k)!r}" for k in MATH_FIELDS if not number(m.get(k))]
    enc = m.get("encode_per_s")
    if not isinstance(enc, dict) or not enc:
        bad.append(f"math.encode_per_s = {enc!r}")
    else:
        for n, by_batch in enc.items():
            if not n.isdigit() or not isinstance(by_batch, dict) or not by_batch \
                    or not all(b.isdigit() and number(v) for b, v in by_batch.items()):
                bad.append(f"math.encode_per_s[{n!r}] = {by_batch!r}")
    if not 0.0 <= m.get("rejection_success_rate", -1) <= 1.0:
        bad.append("math.rejection_success_rate not in [0, 1]")
    t = report["transport"]
    bad += [f"transport.rtt_router_us.{p}" for p in percentiles(t.get("rtt_router_us"))]
    bad += [f"transport.rtt_peer_us.{p}" for p in percentiles(t.get("rtt_peer_us"))]
    rt = report["realtime"]
    runs = {(rate, segments) for rate, segments, _ in RUNS}
    if not isinstance(rt, list) or {(r.get("rate_hz"), r.get("segments")) for r in rt} != runs:
        bad.append(f"realtime: expected one row per (rate, segments) of {sorted(runs)}, got {rt!r:.200}")
    else:
        for r in rt:
            where = f"realtime[{r.get('rate_hz')} Hz x {r.get('segments')}]"
            bad += [f"{where}.{k} missing" for k in REALTIME_FIELDS if k not in r]
            if not isinstance(r.get("missed"), int) or r["missed"] < 0:
                bad.append(f"{where}.missed = {r.get('missed')!r}")
            bad += [f"{where}.latency_ms.{p}" for p in percentiles(r.get("latency_ms"), ("p50", "p99", "max"))]
            if not number(r.get("latency_over_rtt")):
                bad.append(f"{where}.latency_over_rtt = {r.get('latency_over_rtt')!r}")
            steal = r.get("steal_by_tick")
            if Path("/proc/stat").exists() and not (isinstance(steal, dict) and steal.get("ticks", 0) > 0
                                                    and 0 <= steal["missed_ticks_with_steal"] <= steal["missed_ticks"]):
                bad.append(f"{where}.steal_by_tick = {steal!r}")
            cpu = r.get("cpu_percent")
            if not isinstance(cpu, dict) or not {"sim", "controller/0", "encoder/0", "trajectory"} <= set(cpu) \
                    or not all(number(v) for v in cpu.values()):
                bad.append(f"{where}.cpu_percent = {cpu!r:.200}")
            mini = r.get("minimal_chain_same_messages")
            if r.get("rate_hz") in BASELINE_RATES:
                if not isinstance(mini, dict) or not isinstance(mini.get("missed"), int) or mini["missed"] < 0 \
                        or not number(mini.get("cpu_percent")) or mini["cpu_percent"] <= 0:
                    bad.append(f"{where}.minimal_chain_same_messages = {mini!r:.200}")
                else:
                    bad += [f"{where}.minimal_chain_same_messages.latency_ms.{p}"
                            for p in percentiles(mini.get("latency_ms"), ("p50", "p99", "max"))]
                if not number(r.get("chain_cpu_vs_minimal")):
                    bad.append(f"{where}.chain_cpu_vs_minimal = {r.get('chain_cpu_vs_minimal')!r}")
            elif mini is not None:
                bad.append(f"{where}: a minimal chain baseline only at {BASELINE_RATES} Hz")
    ls = report["lockstep"]
    if not isinstance(ls, list) or not ls:
        bad.append(f"lockstep: expected a non-empty list, got {ls!r:.200}")
    else:
        for r in ls:
            bad += [f"lockstep[{r.get('segments')}x{r.get('n')}].{k} = {r.get(k)!r}" for k in LOCKSTEP_FIELDS
                    if not number(r.get(k))]
            groups = r.get("cpu_ms_per_tick_by_group") or {}
            if not (number(groups.get("main")) and number(groups.get("zenoh"))):
                bad.append(f"lockstep[{r.get('segments')}x{r.get('n')}].cpu_ms_per_tick_by_group = {groups!r}")
            if (r.get("segments"), r.get("n")) == (4, 5):
                same = (r.get("minimal_chain_same_messages") or {}).get("cpu_ms_per_tick_by_group") or {}
                if not (number(same.get("main")) and number(same.get("zenoh"))):
                    bad.append(f"lockstep[4x5].minimal_chain_same_messages.cpu_ms_per_tick_by_group = {same!r}")
    sk = report.get("soak")
    if not isinstance(sk, dict) or "error" in sk:
        bad.append(f"soak: {sk!r:.400}")
    else:
        rss = sk.get("rss_mib")
        if not isinstance(rss, dict) or not {"up", "sim", "logger", "controller/0"} <= set(rss):
            bad.append(f"soak.rss_mib = {rss!r:.200}")
        else:
            bad += [f"soak.rss_mib[{n}].{k} = {v.get(k)!r}" for n, v in rss.items()
                    for k in ("start", "end", "max", "slope_mib_per_h") if not number(v.get(k))]
        rec = sk.get("recording") or {}
        bad += [f"soak.recording.{k} = {rec.get(k)!r}" for k in ("bytes_per_min", "mb_per_h", "bytes", "parts")
                if not number(rec.get(k))]
        if not number(sk.get("missed_per_min")) or sk.get("up_exit") != 0:
            bad.append(f"soak: missed_per_min = {sk.get('missed_per_min')!r}, up_exit = {sk.get('up_exit')!r}")
    dm = report["demo"]
    cpu = dm.get("cpu") if isinstance(dm, dict) else None
    if not isinstance(cpu, dict) or not number(cpu.get("chain")) or not number(cpu.get("observers")) \
            or not {"sim", "controller/0", "logger", "demo", "router", "planner"} <= set(cpu.get("percent") or {}):
        bad.append(f"demo.cpu = {cpu!r:.300}")
    if not isinstance(dm, dict) or not isinstance(dm.get("missed"), int) or not dm.get("ticks"):
        bad.append(f"demo: missed = {dm.get('missed')!r}, ticks = {dm.get('ticks')!r}")
    sec = report["secure"]
    if not isinstance(sec, list) or [r.get("variant") for r in sec] != ["plain", "client", "secure"]:
        bad.append(f"secure: expected rows plain, client, secure, got {sec!r:.200}")
    else:
        for r in sec:
            where = f"secure[{r['variant']}]"
            if not isinstance(r.get("missed"), int) or r["missed"] < 0:
                bad.append(f"{where}.missed = {r.get('missed')!r}")
            bad += [f"{where}.latency_ms.{p}" for p in percentiles(r.get("latency_ms"), ("p50", "p99", "max"))]
            bad += [f"{where}.{k} = {r.get(k)!r}" for k in ("lockstep_ticks_per_s", "cpu_percent_total")
                    if not number(r.get(k))]
            if not isinstance(r.get("vs_plain"), dict) or not number(r["vs_plain"].get("latency_p99")):
                bad.append(f"{where}.vs_plain = {r.get('vs_plain')!r}")
    msgs = report["messages"]
    for name in MESSAGE_TYPES:
        entry = msgs.get(name) if isinstance(msgs, dict) else None
        if not isinstance(entry, dict):
            bad.append(f"messages.{name} missing")
            continue
        bad += [f"messages.{name}.{k} = {entry.get(k)!r}" for k in ("encode_us", "decode_us", "bytes")
                if not number(entry.get(k))]
    return bad


def test_contract_problems_sees_a_missing_field():
    assert contract_problems({}) != []
    assert "missing section 'lockstep'" in contract_problems({"machine": {}, "math": {}, "transport": {},
                                                               "realtime": [], "messages": {}})


def test_bench_quick_writes_a_well_formed_report(tmp_path: Path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "bench", "--quick", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, f"stdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}"
    report = json.loads((out / "bench.json").read_text())
    assert report["quick"] is True
    problems = contract_problems(report)
    assert not problems, "\n".join(problems)
    png = out / "bench.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "lockstep" in proc.stdout and "targets" in proc.stdout  # the printed table


def test_soak_figures_from_samples():
    """RSS and size slopes by least squares after the warm-up, missed deadlines per minute, restarts."""
    from services.tools.bench.soak import figures

    samples = [{"t": t, "rss": {"sim": 50.0 + 0.01 * t, "logger": 100.0 if t < 30 else 130.0},
                "pids": {"sim": 7 if t < 60 else 8, "logger": 9}, "bytes": int(1000 * t), "parts": 1,
                "missed": int(t // 6)} for t in range(0, 121, 6)]
    f = figures(samples, warmup=30.0, minutes=2.0, up_exit=0)
    assert f["rss_mib"]["sim"]["slope_mib_per_h"] == 36.0 and f["rss_mib"]["logger"]["slope_mib_per_h"] == 0.0
    assert f["rss_mib"]["logger"]["start"] == 130.0 and f["rss_slope_max_mib_per_h"] == 36.0
    assert f["recording"]["bytes_per_min"] == 60_000 and f["recording"]["mb_per_h"] == 3.6
    assert f["missed_per_min"] == 10.0 and f["restarts"] == {"sim": 1} and f["samples"] == 21
    assert f["rss_mib"]["sim"]["slope_whole_parts_mib_per_h"] is None and f["whole_parts"] == 0  # one part


def test_soak_slope_over_whole_parts_ignores_the_sawtooth():
    """A logger whose RSS rises by 10 MiB within each 600 s part and falls back at the rotation is
    flat over whole parts, whatever the plain slope of a window that ends mid-part says."""
    from services.tools.bench.soak import figures

    samples = [{"t": t, "rss": {"logger": 150.0 + 10.0 * (t % 600) / 600, "sim": 60.0 + t / 3600},
                "pids": {"logger": 9, "sim": 7}, "bytes": 0, "parts": 1 + t // 600, "missed": 0}
               for t in range(0, 2251, 5)]
    f = figures(samples, warmup=60.0, minutes=37.5)
    logger, sim = f["rss_mib"]["logger"], f["rss_mib"]["sim"]
    assert abs(logger["slope_whole_parts_mib_per_h"]) < 0.2 < abs(logger["slope_mib_per_h"])
    assert abs(sim["slope_whole_parts_mib_per_h"] - 1.0) < 0.05 and f["whole_parts"] == 2
