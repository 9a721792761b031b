"""What the machine gave a run: load average, the CPU time a hypervisor took (``steal``) and how fast
a core ran (the speed probe).

On a virtual machine the host may run other work on this machine's CPUs. Linux counts that time,
per CPU, as ``steal`` in ``/proc/stat`` (read by :mod:`common.runtime.steal`).
While the host takes a share of every core, a real-time chain misses deadlines whatever its code
does: on the 2-core development VM, 28 realtime demos in a row with at most 20 ms of steal each
missed nothing, and the same demo with 11-13 s of steal in its 22 s missed 1,200-1,500 segment-ticks
(`docs/realtime-chain.md`, 2026-12-20). So the demo's summary and the benchmark report give the steal next to the
figures it can explain. Linux only; elsewhere the steal is None.

A host can also slow a core down without taking it: a vCPU that shares a physical core with another
guest's thread (SMT) runs, and books no steal, at a fraction of its speed. On the development VM a
fixed pure-Python loop took 128-269 ns per iteration within a minute, at 0 % steal and nothing else
running (`docs/realtime-chain.md`, 2026-12-23), and every CPU figure moves with it. So
:class:`HostMeter` can also time that loop now and then (:class:`SpeedProbe`): the figures then say
how fast the machine ran while they were taken. The loop runs on warm caches; a chain's tick (thread
wake-ups, cold caches) can slow down beyond what the probe shows (the same doc, tenth session).
"""

from __future__ import annotations

import os
import threading
import time

from common.runtime.steal import steal_seconds

STEAL_NOTE_PERCENT = 2.0
"""Host steal (% of a run's CPU time) from which missed deadlines point at the hypervisor: the demo
says so, the benchmark's targets note it, the realtime tests count such a run as an expected failure."""


SPEED_PROBE_OPS = 10_000
"""Iterations of the speed probe's loop: about 1.3-2.7 ms of CPU on the development VM."""
SPEED_PROBE_PERIOD_S = 1.0
"""Pause between two probes, s: the probe takes about 0.2 % of one core."""


def probe_ns_per_op(ops: int = SPEED_PROBE_OPS) -> float:
    """CPU time per iteration of a fixed pure-Python loop, ns: the speed of the core it ran on.

    Timed on the thread's CPU clock, so time the thread spent preempted does not count: a higher
    figure means a slower core (or a host that slows it), not a busier machine."""
    t0 = time.thread_time_ns()
    acc = 0
    for i in range(ops):
        acc += i * i % 7
    return (time.thread_time_ns() - t0) / ops


class SpeedProbe:
    """:func:`probe_ns_per_op` every ``period_s`` in a daemon thread, from creation to :meth:`stop`."""

    def __init__(self, period_s: float = SPEED_PROBE_PERIOD_S, ops: int = SPEED_PROBE_OPS) -> None:
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(period_s, ops), name="speed-probe", daemon=True)
        self._thread.start()

    def _run(self, period_s: float, ops: int) -> None:
        while True:
            self.samples.append(probe_ns_per_op(ops))
            if self._stop.wait(period_s):
                return

    def stop(self) -> dict | None:
        """End the probe (idempotent); ``{"p50", "min", "max"}`` ns per iteration and ``n`` probes, or
        None without a probe."""
        self._stop.set()
        self._thread.join()
        xs = sorted(self.samples)
        if not xs:
            return None
        return {"p50": round(xs[len(xs) // 2], 1), "min": round(xs[0], 1), "max": round(xs[-1], 1), "n": len(xs)}


def speed_text(speed: dict | None) -> str:
    """``a Python loop at 131 ns/iteration (p50; 128-259 over 18 probes)``, or "" without figures."""
    if not speed:
        return ""
    return (f"a Python loop at {speed['p50']:g} ns/iteration (p50; {speed['min']:g}-{speed['max']:g} "
            f"over {speed['n']} probe{'s' if speed['n'] != 1 else ''})")


def load_average_1min() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


class HostMeter:
    """Load average and steal over a window: create it at the start, :meth:`figures` at the end.
    With ``speed``, also the core's speed over the window (a :class:`SpeedProbe`, ended by
    :meth:`figures`)."""

    def __init__(self, speed: bool = False) -> None:
        self._t0 = time.monotonic()
        self._steal0 = steal_seconds()
        self._load0 = load_average_1min()
        self._speed = SpeedProbe() if speed else None

    def figures(self) -> dict:
        """``cpus``; ``load_avg_1min`` (start, end); ``steal_s`` (CPU seconds the host took in the
        window) and ``steal_percent`` (of the window's CPU time, every CPU counted), None where unknown;
        with the speed probe, ``speed_ns_per_op`` (:meth:`SpeedProbe.stop`)."""
        wall = max(time.monotonic() - self._t0, 1e-9)
        now = steal_seconds()
        steal = None if now is None or self._steal0 is None else round(now - self._steal0, 2)
        cpus = os.cpu_count() or 1
        out = {"cpus": cpus, "load_avg_1min": [self._load0, load_average_1min()], "steal_s": steal,
               "steal_percent": None if steal is None else round(100.0 * steal / (wall * cpus), 1)}
        if self._speed is not None:
            out["speed_ns_per_op"] = self._speed.stop()
        return out
