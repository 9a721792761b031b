"""What the machine gave a run: load average and the CPU time a hypervisor took (``steal``).

On a virtual machine the host may run other work on this machine's CPUs. Linux counts that time,
per CPU, as ``steal`` in ``/proc/stat`` (read by :mod:`common.runtime.steal`).
While the host takes a share of every core, a real-time chain misses deadlines whatever its code
does: on the 2-core development VM, 28 realtime demos in a row with at most 20 ms of steal each
missed nothing, and the same demo with 11-13 s of steal in its 22 s missed 1,200-1,500 segment-ticks
(`docs/realtime-chain.md`, 2026-12-20). So the demo's summary and the benchmark report give the steal next to the
figures it can explain. Linux only; elsewhere the steal is None.
"""

from __future__ import annotations

import os
import time

from common.runtime.steal import steal_seconds

STEAL_NOTE_PERCENT = 2.0
"""Host steal (% of a run's CPU time) from which missed deadlines point at the hypervisor: the demo
says so, the benchmark's targets note it, the realtime tests count such a run as an expected failure."""


def load_average_1min() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


class HostMeter:
    """Load average and steal over a window: create it at the start, :meth:`figures` at the end."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()
        self._steal0 = steal_seconds()
        self._load0 = load_average_1min()

    def figures(self) -> dict:
        """``cpus``; ``load_avg_1min`` (start, end); ``steal_s`` (CPU seconds the host took in the
        window) and ``steal_percent`` (of the window's CPU time, every CPU counted), None where unknown."""
        wall = max(time.monotonic() - self._t0, 1e-9)
        now = steal_seconds()
        steal = None if now is None or self._steal0 is None else round(now - self._steal0, 2)
        cpus = os.cpu_count() or 1
        return {"cpus": cpus, "load_avg_1min": [self._load0, load_average_1min()], "steal_s": steal,
                "steal_percent": None if steal is None else round(100.0 * steal / (wall * cpus), 1)}
