"""CPU time per process from ``/proc`` over a window, and the budgets issue 11 sets for it.

:class:`CpuMeter` reads ``utime + stime`` (all threads) of named processes at ``start()`` and
``stop()``; percentages are of one core (100 = one core busy for the whole window, so a 2-core
machine has 200). :func:`budget_groups` sums them into the two groups the realtime budget names:
the **control chain** (sim, encoders, controllers, trajectory generator, external encoders) and the
**observers** (logger, the demo's recorder, router, planner). Used by ``clarkeflow demo`` (the
summary's ``cpu``) and ``clarkeflow bench``. Linux only; elsewhere a process reads as unknown.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from common.runtime.steal import USER_HZ

CHAIN_ROLES = ("sim", "encoder", "controller", "trajectory", "external")
"""Service roles of the control chain (a process name's first part: ``encoder/2`` -> ``encoder``)."""
OBSERVER_ROLES = ("logger", "demo", "router", "planner")
"""Roles of the observers: the planner plans once per move, ``demo`` is the demo's own process
(its recorder and progress line)."""
BUDGET_PERCENT = {"chain": 35.0, "observers": 25.0}
"""Issue 11's budgets at 100 Hz x 4 segments, realtime, steady state (% of one core)."""


def role_of(name: str) -> str:
    """``encoder/2`` -> ``encoder``; ``external/0`` -> ``external``."""
    return name.split("/")[0]


def budget_groups(percent: dict[str, float]) -> dict[str, float | None]:
    """``{"chain": %, "observers": %}`` summed from per-process percentages (None: none measured)."""
    out: dict[str, float | None] = {}
    for group, roles in (("chain", CHAIN_ROLES), ("observers", OBSERVER_ROLES)):
        values = [v for name, v in percent.items() if name != "total" and role_of(name) in roles]
        out[group] = round(sum(values), 1) if values else None
    return out


def _stat_seconds(raw: str) -> float:
    """utime + stime (s) of a ``/proc/.../stat`` text."""
    fields = raw[raw.rindex(")") + 2:].split()  # after "pid (comm) "; fields[0] is the state
    return (int(fields[11]) + int(fields[12])) / USER_HZ  # utime, stime (fields 14, 15 of stat)


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a process (all its threads) in s, from /proc/<pid>/stat."""
    try:
        return _stat_seconds(Path(f"/proc/{pid}/stat").read_text())
    except OSError:
        return None


def thread_cpu_seconds(pid: int) -> dict[str, float]:
    """CPU time (s) of a process split by thread: ``main`` (the service loop, tid = pid), ``python``
    (other Python threads: Zenoh callbacks, heartbeat, health checker) and ``zenoh`` (Zenoh's Rust
    runtime threads rx-*, tx-*, net-*, acc-*, app-*)."""
    out = {"main": 0.0, "python": 0.0, "zenoh": 0.0}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            comm = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
            raw = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue  # the thread ended
        secs = _stat_seconds(raw)
        group = "main" if tid == str(pid) else ("python" if comm.startswith("python") else "zenoh")
        out[group] += secs
    return out


class CpuMeter:
    """CPU percent (of one core) per named process over a window: ``start()``, then ``stop()``.

    ``threads`` also splits each process's time by thread group (:func:`thread_cpu_seconds`, in
    :attr:`thread_seconds`): one ``/proc`` read per thread instead of one per process, so the demo,
    which reads while the chain runs, leaves it off."""

    def __init__(self, pids: dict[str, int], threads: bool = True) -> None:
        self.pids = dict(pids)
        self.threads = threads
        self._t0 = 0.0
        self._c0: dict[str, float | None] = {}
        self.wall_s = 0.0
        self.seconds: dict[str, float] = {}
        self.thread_seconds: dict[str, dict[str, float]] = {}
        self._th0: dict[str, dict[str, float]] = {}

    def start(self) -> None:
        self._c0 = {name: cpu_seconds(pid) for name, pid in self.pids.items()}
        if self.threads:
            self._th0 = {name: thread_cpu_seconds(pid) for name, pid in self.pids.items()}
        self._t0 = time.monotonic()

    def stop(self) -> dict[str, float]:
        c1 = {name: cpu_seconds(pid) for name, pid in self.pids.items()}
        self.wall_s = max(time.monotonic() - self._t0, 1e-9)
        self.seconds = {name: c1[name] - self._c0[name] for name in self.pids
                        if c1.get(name) is not None and self._c0.get(name) is not None}
        if self.threads:
            th1 = {name: thread_cpu_seconds(pid) for name, pid in self.pids.items()}
            self.thread_seconds = {name: {g: th1[name][g] - self._th0[name][g] for g in th1[name]}
                                   for name in self.pids if name in self.seconds}
        return self.percent()

    def percent(self) -> dict[str, float]:
        out = {name: round(100.0 * s / self.wall_s, 1) for name, s in self.seconds.items()}
        out["total"] = round(sum(100.0 * s / self.wall_s for s in self.seconds.values()), 1)
        return out
