"""The CPU time a hypervisor took from this machine (``steal``), read at the sim's tick boundaries.

On a virtual machine the host may run other work on this machine's CPUs. Linux counts that time
as ``steal`` in ``/proc/stat`` (the 8th value of the ``cpu`` line, the sum over the CPUs, in
``USER_HZ`` ticks, so its resolution is 1 / USER_HZ s, 10 ms at the usual 100). While the host
takes a core, a real-time chain misses deadlines whatever its code does, so the sim reads the
steal at realtime tick boundaries, once per 1 / USER_HZ at most (:func:`stride_for`), and says
which of its missed deadlines had steal around them (:class:`StealWindows`). Linux only;
elsewhere every reading is None.
"""

from __future__ import annotations

import collections
import os

USER_HZ = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
PROC_STAT = "/proc/stat"
_READ_BYTES = 512  # the first line, the "cpu" total: 10 counters of at most 20 digits


def parse_steal_ticks(text: bytes) -> int | None:
    """Steal of all CPUs from a ``/proc/stat`` text (its first line, the ``cpu`` total), in USER_HZ
    ticks; None if there is none (not Linux, or a kernel without the field)."""
    fields = text.split(b"\n", 1)[0].split()
    if len(fields) < 9 or fields[0] != b"cpu":
        return None
    return int(fields[8])


def stride_for(dt: float) -> int:
    """Ticks of ``dt`` s per steal reading: one reading per 1 / USER_HZ (the counter's resolution)
    or per tick if ticks are longer. Each reading costs the sim 60-90 µs of CPU in the chain (the
    kernel formats all of ``/proc/stat``; measured between 10-ms sleeps, 2026-12-25): every tick at
    500 Hz that was 4 % of a core for a counter that moves every 10 ms."""
    return max(1, round(1.0 / (USER_HZ * dt)))


class StealClock:
    """Steal since boot, summed over the CPUs, from a ``/proc/stat`` kept open (one ``pread`` and
    a parse per reading: about 13 µs in a warm loop, 60-90 µs once per tick). ``seconds()`` is
    None where the steal is unknown."""

    def __init__(self, path: str = PROC_STAT) -> None:
        try:
            self._fd: int | None = os.open(path, os.O_RDONLY)
        except OSError:
            self._fd = None
        if self._fd is not None and self.seconds() is None:
            self.close()

    def seconds(self) -> float | None:
        if self._fd is None:
            return None
        try:
            ticks = parse_steal_ticks(os.pread(self._fd, _READ_BYTES, 0))
        except (OSError, ValueError, IndexError):
            return None
        return None if ticks is None else ticks / USER_HZ

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def steal_seconds(path: str = PROC_STAT) -> float | None:
    """Steal since boot (s, summed over the CPUs), one reading; None where unknown."""
    clock = StealClock(path)
    try:
        return clock.seconds()
    finally:
        clock.close()


class StealWindows:
    """Steal around every tick, from one cumulative reading per ``stride`` tick boundaries.

    The readings cut the ticks into blocks of ``stride`` ticks (block b: boundaries b .. b +
    stride, b a multiple of ``stride``). The kernel books steal at its next timer tick on that CPU,
    in steps of 1 / USER_HZ, so a block's window is taken wide: the block and one on each side
    (with ``stride`` 1, ticks k-1 .. k+1), known two blocks later. :meth:`mark` takes a tick's
    missed deadlines, :meth:`boundary` the reading at the start of a block. Counted in ticks:
    ``windows`` the ticks judged, ``with_steal`` those whose window had steal (the base rate),
    ``missed`` the ticks with a missed deadline judged, ``missed_with_steal`` those among them with
    steal, and ``missed_ms`` the [tick, steal ms in its window] of the first ``kept`` missed ticks.
    """

    def __init__(self, kept: int, stride: int = 1) -> None:
        self.kept, self.stride = kept, stride
        self._readings: collections.deque[tuple[int, float]] = collections.deque(maxlen=4)
        self._pending: set[int] = set()
        self.windows = self.with_steal = self.missed = self.missed_with_steal = 0
        self.missed_ms: list[list] = []

    def due(self, tick: int) -> bool:
        """Whether tick ``tick`` starts a block (its boundary takes a reading)."""
        return tick % self.stride == 0

    def mark(self, tick: int) -> None:
        """Tick ``tick`` missed a deadline (once per tick is enough; more are ignored)."""
        self._pending.add(tick)

    def boundary(self, tick: int, steal_s: float | None) -> None:
        """The steal reading (s since boot, or None) at the start of tick ``tick`` (:meth:`due`)."""
        if steal_s is None:
            return
        readings, stride = self._readings, self.stride
        if readings and readings[-1][0] != tick - stride:
            readings.clear()  # a gap in the boundaries (not ticking): start the windows afresh
        readings.append((tick, steal_s))
        if len(readings) < 4:
            return
        first = tick - 2 * stride  # the block judged: ticks first .. first + stride - 1
        ms = round((readings[3][1] - readings[0][1]) * 1e3, 1)
        self.windows += stride
        self.with_steal += stride if ms > 0 else 0
        for judged in sorted(t for t in self._pending if first <= t < first + stride):
            self.missed += 1
            self.missed_with_steal += ms > 0
            if len(self.missed_ms) < self.kept:
                self.missed_ms.append([judged, ms])
        if self._pending:
            self._pending = {t for t in self._pending if t >= first + stride}  # judged, or never (no readings then)

    def figures(self) -> dict:
        """The counters and the kept ticks, for Status ``detail["steal"]``; ``window_ticks``: the
        ticks a window spans (3 ``stride``)."""
        return {"ticks": self.windows, "ticks_with_steal": self.with_steal, "missed_ticks": self.missed,
                "missed_ticks_with_steal": self.missed_with_steal, "missed_steal_ms": self.missed_ms,
                "window_ticks": 3 * self.stride}
