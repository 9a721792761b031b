"""Fault injection on a supervised lockstep system: shared by ``test_faults*.py`` and friends.

:class:`FaultRun` starts the whole chain (lockstep sim, K encoders, K controllers, trajectory,
planner with one move) under :class:`services.tools.launcher.Supervisor`, exactly like ``clarkeflow up
--lockstep`` (its watchdog armed through a ``launcher`` node whose Status carries the supervisor's
detail); :class:`StatusLog` keeps every Status with its arrival time, so detection and
recovery times are measured on the survivors' own Status messages.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from common.runtime.node import Node, alive_services
from common.runtime.session import zenoh_config
from common.wire.config import BusSettings, Config, load_config
from common.wire.keys import Keys
from services.tools.launcher import WATCHDOG_S, ProcessSpec, Supervisor
from services.tools.recorder import Recorder
from tests.integration.harness import DEMO_CONFIG, ROOT, HostWindow, planner_done, wait_until

K = 4
CONFIG = load_config(DEMO_CONFIG)
V_MAX, DT = CONFIG.limits.v_max, CONFIG.sim.dt


def state_step_sup_m(config: Config) -> float:
    """The largest actuator-state step (m, any joint, one tick) a fault-free lockstep run can make.

    Why a bound and not a fault-free run's own largest step: that step is where a noise extreme meets
    the top speed, and where the move starts among the noise samples depends on when the planner's
    goals arrive (a wall-clock matter), so one fault-free run gave 0.1015 mm and the next 0.118 mm.

    In joint space (the decode is linear; the state stays on the manifold), with the PT1 share
    ``alpha = 1 - exp(-dt/tau)``, the tracking error ``e = q_d - x`` and the measured noise after the
    encoder and decoder ``p = P n`` (``P`` the projection onto the manifold, ``|p| <= |P|_inf noise``),
    the controller's command gives the step::

        x_{k+1} - x_k = alpha (tau_ff qdot_d + (1 + kp) e_k - kp p_k)

    At a steady speed it is ``qdot_d dt <= v_max dt``; acceleration adds under ``a_max dt^2``. The
    noise moves ``e`` by ``e_{k+1} = beta e_k + alpha kp p_k`` (``beta = 1 - alpha (1 + kp)``), so
    ``|e| <= max(|P| noise, alpha kp |P| noise / (1 - |beta|))`` (the first: the controller starts at
    the measured pose), and the noise adds at most ``alpha ((1 + kp) |e| + kp |P| noise)``. For the
    demo: 0.1 + 0.001 + 0.133 = 0.234 mm. A sup, reached only by adversarial noise; what it is for is
    what a fault could add: a sim integrating the wall time of a freeze, or a command jump, steps
    the state by a share of millimetres.
    """
    c, s = config.controller, config.sim
    if c.kd != 0.0 or c.r_max != 0.0:
        raise ValueError("the bound is derived for the proportional law without saturation (kd = r_max = 0)")
    alpha = 1.0 - np.exp(-s.dt / s.tau)
    beta = 1.0 - alpha * (1.0 + c.kp)
    p = s.noise * max(np.abs(layout.project(np.eye(layout.n))).sum(axis=1).max() for layout in config.layouts())
    e = max(p, alpha * c.kp * p / (1.0 - abs(beta)))
    return float(config.limits.v_max * s.dt + config.limits.a_max * s.dt ** 2 + alpha * ((1.0 + c.kp) * e + c.kp * p))


STATE_STEP_SUP_M = state_step_sup_m(CONFIG)


class StatusLog:
    """Every Status of a robot as (arrival monotonic time, instance name, decoded map)."""

    def __init__(self, endpoint: str, robot: str = "demo") -> None:
        self.keys = Keys(robot)
        self.session = zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))
        self.items: list[tuple[float, str, dict]] = []
        self._lock = threading.Lock()
        prefix = f"{self.keys.root}/@status/"

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                m = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
            except Exception:  # noqa: BLE001 - a test observer ignores garbage
                return
            with self._lock:
                self.items.append((time.monotonic(), str(sample.key_expr)[len(prefix):], m))

        self._sub = self.session.declare_subscriber(self.keys.status(), on_sample)

    def first(self, pred, after: float = 0.0) -> tuple[float, str, dict] | None:
        with self._lock:
            for item in self.items:
                if item[0] >= after and pred(item[1], item[2]):
                    return item
        return None

    def latest(self, name: str) -> dict | None:
        with self._lock:
            for item in reversed(self.items):
                if item[1] == name:
                    return item[2]
        return None

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def peers_field(status: dict, field_name: str) -> list[str]:
    return ((status.get("detail") or {}).get("peers") or {}).get(field_name, [])


def system_specs(endpoint: str, backoff_s: float = 0.2, sim_args: tuple[str, ...] = (),
                 moves: int = 1, lockstep: bool = True, watchdog_s: float = WATCHDOG_S) -> list[ProcessSpec]:
    common = dict(connect=(endpoint,), restart="on-failure", max_restarts=3, backoff_s=backoff_s,
                  watchdog_s=watchdog_s)
    specs = [ProcessSpec("sim", None, args=(*(("--lockstep",) if lockstep else ()), *sim_args),
                         **{**common, "watchdog_s": 0.0})]  # as parse_launch: the sim only by its own entry
    for k in range(K):
        specs.append(ProcessSpec("encoder", k, **common))
        specs.append(ProcessSpec("controller", k, **common))
    specs.append(ProcessSpec("trajectory", None, **common))
    specs.append(ProcessSpec("planner", None, args=("--moves", str(moves)), **common))
    return specs


@dataclass
class Fault:
    """What was done to whom, and what the survivors said about it."""

    victim: str
    signal: str
    at: float
    detected_s: float | None = None
    recovered_s: float | None = None
    notes: dict = field(default_factory=dict)


class FaultRun:
    """A supervised lockstep system (``lockstep=False``: realtime) plus the observers; a context
    manager that stops everything."""

    def __init__(self, endpoint: str, tmp_path: Path, backoff_s: float = 0.2,
                 sim_args: tuple[str, ...] = (), moves: int = 1, rrd: Path | None = None,
                 lockstep: bool = True, logger_restart: str = "never", watchdog_s: float = WATCHDOG_S) -> None:
        self.endpoint = endpoint
        self.log_path = tmp_path / "supervised.log"
        self._log = open(self.log_path, "w")
        specs = system_specs(endpoint, backoff_s, sim_args, moves, lockstep, watchdog_s)
        if rrd is not None:  # a logger, started (and alive) before the rest, like `clarkeflow demo`
            specs.insert(0, ProcessSpec("logger", None, args=("--rrd", str(rrd)), connect=(endpoint,),
                                        restart=logger_restart))
        self.sup = Supervisor(specs, str(DEMO_CONFIG),
                              log=lambda text: (self._log.write(f"[up] {text}\n"), self._log.flush()),
                              stdout=self._log, env={"PYTHONPATH": str(ROOT)})
        self.rec = Recorder(endpoint)
        self.status = StatusLog(endpoint)
        self.node = Node("launcher", BusSettings(mode="client", connect=(endpoint,)), handle_signals=False,
                         watch_peers=False)
        self.sup.watch(self.node)
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, daemon=True)

    def _poll(self) -> None:
        while not self._stop.wait(0.02):
            self.sup.poll()
            self.node.detail.update(self.sup.status_detail())

    def __enter__(self) -> "FaultRun":
        cwd = os.getcwd()
        os.chdir(ROOT)
        try:
            first = [p for p in self.sup.procs if p.spec.service == "logger"]
            for p in first:
                self.sup.start(p)
            if first:
                wait_until(lambda: "logger" in alive_services(self.rec.session, self.rec.keys, 0.5), 60,
                           what="the logger alive")
            for p in self.sup.procs:
                if p not in first:
                    self.sup.start(p)
        finally:
            os.chdir(cwd)
        wanted = {p.spec.alive_name for p in self.sup.procs}
        wait_until(lambda: wanted <= alive_services(self.rec.session, self.rec.keys, 0.5), 60,
                   what=f"every service alive: {sorted(wanted)}")
        self._poller.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._poller.is_alive():
            self._poller.join(2.0)
        for p in self.sup.procs:  # nobody stays frozen: SIGTERM must reach a running process
            if p.popen is not None and p.popen.poll() is None:
                os.kill(p.popen.pid, signal.SIGCONT)
        self.sup.stop_all(grace_s=10.0, order=("sim", "planner", "trajectory"))
        self.node.close()
        self.status.close()
        self.rec.close()
        self._log.close()

    # ---- helpers
    def proc(self, name: str):
        return next(p for p in self.sup.procs if p.spec.alive_name == name)

    def log_text(self) -> str:
        self._log.flush()
        return self.log_path.read_text()[-6000:]

    def wait_mid_move(self, fraction: float = 0.3) -> float:
        """Wait until the move is ``fraction`` through (sim time); returns that sim time."""
        def mid():
            plans, clock = self.rec.get("plan"), self.rec.get("clock")
            if not plans or not clock:
                return None
            p = plans[-1]
            t_mid = p.t0 + fraction * p.T
            return clock[-1].t if clock[-1].t >= t_mid else None
        return wait_until(mid, 60, poll=0.005, what="the move to be under way")

    def inject(self, victim: str, sig: int) -> Fault:
        pid = self.proc(victim).popen.pid
        at = time.monotonic()
        os.kill(pid, sig)
        return Fault(victim, signal.Signals(sig).name, at)

    def survivor_saw(self, fault: Fault, field_name: str, timeout: float = 5.0) -> tuple[float, str]:
        """First survivor Status listing the victim as ``dead``/``frozen``: (latency s, survivor)."""
        item = wait_until(lambda: self.status.first(
            lambda name, st: name != fault.victim and fault.victim in peers_field(st, field_name),
            after=fault.at), timeout, poll=0.005, what=f"a survivor reporting {fault.victim} {field_name}")
        return item[0] - fault.at, item[1]

    def wait_done(self, timeout: float = 120.0) -> None:
        wait_until(lambda: planner_done(self.rec), timeout, what="planner done\n" + self.log_text())
        self.rec.wait_quiet(0.0, 0.1)

    # ---- checks
    def check_goal_reached(self) -> None:
        plans = {p.seq: p for p in self.rec.get("plan")}
        assert sorted(plans) == [1], f"exactly one plan expected (no re-plan, no re-issue): {sorted(plans)}"
        goals = {g.seq for k in range(K) for g in self.rec.get("goal", k)}
        assert goals == {1}, f"one goal set expected, saw {goals}"
        plan = plans[1]
        for k in range(K):
            sp = self.rec.get("setpoint", k)[-1]
            np.testing.assert_allclose(sp.rho, plan.segments[k].goal, atol=1e-12)
            me = self.rec.get("measured", k)[-1]
            assert np.hypot(*np.subtract(sp.rho, me.rho)) < 2e-4, (k, sp.rho, me.rho)

    def check_recording_complete(self, victim: str | None = None) -> int:
        """Every tick the sim published is recorded (clock, joints/measured), and every tick of
        the derived streams (measured, setpoint, joints/command), except that a message a killed
        publisher had sent to its direct peer but not yet to the router may be missing: at most
        one tick of the victim's own output."""
        ticks = {m.seq for m in self.rec.get("clock")}
        last = max(ticks)
        assert ticks == set(range(last + 1)), f"clock ticks missing: {sorted(set(range(last + 1)) - ticks)[:10]}"
        own = {"encoder": "measured", "controller": "joints/command", "trajectory": "setpoint"}
        for k in range(K):
            for kind in ("joints/measured", "measured", "joints/command", "setpoint"):
                seqs = {m.seq for m in self.rec.get(kind, k)}
                missing = set(range(last)) - seqs
                service, _, seg = (victim or "").partition("/")
                allowed = 1 if own.get(service) == kind and seg in ("", str(k)) else 0
                assert len(missing) <= allowed, f"{kind} of segment {k}: ticks missing {sorted(missing)[:10]}"
        return last

    def sim_detail(self) -> dict:
        st = wait_until(lambda: self.status.latest("sim"), 5, what="sim status")
        return st.get("detail") or {}

    def check_no_crash(self, allowed: set[str] = frozenset(), host: HostWindow | None = None) -> None:
        """No process other than the victims exited; the victims were restarted.

        A survivor that the launcher's watchdog killed (its Status unheard for ``watchdog_s``, a
        wall-clock budget) fails it too, but with ``host`` that is an expected failure on a busy
        machine (:meth:`HostWindow.on_time`); any other exit always fails."""
        for p in self.sup.procs:
            if p.spec.alive_name in allowed:
                continue
            if host is not None and p.exits and len(p.exits) == p.watchdog_kills:
                with host.on_time(f"{p.spec.name} heard by the launcher's watchdog ({p.spec.watchdog_s:g} s)"):
                    assert not p.exits, (p.spec.name, p.exits, self.log_text())
            assert not p.exits and p.restarts == 0, (p.spec.name, p.exits, self.log_text())
