"""One run of the whole control chain (real processes) with the probed sim; shared by the
``realtime`` and ``lockstep`` sections.

Starts a router, then one encoder and one controller per segment, the trajectory generator and
the planner (``--moves 0``: it keeps issuing moves, so the robot moves all the time), waits until
all are alive, and only then the sim (``services.tools.bench.sim_probe``, ``--max-ticks N``), so no tick is
lost to a service still starting. CPU per process is read from /proc over the ticking window.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from common.wire.config import load_config
from services.tools.process_cpu import CpuMeter
from services.tools.bench.system import System, by_group_ms_per_tick, by_role_ms_per_tick, summary, wait_file

START_TIMEOUT_S = 120.0


@dataclass
class ChainRun:
    """What one run measured (times in the sim's perf_counter ns)."""

    segments: int
    n: int
    dt: float
    lockstep: bool
    ticks: int
    missed: int
    pub_ns: list[int]
    commands: list[tuple[int, int, int, int, int]]
    end_ns: int
    cpu_percent: dict[str, float]
    cpu_seconds: dict[str, float]
    cpu_wall_s: float
    thread_seconds: dict[str, dict[str, float]] = field(default_factory=dict)
    idle_cpu_percent: dict[str, float] = field(default_factory=dict)
    pub_wall_ns: list[int] = field(default_factory=list)
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    steal: dict | None = None
    """Realtime: the sim's steal around each tick (:class:`common.runtime.steal.StealWindows`)."""

    def warmup(self, fraction: float = 0.1, minimum: int = 5) -> int:
        return min(max(minimum, int(len(self.pub_ns) * fraction)), max(0, len(self.pub_ns) - 2))

    def command_latency_us(self, skip: int = 0, arrival: bool = False) -> list[float]:
        """Per command: taken by the sim's loop (or, with ``arrival``, received by its Zenoh
        callback) minus its tick's publish time (µs), for ticks >= ``skip``."""
        i = 3 if arrival else 2
        return [(c[i] - self.pub_ns[c[0]]) / 1e3 for c in self.commands if skip <= c[0] < len(self.pub_ns)]

    def tick_latency_us(self, skip: int = 0) -> tuple[list[float], int]:
        """Per tick: all K commands taken by the sim minus publish time (µs); and the number of
        ticks with a command missing."""
        last: dict[int, int] = {}
        count: dict[int, int] = {}
        for t, _, ns, *_ in self.commands:
            last[t] = max(last.get(t, 0), ns)
            count[t] = count.get(t, 0) + 1
        out, incomplete = [], 0
        for t in range(skip, len(self.pub_ns)):
            if count.get(t, 0) >= self.segments:
                out.append((last[t] - self.pub_ns[t]) / 1e3)
            else:
                incomplete += 1
        return out, incomplete

    def latency_split_us(self, skip: int = 0) -> tuple[list[float], list[float]]:
        """Per command: (sim publish -> controller publish, controller publish -> sim callback) in µs.

        The first leg is two hops (sim -> encoder -> controller) plus the encoder's and the
        controller's work; the second is one hop. Wall clocks of one host; commands without a
        stamp are left out.
        """
        up, down = [], []
        if not self.pub_wall_ns:
            return up, down
        for t, _, _, arrived, stamp in self.commands:
            if skip <= t < len(self.pub_wall_ns) and stamp:
                leg1 = (stamp - self.pub_wall_ns[t]) / 1e3
                up.append(leg1)
                down.append((arrived - self.pub_ns[t]) / 1e3 - leg1)
        return up, down

    def ticks_per_s(self, skip: int) -> float:
        span = (self.pub_ns[-1] - self.pub_ns[skip]) / 1e9
        return (len(self.pub_ns) - 1 - skip) / span if span > 0 else float("nan")

    def tick_period_ms(self, skip: int) -> dict:
        periods = [(b - a) / 1e6 for a, b in zip(self.pub_ns[skip:], self.pub_ns[skip + 1:])]
        return summary(periods, 3)

    def cpu_by_role_ms_per_tick(self) -> dict[str, dict[str, float]]:
        """CPU ms per tick per service role (mean over the K encoders / controllers), split into
        the service loop (``main``), other Python threads (``python``) and Zenoh (``zenoh``)."""
        return by_role_ms_per_tick(self.thread_seconds, len(self.pub_ns))

    def cpu_by_group_ms_per_tick(self) -> dict[str, float]:
        """CPU ms per tick of the whole chain per thread group (``main``, ``python``, ``zenoh``), the router left out."""
        return by_group_ms_per_tick({n: g for n, g in self.thread_seconds.items() if n != "router"}, len(self.pub_ns))

    def cpu_ms_per_tick_by_service(self) -> dict[str, float]:
        """CPU ms per tick per service (process level, summed over the K encoders / controllers)."""
        ticks = max(1, len(self.pub_ns))
        out: dict[str, float] = {}
        for name, secs in self.cpu_seconds.items():
            role = name.split("/")[0]
            out[role] = out.get(role, 0.0) + 1e3 * secs / ticks
        return {k: round(v, 3) for k, v in out.items()}

    def cpu_ms_per_tick(self) -> dict[str, float]:
        ticks = max(1, len(self.pub_ns))
        per = {name: round(1e3 * s / ticks, 3) for name, s in self.cpu_seconds.items()}
        per["total"] = round(sum(per.values()), 3)
        return per


def run_chain(config_path: Path, log_dir: Path, *, lockstep: bool, max_ticks: int,
              run_timeout_s: float, on_start: Callable[[dict[str, int]], None] | None = None,
              idle_s: float = 0.0, env: dict[str, str] | None = None,
              service_module: str = "services.cli", secure_dir: Path | None = None,
              service_args: tuple[str, ...] = ()) -> ChainRun:
    """Run the chain on ``config_path`` for ``max_ticks`` ticks; see the module docstring.

    ``on_start(pids)`` is called when tick 0 is out (the profiler attaches there). With
    ``idle_s`` > 0 the CPU of the services is also measured for that long before the sim starts
    (no ticks: heartbeats, health watching and the router only), in ``idle_cpu_percent``.
    ``env`` and ``service_module`` start the services differently (services.tools.bench.experiment).
    ``secure_dir`` runs everything in secure mode with that keystore (router included);
    ``service_args`` go to every service and the sim (e.g. ``("--mode", "client")``).
    """
    config = load_config(config_path)
    K = config.K
    probe = log_dir / "probe.json"
    for stale in (probe, Path(f"{probe}.started"), Path(f"{probe}.tmp")):
        stale.unlink(missing_ok=True)  # a reused log dir must not satisfy the waits below
    # secure and client mode route the chain's hops through the router: it relays at the chain's priority
    relays_chain = secure_dir is not None or "client" in service_args
    with System(log_dir, config_path, secure_dir=secure_dir, router_realtime=relays_chain and not lockstep) as system:
        start = lambda service, *a, **kw: system.start_service(service, *a, *service_args,  # noqa: E731
                                                                module=service_module, env=env, **kw)
        for k in range(K):
            start("encoder", segment=k)
            start("controller", segment=k)
        start("trajectory")
        start("planner", "--moves", "0")
        wanted = {f"encoder/{k}" for k in range(K)} | {f"controller/{k}" for k in range(K)} | {"trajectory", "planner"}
        system.wait_alive(wanted, timeout=START_TIMEOUT_S)
        idle: dict[str, float] = {}
        if idle_s > 0:
            time.sleep(min(1.0, idle_s))  # start-up work (imports, latched queries) settles
            meter = CpuMeter(system.pids())
            meter.start()
            time.sleep(idle_s)
            idle = meter.stop()
        sim_args = ["--probe-out", str(probe), "--", "--config", str(config_path), "--connect", system.endpoint,
                    "--max-ticks", str(max_ticks)] + (["--lockstep"] if lockstep else []) \
            + system.secure_args("sim") + list(service_args)
        system.start_module("sim", "services.tools.bench.sim_probe", *sim_args, env=env)
        if not wait_file(Path(f"{probe}.started"), START_TIMEOUT_S, system):
            raise RuntimeError(f"the sim published no tick: {system.tail('sim')}")
        cpu = CpuMeter(system.pids())
        cpu.start()
        if on_start is not None:
            on_start(system.pids())
        if not wait_file(probe, run_timeout_s, system, poll=0.05):
            raise RuntimeError(f"the run did not finish {max_ticks} ticks in {run_timeout_s} s: {system.tail('sim')}")
        percent = cpu.stop()
        time.sleep(0.05)
        codes = system.stop_all()
    data = json.loads(probe.read_text())
    return ChainRun(segments=K, n=config.segments[0].n, dt=config.sim.dt, lockstep=lockstep, ticks=data["ticks"],
                    missed=data["missed"], pub_ns=data["pub_ns"], commands=[tuple(c) for c in data["commands"]],
                    end_ns=data["end_ns"], pub_wall_ns=data.get("pub_wall_ns", []), cpu_percent=percent, cpu_seconds=dict(cpu.seconds), cpu_wall_s=cpu.wall_s,
                    thread_seconds=cpu.thread_seconds, idle_cpu_percent=idle,
                    exit_codes=codes, steal=data.get("steal"))
