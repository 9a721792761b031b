"""services.tools.host_cpu: the steal read from /proc/stat and the figures of a window."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from services.tools import host_cpu
from services.tools.host_cpu import HostMeter, steal_seconds

STAT = """cpu  75662 5682 31387 224319 156 0 3055 19749 0 0
cpu0 34129 2683 14724 110369 21 0 1430 {s0} 0 0
cpu1 37527 2598 15243 106436 122 0 1472 {s1} 0 0
intr 123 4 5
ctxt 999
"""


def test_steal_is_the_eighth_value_of_the_cpu_lines_summed_in_seconds(tmp_path: Path):
    stat = tmp_path / "stat"
    stat.write_text(STAT.format(s0=700, s1=250))
    assert steal_seconds(stat) == pytest.approx((700 + 250) / host_cpu.USER_HZ)  # the "cpu " total is not added


def test_steal_is_none_where_unknown(tmp_path: Path):
    assert steal_seconds(tmp_path / "missing") is None
    (tmp_path / "short").write_text("cpu0 1 2 3 4\n")  # a kernel without the steal column
    assert steal_seconds(tmp_path / "short") is None


def test_window_figures(monkeypatch, tmp_path: Path):
    stat = tmp_path / "stat"
    stat.write_text(STAT.format(s0=0, s1=0))
    monkeypatch.setattr(host_cpu, "steal_seconds", lambda: steal_seconds(stat))
    meter = HostMeter()
    stat.write_text(STAT.format(s0=host_cpu.USER_HZ, s1=host_cpu.USER_HZ))  # 1 s taken from each CPU
    f = meter.figures()
    assert f["cpus"] == (os.cpu_count() or 1) and len(f["load_avg_1min"]) == 2
    assert f["steal_s"] == pytest.approx(2.0)
    assert f["steal_percent"] > 0


@pytest.mark.skipif(not Path("/proc/stat").exists(), reason="Linux /proc only")
def test_this_machine_reports_steal():
    assert steal_seconds() is not None and steal_seconds() >= 0.0
