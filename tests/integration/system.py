"""Helpers for the issue-3 system tests: deterministic start, per-tick streams, run checks, @errors log.

Everything here asserts on decoded messages recorded by :class:`services.tools.recorder.Recorder` through
the test's own Zenoh session, never on stdout.
"""

from __future__ import annotations

import os
import subprocess
import threading

import numpy as np
import zenoh

from common.wire import messages as msg
from common.runtime.session import zenoh_config
from common.wire.config import BusSettings
from common.wire.keys import Keys
from common.clarke import residual
from common.wire.config import load_config
from services.tools.recorder import Recorder
from tests.integration.harness import DEMO_CONFIG, Services, router, wait_until  # noqa: F401 (router re-exported)

CONFIG = load_config(DEMO_CONFIG)
K = CONFIG.K
DT = CONFIG.sim.dt
NOISE = CONFIG.sim.noise
V_MAX, A_MAX = CONFIG.limits.v_max, CONFIG.limits.a_max
LIMIT_TOL = 1e-9
ON_MANIFOLD_M = 1e-9
MIN_COVERAGE = 0.99
"""Fraction of the run's ticks that must be in a recording (the bus may drop a sample under load)."""
FINAL_WINDOW = 10
INJECTED_SEQ = 10**9
"""Test input that decodes carries a seq from here on, so the recordings can tell it from the services'."""
RUN_TIMEOUT_S = 180.0

#: Streams compared tick by tick between runs: (kind, per segment), values of each message.
STREAMS = {
    "setpoint": lambda m: (m.rho, m.rho_dot, m.rho_ddot),
    "measured": lambda m: m.rho,
    "command": lambda m: m.rho,
    "joints/command": lambda m: m.q,
    "joints/measured": lambda m: m.q,
}


def planner_issued(rec: Recorder) -> bool:
    st = rec.latest_status("planner")
    return st is not None and st.detail.get("moves_issued", 0) >= 1


def planner_done(rec: Recorder) -> bool:
    st = rec.latest_status("planner")
    return st is not None and st.state == msg.State.DONE


def start_planner_first(services: Services, rec: Recorder, planner_args: tuple[str, ...] = ("--moves", "1"),
                        sim_args: tuple[str, ...] = ("--lockstep",)) -> None:
    """Planner first (its first goal set out), then the chain: the run depends only on config and seed."""
    services.start("planner", *planner_args)
    wait_until(lambda: planner_issued(rec), 60, what="the planner's first goal set")
    services.start("sim", *sim_args)
    for k in range(K):
        services.start("encoder", segment=k)
        services.start("controller", segment=k)
    services.start("trajectory")


def process(services: Services, name: str) -> subprocess.Popen:
    """The newest process started under ``name`` (``trajectory``, ``controller-2``)."""
    return [p for n, p in services.procs if n == name][-1]


def stop_and_check_all(services: Services, endpoint: str) -> None:
    """SIGTERM every process: each exits 0 and none is left running (also checked in /proc)."""
    codes = services.stop_all()
    assert all(code == 0 for code in codes.values()), codes
    assert all(p.poll() is not None for _, p in services.procs)
    assert not processes_connected_to(endpoint), "processes left running"


def processes_connected_to(endpoint: str) -> list[int]:
    """PIDs of live processes whose command line has ``--connect <endpoint>``."""
    pids = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as f:
                args = f.read().split(b"\0")
            with open(f"/proc/{d}/stat") as f:
                state = f.read().rsplit(")", 1)[-1].split()[0]
        except OSError:
            continue
        if state != "Z" and any(a == b"--connect" and b == endpoint.encode() for a, b in zip(args, args[1:])):
            pids.append(int(d))
    return pids


def run_end(rec: Recorder) -> float:
    plans = rec.get("plan")
    return plans[-1].t_end + CONFIG.planner.settle_s


def streams(rec: Recorder, end: float) -> dict[tuple[str, int], dict[int, tuple]]:
    """Per-tick values of every compared stream up to sim time ``end``."""
    out = {}
    for kind, values in STREAMS.items():
        for k in range(K):
            out[(kind, k)] = {m.seq: values(m) for m in rec.get(kind, k)
                              if m.t <= end + 1e-9 and m.seq < INJECTED_SEQ}
    return out


def assert_same_streams(a: dict, b: dict, end: float, what: str) -> int:
    """Two runs agree bit for bit on every tick both recorded up to ``end``; returns ticks compared."""
    expected = int(round(end / DT)) + 1
    compared = 0
    first_diff = {}
    for key in a:
        common = set(a[key]) & set(b[key])
        assert len(common) >= MIN_COVERAGE * expected, (what, key, len(a[key]), len(b[key]), expected)
        diff = [s for s in sorted(common) if a[key][s] != b[key][s]]
        if diff:
            first_diff[key] = (diff[0], a[key][diff[0]], b[key][diff[0]])
        compared += len(common)
    assert not first_diff, f"{what}: first differing tick per stream: " + "; ".join(
        f"{key} at {s}: {x} vs {y}" for key, (s, x, y) in sorted(first_diff.items(), key=lambda i: i[1][0]))
    return compared


def check_run(rec: Recorder, moves: int = 1) -> dict:
    """The issue's numeric checks on one recorded lockstep run; returns the figures."""
    plans = rec.get("plan")
    assert plans, "no plan"
    assert sorted({p.goal_seq for p in plans}) == list(range(1, moves + 1)), [p.goal_seq for p in plans]
    plan = plans[-1]
    end = plan.t_end + CONFIG.planner.settle_s
    expected = int(round(end / DT)) + 1
    figures: dict = {"T": plan.T, "t0": plan.t0, "per_segment": []}
    last_moving = {}
    for k in range(K):
        layout = CONFIG.segments[k].layout()
        sp = {m.seq: m for m in rec.get("setpoint", k) if m.t <= end + 1e-9}
        me = {m.seq: m for m in rec.get("measured", k)}
        ticks = sorted(set(sp) & set(me))
        assert len(ticks) >= MIN_COVERAGE * expected, (k, len(ticks), expected)
        vel = layout.decode(np.array([sp[i].rho_dot for i in ticks]))
        acc = layout.decode(np.array([sp[i].rho_ddot for i in ticks]))
        v, a = float(np.max(np.abs(vel))), float(np.max(np.abs(acc)))
        assert v <= V_MAX * (1 + LIMIT_TOL), (k, v)
        assert a <= A_MAX * (1 + LIMIT_TOL), (k, a)
        moving = [i for i in ticks if sp[i].t >= plan.t0 - 1e-9 and any(sp[i].rho_dot)]
        assert moving, f"segment {k} never moved"
        last_moving[k] = moving[-1]
        np.testing.assert_allclose(sp[ticks[-1]].rho, plan.segments[k].goal, rtol=0, atol=1e-12)
        tail = ticks[-FINAL_WINDOW:]
        final = float(np.hypot(*np.mean([np.subtract(sp[i].rho, me[i].rho) for i in tail], axis=0)))
        assert final < NOISE, (k, final)
        commands = [c for c in rec.get("joints/command", k) if c.seq < INJECTED_SEQ]
        assert len(commands) >= MIN_COVERAGE * expected, (k, len(commands))
        res = float(np.max(residual(np.array([c.q for c in commands]), layout)))
        assert res <= ON_MANIFOLD_M, (k, res)
        figures["per_segment"].append({"max_joint_vel_desired": v, "max_joint_acc_desired": a,
                                       "final_error_clarke": final, "max_constraint_residual": res})
    ends = {sp_t for sp_t in last_moving.values()}
    assert len(ends) == 1, f"segments stop at different ticks: {last_moving}"
    t_stop = (ends.pop() + 1) * DT
    assert plan.t_end - 1e-9 <= t_stop <= plan.t_end + DT + 1e-9, (t_stop, plan.t_end)
    figures["t_end"] = t_stop
    return figures


class ErrorLog:
    """Every Error on ``@errors`` with the reporting instance (``controller/1``, ``sim``)."""

    def __init__(self, session: zenoh.Session, keys: Keys = Keys("demo")) -> None:
        self.items: list[tuple[str, msg.Error]] = []
        self.invalid: list[str] = []
        self._lock = threading.Lock()
        prefix = f"{keys.root}/@errors/"

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                e = msg.decode(msg.Error, sample.payload.to_bytes())
            except msg.MessageError as err:
                self.invalid.append(str(err))
                return
            with self._lock:
                self.items.append((str(sample.key_expr)[len(prefix):], e))

        self._sub = session.declare_subscriber(keys.errors(), on_sample)

    def find(self, reporter: str, key: str, reason: str = "") -> list[msg.Error]:
        with self._lock:
            return [e for r, e in self.items if r == reporter and e.key == key and reason in e.reason]

    def close(self) -> None:
        self._sub.undeclare()


def client_session(endpoint: str) -> zenoh.Session:
    return zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))
