"""services.tools.host_cpu: the load, steal and core-speed figures of a window (the steal readings: test_steal.py)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from common.runtime.steal import USER_HZ, steal_seconds
from services.tools import host_cpu
from services.tools.host_cpu import HostMeter, SpeedProbe, probe_ns_per_op, speed_text
from tests.test_steal import stat_text


def test_window_figures(monkeypatch, tmp_path: Path):
    stat = tmp_path / "stat"
    stat.write_text(stat_text(0, 0))
    monkeypatch.setattr(host_cpu, "steal_seconds", lambda: steal_seconds(stat))
    meter = HostMeter()
    stat.write_text(stat_text(USER_HZ, USER_HZ))  # 1 s taken from each CPU
    f = meter.figures()
    assert f["cpus"] == (os.cpu_count() or 1) and len(f["load_avg_1min"]) == 2
    assert f["steal_s"] == pytest.approx(2.0)
    assert f["steal_percent"] > 0


def test_the_speed_probe_times_its_loop_on_the_thread_cpu_clock(monkeypatch):
    assert probe_ns_per_op(2000) > 0.0
    ns = iter([0, 2_000_000])  # 2 ms of thread CPU time for 10,000 iterations, however long the wall took
    monkeypatch.setattr(host_cpu.time, "thread_time_ns", lambda: next(ns))
    assert probe_ns_per_op(10_000) == pytest.approx(200.0)


def test_the_speed_probe_reports_the_spread_of_its_probes_and_stops_once():
    probe = SpeedProbe(period_s=0.01, ops=500)
    time.sleep(0.1)
    first = probe.stop()
    assert first["n"] >= 2 and 0.0 < first["min"] <= first["p50"] <= first["max"]
    assert probe.stop() == first  # idempotent: the thread is gone, the figures stay
    assert speed_text(first).startswith(f"a Python loop at {first['p50']:g} ns/iteration (p50; ")
    assert speed_text({"p50": 131.0, "min": 128.5, "max": 259.0, "n": 1}) == \
        "a Python loop at 131 ns/iteration (p50; 128.5-259 over 1 probe)"
    assert speed_text(None) == ""


def test_a_window_carries_the_core_speed_only_when_asked():
    assert "speed_ns_per_op" not in HostMeter().figures()
    f = HostMeter(speed=True).figures()  # the first probe runs at once: figures right away
    assert f["speed_ns_per_op"]["n"] >= 1 and f["speed_ns_per_op"]["p50"] > 0.0


def test_a_check_on_time_fails_on_a_quiet_machine_and_is_an_expected_failure_on_a_busy_one(monkeypatch, tmp_path: Path):
    from tests.integration import harness

    stat = tmp_path / "stat"
    stat.write_text(stat_text(0, 0))
    monkeypatch.setattr(host_cpu, "steal_seconds", lambda: steal_seconds(stat))
    monkeypatch.setattr(harness, "load_average_1min", lambda: 0.0)
    window = harness.HostWindow()
    with window.on_time("nothing wrong"):  # a passing check passes
        pass
    with pytest.raises(AssertionError, match="late"), window.on_time("a bound"):
        raise AssertionError("late")       # quiet: no steal, no load before
    stat.write_text(stat_text(USER_HZ * 10**4, USER_HZ * 10**4))  # the hypervisor took most of the time
    with pytest.raises(pytest.xfail.Exception, match=r"a bound, a check that needs the CPU on time, failed on a busy "
                                                     r"machine \(the hypervisor took .* %.*\): late"), window.on_time("a bound"):
        raise AssertionError("late")
    with pytest.raises(ValueError), window.on_time("a bound"):
        raise ValueError("a bug is not the machine's fault")
