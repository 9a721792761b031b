"""common.runtime.steal: the steal read from /proc/stat, and the steal around each tick."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.runtime.steal import USER_HZ, StealClock, StealWindows, parse_steal_ticks, steal_seconds, stride_for

STAT = """cpu  75662 5682 31387 224319 156 0 3055 {total} 0 0
cpu0 34129 2683 14724 110369 21 0 1430 {s0} 0 0
cpu1 37527 2598 15243 106436 122 0 1472 {s1} 0 0
intr 123 4 5
ctxt 999
"""


def stat_text(s0: int, s1: int) -> str:
    """A /proc/stat whose "cpu" total is the sum of its two CPUs, as the kernel writes it."""
    return STAT.format(total=s0 + s1, s0=s0, s1=s1)


def test_steal_is_the_eighth_value_of_the_cpu_total_in_seconds(tmp_path: Path):
    stat = tmp_path / "stat"
    stat.write_text(stat_text(700, 250))
    assert steal_seconds(stat) == pytest.approx((700 + 250) / USER_HZ)
    assert parse_steal_ticks(STAT.format(total=19749, s0=1, s1=2).encode()) == 19749  # the total line only


def test_steal_is_none_where_unknown(tmp_path: Path):
    assert steal_seconds(tmp_path / "missing") is None
    (tmp_path / "short").write_text("cpu  1 2 3 4\ncpu0 1 2 3 4\n")  # a kernel without the steal column
    assert steal_seconds(tmp_path / "short") is None
    assert StealClock(str(tmp_path / "short")).seconds() is None


def test_the_clock_reads_the_file_anew_each_time(tmp_path: Path):
    stat = tmp_path / "stat"
    stat.write_text(stat_text(0, 0))
    clock = StealClock(str(stat))
    try:
        assert clock.seconds() == 0.0
        stat.write_text(stat_text(USER_HZ, 0))  # same size or not: pread from offset 0
        assert clock.seconds() == pytest.approx(1.0)
    finally:
        clock.close()
    assert clock.seconds() is None


@pytest.mark.skipif(not Path("/proc/stat").exists(), reason="Linux /proc only")
def test_this_machine_reports_steal():
    clock = StealClock()
    try:
        first = clock.seconds()
        assert first is not None and first >= 0.0 and clock.seconds() >= first
    finally:
        clock.close()


def feed(windows: StealWindows, readings: list[float], missed: set[int] = frozenset(), start: int = 0) -> None:
    """One tick per reading from tick ``start``, as the sim runs them: a tick in ``missed`` is marked
    at its deadline (the start of the next tick), and a tick that starts a block (``due``) takes
    the reading."""
    for i, s in enumerate(readings):
        tick = start + i
        if tick - 1 in missed:
            windows.mark(tick - 1)
        if windows.due(tick):
            windows.boundary(tick, s)


def test_a_missed_tick_is_judged_on_the_steal_of_ticks_k_minus_1_to_k_plus_1():
    w = StealWindows(kept=10)
    # steal of 10 ms booked during tick 5 (between the boundaries of 5 and 6)
    steal = [0.0] * 6 + [0.01] * 10
    feed(w, steal, missed={5, 12})
    # tick 5's window spans boundaries 4..7: 10 ms; tick 12's spans 11..14: none
    assert w.missed_ms == [[5, 10.0], [12, 0.0]]
    assert (w.missed, w.missed_with_steal) == (2, 1)
    # windows judged: ticks 1 .. 13 (a tick is judged two boundaries after it); the steal is in those of 4, 5, 6
    assert w.windows == 13 and w.with_steal == 3
    assert w.figures() == {"ticks": 13, "ticks_with_steal": 3, "missed_ticks": 2, "missed_ticks_with_steal": 1,
                           "missed_steal_ms": [[5, 10.0], [12, 0.0]], "window_ticks": 3}


def test_marks_of_one_tick_count_once_and_only_kept_ones_are_listed():
    w = StealWindows(kept=1)
    for tick in range(12):
        if tick in (4, 8):
            for _ in range(3):  # three segments missed the tick
                w.mark(tick)
        w.boundary(tick + 1, 0.0)
    assert w.missed == 2 and w.missed_ms == [[4, 0.0]]


def test_no_readings_no_windows_and_a_gap_restarts_them():
    w = StealWindows(kept=5)
    w.mark(3)
    for tick in range(8):
        w.boundary(tick, None)  # the steal is unknown here
    assert w.windows == 0 and w.missed == 0
    feed(w, [0.0] * 4, start=10)
    feed(w, [0.0] * 4, start=20)  # boundaries 14..19 never came: no window spans the gap
    assert w.windows == 2


@pytest.mark.skipif(USER_HZ != 100, reason="the strides below are for 1 / USER_HZ = 10 ms")
def test_one_reading_per_counter_step_at_most():
    assert [stride_for(dt) for dt in (0.02, 0.01, 0.004, 0.002, 0.001)] == [1, 1, 2, 5, 10]


def test_with_a_stride_a_missed_tick_is_judged_on_its_block_and_the_blocks_around_it():
    w = StealWindows(kept=10, stride=5)
    # 1 kHz would be 10; here blocks of 5 ticks: 0-4, 5-9, ...; 10 ms of steal booked in tick 17 (block 15-19)
    steal = [0.0] * 18 + [0.01] * 22
    feed(w, steal, missed={16, 17, 31})
    # readings at ticks 0, 5, .., 35; a block is judged at the reading two blocks after it, on the
    # readings one block before it to two after: blocks 5 .. 25 judged; the steal (between the
    # readings 15 and 20) shows in the windows of blocks 10, 15 and 20
    assert w.missed_ms == [[16, 10.0], [17, 10.0]]  # tick 31's block (30-34) is not judged yet
    assert (w.missed, w.missed_with_steal) == (2, 2)
    assert w.windows == 5 * 5 and w.with_steal == 3 * 5
    assert w.figures()["window_ticks"] == 15
    feed(w, [0.01] * 10, start=40)  # the reading of tick 40 judges block 30 (readings 25 -> 40: no steal)
    assert w.missed_ms[-1] == [31, 0.0] and w.missed == 3
