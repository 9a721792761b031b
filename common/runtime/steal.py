"""The CPU time a hypervisor took from this machine (``steal``), cheap enough to read every tick.

On a virtual machine the host may run other work on this machine's CPUs. Linux counts that time,
per CPU, as ``steal`` in ``/proc/stat`` (the 8th value of a ``cpuN`` line, in ``USER_HZ`` ticks, so
its resolution is 1 / USER_HZ s, 10 ms at the usual 100). While the host takes a core, a real-time
chain misses deadlines whatever its code does, so the sim reads the steal at every realtime tick and
says which of its missed deadlines had steal around them (:class:`StealWindows`). Linux only;
elsewhere every reading is None.
"""

from __future__ import annotations

import collections
import os

USER_HZ = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
PROC_STAT = "/proc/stat"
_READ_BYTES = 1 << 16  # the cpu lines come first; 64 KiB holds them for hundreds of CPUs


def parse_steal_ticks(text: bytes) -> int | None:
    """Steal summed over the ``cpuN`` lines of a ``/proc/stat`` text, in USER_HZ ticks; None if
    there is none (not Linux, or a kernel without the field)."""
    total, found = 0, False
    for line in text.split(b"\n"):
        if not line.startswith(b"cpu"):
            break  # the cpu lines come first
        fields = line.split()
        if fields[0] != b"cpu" and len(fields) > 8:
            total += int(fields[8])
            found = True
    return total if found else None


class StealClock:
    """Steal since boot, summed over the CPUs, from a ``/proc/stat`` kept open (one ``pread`` and
    a parse per reading: about 10-15 µs). ``seconds()`` is None where the steal is unknown."""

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
    """Steal around every tick, from one cumulative reading per tick boundary.

    Tick k runs from boundary k to boundary k+1. The kernel books steal at its next timer tick on
    that CPU, in steps of 1 / USER_HZ, so a tick's window is taken wide: ticks k-1 .. k+1 (boundaries
    k-1 and k+2), known two ticks after tick k. :meth:`mark` takes a tick's missed deadlines,
    :meth:`boundary` the reading at the start of each tick. ``windows`` counts the ticks judged,
    ``with_steal`` those whose window had steal (the base rate), ``missed`` the ticks with a
    missed deadline judged, ``missed_with_steal`` those among them with steal, and ``missed_ms``
    the [tick, steal ms in its window] of the first ``kept`` missed ticks.
    """

    def __init__(self, kept: int) -> None:
        self.kept = kept
        self._readings: collections.deque[tuple[int, float]] = collections.deque(maxlen=4)
        self._pending: set[int] = set()
        self.windows = self.with_steal = self.missed = self.missed_with_steal = 0
        self.missed_ms: list[list] = []

    def mark(self, tick: int) -> None:
        """Tick ``tick`` missed a deadline (once per tick is enough; more are ignored)."""
        self._pending.add(tick)

    def boundary(self, tick: int, steal_s: float | None) -> None:
        """The steal reading (s since boot, or None) at the start of tick ``tick``."""
        if steal_s is None:
            return
        readings = self._readings
        if readings and readings[-1][0] != tick - 1:
            readings.clear()  # a gap in the boundaries (not ticking): start the windows afresh
        readings.append((tick, steal_s))
        if len(readings) < 4:
            return
        judged = tick - 2  # the window of ticks judged-1 .. judged+1
        ms = round((readings[3][1] - readings[0][1]) * 1e3, 1)
        self.windows += 1
        self.with_steal += ms > 0
        if judged in self._pending:
            self._pending.discard(judged)
            self.missed += 1
            self.missed_with_steal += ms > 0
            if len(self.missed_ms) < self.kept:
                self.missed_ms.append([judged, ms])
        for old in [t for t in self._pending if t < judged]:  # never judged (no readings then)
            self._pending.discard(old)

    def figures(self) -> dict:
        """The counters and the kept ticks, for Status ``detail["steal"]``."""
        return {"ticks": self.windows, "ticks_with_steal": self.with_steal, "missed_ticks": self.missed,
                "missed_ticks_with_steal": self.missed_with_steal, "missed_steal_ms": self.missed_ms}
