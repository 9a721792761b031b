"""CPU scheduling of a service process, as control stacks do it (ros2_control runs its loop SCHED_FIFO).

The control chain (sim, encoders, controllers, trajectory generator, external encoders) asks for a
real-time policy (``SCHED_FIFO`` at ``[realtime] priority`` by default), optionally pinned to
``[realtime] cpus`` and with its memory locked (``mlockall``), **in realtime mode only**: a
lockstep chain never sleeps, and at a real-time priority it would take the CPU from everything
else (observers, the router) for as long as the run lasts. A chain service therefore applies its
policy when it learns the clock's mode (the sim at start, the others at the first Tick), to every
thread of the process (Zenoh's included). Observers (logger, planner, the demo's recorder) run at
``nice`` ``[realtime] observer_nice`` from the start, in both modes. Where the OS refuses (no
root, no ``CAP_SYS_NICE``, a container without real-time budget) the process keeps the default
policy with one clear warning; nothing else changes. Linux only; elsewhere a warning.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from collections.abc import Callable
from dataclasses import dataclass

from common.wire.config import Config

POLICIES = {"fifo": "SCHED_FIFO", "rr": "SCHED_RR", "other": "SCHED_OTHER"}
"""``[realtime] policy`` values and the ``os`` scheduling policy each names."""
_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class Scheduling:
    """What one process asks for: ``policy`` (a key of :data:`POLICIES`), ``priority`` (1-99 for
    fifo/rr), ``nice`` (for ``other``), ``cpus`` (affinity; empty = any), ``mlockall``."""

    policy: str = "other"
    priority: int = 0
    nice: int = 0
    cpus: tuple[int, ...] = ()
    mlockall: bool = False

    @classmethod
    def chain(cls, policy: str, priority: int, cpus: tuple[int, ...] = (), mlockall: bool = False) -> "Scheduling":
        """A service of the control chain."""
        return cls(policy=policy, priority=priority if policy != "other" else 0, cpus=cpus, mlockall=mlockall)

    @property
    def realtime_only(self) -> bool:
        """A real-time policy: applied only once the run is known to be realtime (not lockstep)."""
        return self.policy != "other"

    @classmethod
    def observer(cls, nice: int) -> "Scheduling":
        """An observer: default policy at a lower priority (``nice`` > 0)."""
        return cls(policy="other", nice=nice)

    @classmethod
    def from_config(cls, config: Config, role: str) -> "Scheduling":
        """The ``[realtime]`` scheduling of a ``"chain"`` or ``"observer"`` process."""
        r = config.realtime
        if role == "chain":
            return cls.chain(r.policy, r.priority, tuple(r.cpus), r.mlockall)
        if role == "observer":
            return cls.observer(r.observer_nice)
        raise ValueError(f"role: {role!r}, expected 'chain' or 'observer'")


@dataclass(frozen=True)
class Outcome:
    """What was applied (``summary``, for Status) and why not all of it (``warning``, "" if all)."""

    summary: dict
    warning: str = ""


def _threads() -> list[int]:
    """Kernel ids of every thread of this process (Linux: /proc/self/task), else just this one."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def _each_thread(set_one: Callable[[int], object]) -> None:
    """``set_one(tid)`` for every thread of this process; a thread that ended since the listing is
    skipped, any other OSError is raised."""
    for tid in _threads():
        try:
            set_one(tid)
        except ProcessLookupError:
            continue


def renice(nice: int) -> str:
    """Set every thread of the calling process to ``nice`` (threads created later inherit it);
    "" when done, else why not (lowering the value needs root or ``CAP_SYS_NICE``)."""
    try:
        _each_thread(lambda tid: os.setpriority(os.PRIO_PROCESS, tid, nice))
    except OSError as e:
        return f"nice {nice}: {e.strerror}"
    return ""


def apply_scheduling(s: Scheduling) -> Outcome:
    """Apply ``s`` to every thread of the calling process (threads created later inherit it)."""
    done: dict = {"policy": "other", "priority": 0, "nice": 0}
    problems = []
    if not hasattr(os, "sched_setscheduler"):
        return Outcome(done, "real-time scheduling is not available on this OS: default scheduling")
    if s.cpus:
        try:
            _each_thread(lambda tid: os.sched_setaffinity(tid, set(s.cpus)))
            done["cpus"] = sorted(os.sched_getaffinity(0))
        except OSError as e:
            problems.append(f"cpus {list(s.cpus)}: {e.strerror}")
    if s.policy != "other":
        policy = getattr(os, POLICIES[s.policy])
        try:
            _each_thread(lambda tid: os.sched_setscheduler(tid, policy, os.sched_param(s.priority)))
            done.update(policy=s.policy, priority=s.priority)
        except OSError as e:
            problems.append(f"{POLICIES[s.policy]} priority {s.priority}: {e.strerror} "
                            "(needs root or CAP_SYS_NICE; see README, Real-time scheduling)")
    if s.nice:
        why = renice(s.nice)
        if why:
            problems.append(why)
        else:
            done["nice"] = os.getpriority(os.PRIO_PROCESS, 0)
    if s.mlockall:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            done["mlockall"] = True
        else:
            problems.append(f"mlockall: {os.strerror(ctypes.get_errno())}")
    warning = "scheduling: " + "; ".join(problems) + ": running with default scheduling for those" if problems else ""
    return Outcome(done, warning)
