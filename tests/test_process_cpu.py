"""services.tools.process_cpu: CPU per process over a window, and issue 11's budget groups."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from services.tools.process_cpu import BUDGET_PERCENT, CpuMeter, budget_groups, cpu_seconds, role_of


def test_a_busy_process_reads_about_one_core_and_a_sleeping_one_about_none():
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        time.sleep(0.3)  # both started (imports done)
        meter = CpuMeter({"busy": busy.pid, "idle": idle.pid})
        meter.start()
        time.sleep(1.0)
        percent = meter.stop()
    finally:
        for p in (busy, idle):
            p.kill()
            p.wait()
    assert meter.wall_s == pytest.approx(1.0, abs=0.5)
    assert 30.0 <= percent["busy"] <= 105.0  # one core at most (a shared machine may give it less)
    assert percent["idle"] <= 5.0
    assert percent["total"] == pytest.approx(percent["busy"] + percent["idle"], abs=0.11)


def test_a_process_gone_before_the_window_ends_is_left_out():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    meter = CpuMeter({"gone": p.pid, "me": os.getpid()})
    meter.start()
    p.wait()
    assert cpu_seconds(p.pid) is None
    assert set(meter.stop()) == {"me", "total"}


def test_budget_groups_sum_the_chain_and_the_observers_by_role():
    percent = {"sim": 14.0, "encoder/0": 5.0, "encoder/1": 5.0, "controller/0": 6.0, "controller/1": 6.5,
               "trajectory": 7.0, "external/1": 2.0, "logger": 12.0, "demo": 11.0, "router": 2.0,
               "planner": 1.0, "total": 71.5}
    assert budget_groups(percent) == {"chain": 45.5, "observers": 26.0}  # "total" is neither
    assert budget_groups({"router": 3.0, "total": 3.0}) == {"chain": None, "observers": 3.0}
    assert role_of("controller/3") == "controller" and role_of("sim") == "sim"
    assert BUDGET_PERCENT == {"chain": 35.0, "observers": 25.0}


def test_the_thread_split_is_read_only_when_asked_for():
    me = {"me": os.getpid()}
    split, plain = CpuMeter(me), CpuMeter(me, threads=False)
    for m in (split, plain):
        m.start()
    sum(i * i for i in range(200_000))  # some CPU in the main thread
    for m in (split, plain):
        m.stop()
    assert set(split.thread_seconds["me"]) == {"main", "python", "zenoh"} and split.thread_seconds["me"]["main"] >= 0
    assert plain.thread_seconds == {} and "me" in plain.seconds
