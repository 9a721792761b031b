"""A clean stop at any moment: every service exits 0 soon after SIGINT/SIGTERM, whatever it is doing,
and ``clarkeflow up`` then exits 0.

- **Random moments, every service:** the whole realtime system (logger with a recording, sim,
  K encoders and controllers, trajectory, planner moving forever) runs under
  :class:`services.tools.launcher.Supervisor` as ``clarkeflow up`` runs it. Each round gives every
  process one SIGINT or SIGTERM (drawn from a seeded generator) at a random moment: in *start-up*
  rounds within the first seconds after all are spawned at once (the interpreter starting, imports,
  the session opening, latched fetches, the sim waiting for its controllers, the tick-0
  handshake), in *moving* rounds once the first move is planned (mid-move, the planner sleeping
  until the next move's start, the logger flushing, peers vanishing around them). Every exit is
  counted: its code and the time from the signal to the exit.
- **Blocked in a Zenoh query:** the planner's latched fetch of the plan is left hanging by a
  queryable that never replies; a SIGTERM then still ends it at once.
- **``up`` itself:** SIGTERM, SIGINT, or SIGINT to the whole process group (Ctrl-C in a terminal,
  so every child gets SIGINT and then the launcher's SIGTERM) at a random moment: ``up`` exits 0
  and leaves no process behind.

The issue's target is exit 0 within :data:`TARGET_S` (1 s) in every trial. Exit codes are checked
strictly. Times are reported (``-s``: counts over the target, p50 and max, with the load
average); on a 2-core machine shared with other jobs a process at ``nice 15`` can wait seconds
for a core, so the assertion on time is the generous :data:`BOUND_S`, well under the
supervisor's SIGKILL grace (5 s).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh

from common.runtime.node import Node, alive_services
from common.runtime.session import zenoh_config
from common.wire.config import BusSettings
from common.wire.keys import Keys
from services.tools.launcher import STOP_GRACE_S, Supervisor, load_launch
from tests.integration.harness import DEMO_CONFIG, ROOT, wait_until

pytestmark = pytest.mark.slow

TARGET_S = 1.0
"""The issue's bound on the time from SIGINT/SIGTERM to the exit, s."""
BOUND_S = 3.0
"""What the test asserts on a loaded shared machine, s (below the supervisor's 5 s grace)."""
START_ROUNDS = 3
MOVING_ROUNDS = 3
START_SPAN_S = 3.0
"""Start-up rounds: each process is signalled at a uniform moment in [0, this] after the spawn, s."""
MOVING_SPAN_S = 1.5
"""Moving rounds: uniform in [0, this] after the first plan is out, s."""
UP_TRIALS = 6
UP_SPAN_S = 8.0


def system_specs(endpoint: str, rrd: Path) -> list:
    """deploy/launch.toml as ``clarkeflow up`` runs it, realtime, moving forever, never restarted."""
    specs = []
    for s in load_launch(ROOT / "deploy" / "launch.toml", 4):
        args = s.args + (("--moves", "0") if s.service == "planner" else ()) + \
            (("--rrd", str(rrd)) if s.service == "logger" else ())
        specs.append(replace(s, connect=(endpoint,), args=args, restart="never"))
    return specs


def signal_and_time(plan: list[tuple[float, object, int]], t0: float) -> list[dict]:
    """Send each ``(moment, proc, signal)`` at ``t0 + moment``; the exit code and time of each."""
    plan = sorted(plan, key=lambda x: x[0])
    pending, results = [], []
    deadline = t0 + max(m for m, _, _ in plan) + 2 * STOP_GRACE_S
    while (plan or pending) and time.monotonic() < deadline:
        now = time.monotonic()
        while plan and now >= t0 + plan[0][0]:
            moment, proc, sig = plan.pop(0)
            proc.popen.send_signal(sig)
            pending.append((moment, proc, sig, time.monotonic()))
        for item in list(pending):
            moment, proc, sig, sent = item
            code = proc.popen.poll()
            if code is not None:
                results.append({"name": proc.spec.name, "at_s": round(moment, 3), "signal": signal.Signals(sig).name,
                                "exit": code, "stop_s": round(time.monotonic() - sent, 3)})
                pending.remove(item)
        time.sleep(0.002)
    for moment, proc, sig, sent in pending:
        results.append({"name": proc.spec.name, "at_s": round(moment, 3), "signal": signal.Signals(sig).name,
                        "exit": None, "stop_s": None})
    return results


class PlanSeen:
    """Whether the trajectory generator has published a plan (the first move is under way)."""

    def __init__(self, endpoint: str) -> None:
        self.session = zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))
        self.seen = threading.Event()
        self._sub = self.session.declare_subscriber(Keys("demo").plan, lambda sample: self.seen.set())

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def run_round(endpoint: str, tmp_path: Path, rng: random.Random, moving: bool, log) -> list[dict]:
    rrd = tmp_path / f"run-{rng.random():.6f}.rrd"
    sup = Supervisor(system_specs(endpoint, rrd), str(DEMO_CONFIG), log=lambda text: log.write(f"[up] {text}\n"),
                     stdout=log, env={"PYTHONPATH": str(ROOT)})
    plan_seen = PlanSeen(endpoint) if moving else None
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        sup.start_all()
        t0 = time.monotonic()
        if moving:
            assert plan_seen.seen.wait(120), "the first move was never planned"
            t0 = time.monotonic()
        span = MOVING_SPAN_S if moving else START_SPAN_S
        plan = [(rng.uniform(0.0, span), p, rng.choice((signal.SIGINT, signal.SIGTERM))) for p in sup.procs]
        results = signal_and_time(plan, t0)
    finally:
        sup.stop_all(grace_s=STOP_GRACE_S)
        os.chdir(cwd)
        if plan_seen is not None:
            plan_seen.close()
    for r in results:
        r["round"] = "moving" if moving else "start-up"
    return results


def stop_figures(results: list[dict]) -> dict:
    times = sorted(r["stop_s"] for r in results if r["stop_s"] is not None)
    return {"trials": len(results), "not_exit_0": sum(r["exit"] != 0 for r in results),
            f"over_{TARGET_S:g}_s": sum(t > TARGET_S for t in times),
            "p50_s": times[len(times) // 2] if times else None, "max_s": times[-1] if times else None,
            "load_avg_1min": round(os.getloadavg()[0], 2)}


def test_every_service_exits_0_at_random_moments_of_start_up_and_of_a_move(endpoint, tmp_path, figure):
    rng = random.Random(1714)
    results = []
    with open(tmp_path / "services.log", "w") as log:
        for i in range(START_ROUNDS + MOVING_ROUNDS):
            results += run_round(endpoint, tmp_path, rng, moving=i % 2 == 1, log=log)
    services_figure = stop_figures(results)
    services_figure["slowest"] = sorted(results, key=lambda r: -(r["stop_s"] or 1e9))[:3]
    figure("services", **services_figure)
    bad = [r for r in results if r["exit"] != 0 or r["stop_s"] > BOUND_S]
    assert not bad, ("\n".join(map(str, bad)), services_figure,
                     (tmp_path / "services.log").read_text()[-3000:])
    services = {r["name"] for r in results}
    assert len(services) == 12 and {r["round"] for r in results} == {"start-up", "moving"}


def test_a_stop_does_not_wait_for_a_latched_query_that_hangs(endpoint, tmp_path, figure):
    """The planner's fetch of the latched plan is answered by nobody (the queryable keeps the
    query, as a frozen publisher would): its ``wait_latched`` would wait 2 x 2 s; SIGTERM ends it."""
    keys = Keys("demo")
    session = zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))
    held = []
    queryable = session.declare_queryable(keys.plan, held.append)  # never replies, never releases
    with open(tmp_path / "planner.log", "w") as log, \
            Node("probe", BusSettings(mode="client", connect=(endpoint,)), handle_signals=False,
                 watch_peers=False) as probe:
        p = subprocess.Popen([sys.executable, "-m", "services.cli", "planner", "--config", str(DEMO_CONFIG),
                              "--connect", endpoint], cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log,
                             stderr=subprocess.STDOUT)
        try:
            wait_until(lambda: held, 60, poll=0.01, what="the planner's latched query")
            assert "planner" in alive_services(probe.session, probe.keys)
            sent = time.monotonic()
            p.send_signal(signal.SIGTERM)
            code = p.wait(2 * STOP_GRACE_S)
            stop_s = time.monotonic() - sent
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    held.clear()
    queryable.undeclare()
    session.close()
    figure("planner in a hanging query", exit=code, stop_s=round(stop_s, 3))
    assert code == 0 and stop_s < BOUND_S, (code, stop_s, (tmp_path / "planner.log").read_text())


def up_processes(endpoint: str) -> list[int]:
    """Pids of every process started with ``--connect endpoint`` (the launcher's children)."""
    pids = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if b"--connect\x00" + endpoint.encode() in (entry / "cmdline").read_bytes():
                    pids.append(int(entry.name))
            except OSError:
                continue
    return pids


def test_up_exits_0_on_sigint_or_sigterm_at_any_moment(endpoint, tmp_path, figure):
    rng = random.Random(2417)
    launch = tmp_path / "launch.toml"
    launch.write_text((ROOT / "deploy" / "launch.toml").read_text().replace(
        'name = "logger"', f'name = "logger"\nargs = ["--rrd", "{tmp_path / "run.rrd"}"]'))
    how = ["SIGTERM", "SIGINT", "SIGINT to the group"]
    trials = []
    for i in range(UP_TRIALS):
        kind, moment = how[i % len(how)], rng.uniform(0.0, UP_SPAN_S)
        with open(tmp_path / f"up-{i}.log", "w") as log:
            p = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--config", str(DEMO_CONFIG),
                                  "--launch", str(launch), "--connect", endpoint, "--moves", "0"],
                                 cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                 start_new_session=True)
            try:
                time.sleep(moment)  # the random moment of the fault, not a synchronisation
                sent = time.monotonic()
                if kind == "SIGINT to the group":
                    os.killpg(p.pid, signal.SIGINT)
                else:
                    p.send_signal(getattr(signal, kind))
                code = p.wait(4 * STOP_GRACE_S)
                stop_s = time.monotonic() - sent
            finally:
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait()
        left = up_processes(endpoint)
        for pid in left:
            os.kill(pid, signal.SIGKILL)
        trials.append({"how": kind, "at_s": round(moment, 3), "exit": code, "stop_s": round(stop_s, 3),
                       "left": left})
    figure("up", trials=trials, load_avg_1min=round(os.getloadavg()[0], 2))
    bad = [t for t in trials if t["exit"] != 0 or t["left"]]
    assert not bad, (bad, "\n".join(f"--- up-{i}.log\n" + (tmp_path / f"up-{i}.log").read_text()[-3000:]
                                     for i, t in enumerate(trials) if t in bad))
