"""User-space instructions per process over a window, from the CPU's counters (``perf stat``).

CPU time per tick on a shared virtual machine moves by 20-30 % from one minute to the next (the
host's load changes how many instructions a cycle retires); the count of instructions a process
executes does not: it is what a change to the code changes. ``instructions:u`` counts user space
only (Python, Zenoh's Rust, numpy, msgpack), which the virtualised counter's own bookkeeping at
every context switch (kernel side) does not inflate. Needs ``perf`` and a CPU whose counters the
kernel exposes (:func:`available`); the counting itself slows the processes (every context switch
saves and restores a counter), so take ticks per second from a run without it.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
from pathlib import Path

EVENT = "instructions:u"


def available() -> str:
    """'' if ``perf stat -e instructions:u`` counts here, else why not."""
    if shutil.which("perf") is None:
        return "perf is not installed"
    try:
        r = subprocess.run(["perf", "stat", "-x,", "-e", EVENT, "true"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.SubprocessError) as e:
        return f"perf stat failed: {e}"
    line = next((x for x in r.stderr.splitlines() if EVENT in x), "")
    if r.returncode != 0 or not line[:1].isdigit():
        return f"perf stat cannot count {EVENT}: {(line or r.stderr.strip())[:200]}"
    return ""


def parse_per_thread(text: str) -> dict[int, int]:
    """``perf stat -x, --per-thread`` output -> {tid: count}; rows that did not count are left out."""
    out: dict[int, int] = {}
    for line in text.splitlines():
        fields = line.split(",")
        if len(fields) < 4 or EVENT not in fields[3] or not fields[1].isdigit():
            continue
        comm_tid = fields[0]
        tid = comm_tid.rsplit("-", 1)[-1]
        if tid.isdigit():
            out[int(tid)] = out.get(int(tid), 0) + int(fields[1])
    return out


def threads_of(pid: int) -> list[int]:
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return []


class InstructionCounter:
    """User-space instructions per named process between :meth:`start` and :meth:`stop`.

    Counts the threads each process has at :meth:`start` (services start their threads before
    they are alive), through one ``perf stat --per-thread`` attached to all of them."""

    def __init__(self, pids: dict[str, int]) -> None:
        self.pids = dict(pids)
        self._owner: dict[int, str] = {}
        self._proc: subprocess.Popen | None = None
        self._out = Path(tempfile.mkstemp(prefix="perf-stat-", suffix=".txt")[1])

    def start(self) -> None:
        self._owner = {tid: name for name, pid in self.pids.items() for tid in threads_of(pid)}
        pids = ",".join(str(p) for p in self.pids.values())
        self._proc = subprocess.Popen(["perf", "stat", "-x,", "-e", EVENT, "--per-thread", "-p", pids,
                                       "-o", str(self._out)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)

    def stop(self) -> dict[str, int]:
        """{name: instructions} over the window (a process that exited early counts up to its exit)."""
        if self._proc is None:
            raise RuntimeError("InstructionCounter.stop() before start()")
        self._proc.send_signal(signal.SIGINT)
        try:
            _, err = self._proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            _, err = self._proc.communicate()
        text = self._out.read_text() if self._out.exists() else ""
        self._out.unlink(missing_ok=True)
        counts = parse_per_thread(text)
        if not counts:
            raise RuntimeError(f"perf stat counted nothing: {err.decode(errors='replace')[-300:]}")
        out = {name: 0 for name in self.pids}
        for tid, n in counts.items():
            name = self._owner.get(tid)
            if name is not None:
                out[name] += n
        return out


class CountFromTickZero:
    """An ``on_start`` hook of :func:`services.tools.bench.chain.run_chain`: counts every process of
    the run but the router (which the plain chain does not pass through) from tick 0 on."""

    def __init__(self) -> None:
        self._counter: InstructionCounter | None = None

    def __call__(self, pids: dict[str, int]) -> None:
        self._counter = InstructionCounter({name: pid for name, pid in pids.items() if name != "router"})
        self._counter.start()

    def stop(self) -> dict[str, int]:
        if self._counter is None:
            raise RuntimeError("the run never reached tick 0: nothing was counted")
        return self._counter.stop()


def per_tick_by_role(counts: dict[str, int], ticks: int) -> dict[str, float]:
    """Millions of instructions per tick per role (``encoder/2`` -> ``encoder``: the mean over its
    processes) and ``total`` (the sum over every process)."""
    roles: dict[str, list[int]] = {}
    for name, n in counts.items():
        roles.setdefault(name.split("/")[0], []).append(n)
    out = {role: round(sum(v) / len(v) / max(1, ticks) / 1e6, 4) for role, v in sorted(roles.items())}
    out["total"] = round(sum(counts.values()) / max(1, ticks) / 1e6, 4)
    return out
