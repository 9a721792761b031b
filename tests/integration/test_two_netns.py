"""Two machines as two Linux network namespaces: two network stacks, two routers, one robot.

``deploy/two-hosts-netns.sh`` (the recipe users rehearse with) creates a ``robot`` and a ``control``
namespace joined by a veth pair with 1 ms of delay each way (``tc netem``; on a kernel without
``sch_netem`` the recipe's TCP delay line ``deploy/delay_link.py`` on the router link). Each side
runs its own ``clarkeflow router`` and ``clarkeflow up --launch deploy/two-hosts.toml --host <side>
--mode client`` inside its namespace, exactly as on two machines (the HAL and the encoders on
``robot``; controllers, trajectory, planner and logger on ``control``). The test observes from the
control side through a Unix socket of the control router (a path, not an address: the test
process stays in its own network namespace and uses no address outside the two it created).

- lockstep across the two routers ends at the goals;
- realtime, 1 ms each way, the link cut for 1 s mid-move: the sim holds (its commands stop
  arriving), resumes rate-limited, and the run completes at the goals without a jump;
- the robot side's router SIGKILLed mid-run and restarted: its clients and the link to the
  control router come back, and the (lockstep) run completes at the goals.

Needs root and iproute2 (``ip``); skipped with the reason otherwise.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.tools.recorder import Recorder
from tests.integration.faults import DT, K, V_MAX
from tests.integration.harness import DEMO_CONFIG, ROOT, HostWindow, planner_done, wait_until
from tests.integration.test_faults_realtime import A, CATCH_M

pytestmark = pytest.mark.slow

RECIPE = ROOT / "deploy" / "two-hosts-netns.sh"
PORT = 7447
CUT_S = 1.0
FINAL_N = 20
"""Measurements averaged for the final error (0.2 s of ticks)."""
NOISE_M = 1e-4
"""The measurement noise amplitude of deploy/demo.toml, m: the final error stays below it."""
CLONE_NEWNET = 0x40000000
STATE_BOUND_M = 2 * V_MAX * DT + (1 - A) * CATCH_M
"""Largest actuator-state step of a realtime run with a hold (m): the bound of
``test_faults_realtime`` with its fault-free figure replaced by the ceiling that test puts on it
(2 v_max dt: K_P x noise jitter passed by the PT1), plus the limiter's hand-over ``(1 - a) catch_m``."""


def _skip_reason() -> str | None:
    if not sys.platform.startswith("linux"):
        return "Linux network namespaces only"
    if os.geteuid() != 0:
        return "needs root (ip netns, veth)"
    if shutil.which("ip") is None:
        return "needs iproute2 (the ip command)"
    probe = f"cfprobe{os.getpid()}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot create a network namespace here: {r.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def recipe(env: dict[str, str], *args: str) -> str:
    r = subprocess.run(["sh", str(RECIPE), *args], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, (args, r.stdout, r.stderr)
    return r.stdout


@pytest.fixture(scope="module")
def netns(tmp_path_factory):
    """The two namespaces of the recipe (unique prefix), with its settings; removed afterwards."""
    reason = _skip_reason()
    if reason:
        pytest.skip(reason)
    state = tmp_path_factory.mktemp("netns")
    env = {**os.environ, "CF_NETNS_PREFIX": f"cf{os.getpid() % 100000}", "CF_NETNS_DELAY_MS": "1",
           "CF_NETNS_STATE": str(state), "PYTHON": sys.executable}
    try:
        out = recipe(env, "up")
        info = dict(line.split("=", 1) for line in out.strip().splitlines())
        yield env, info
    finally:
        recipe(env, "down")


def connectable_in(ns: str, host: str, port: int) -> bool:
    """Whether ``host:port`` accepts TCP connections inside namespace ``ns`` (a thread enters it)."""
    result = []

    def probe() -> None:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        with open(f"/run/netns/{ns}") as f:
            if libc.setns(f.fileno(), CLONE_NEWNET) != 0:
                result.append(False)
                return
        try:
            socket.create_connection((host, port), timeout=0.5).close()
            result.append(True)
        except OSError:
            result.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return result[0]


class TwoHosts:
    """Routers and ``clarkeflow up`` per side, inside the namespaces; a recorder on the control side."""

    def __init__(self, netns, tmp_path: Path) -> None:
        self.env, self.info = netns
        self.ns = {"robot": self.info["ROBOT_NS"], "control": self.info["CONTROL_NS"]}
        self.tmp = tmp_path
        self.sock = tmp_path / "control-router.sock"
        self.routers: dict[str, subprocess.Popen] = {}
        self.ups: dict[str, subprocess.Popen] = {}
        self.launch = tmp_path / "two-hosts.toml"
        self.launch.write_text((ROOT / "deploy" / "two-hosts.toml").read_text().replace(
            'name = "logger"', f'name = "logger"\nargs = ["--rrd", "{tmp_path / "run.rrd"}"]'))
        self.rec: Recorder | None = None

    def _spawn(self, side: str, name: str, *args: str) -> subprocess.Popen:
        log = open(self.tmp / f"{name}-{side}.log", "a")
        p = subprocess.Popen(["ip", "netns", "exec", self.ns[side], sys.executable, "-m", "services.cli", *args],
                             cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
        log.close()
        return p

    def start_router(self, side: str) -> None:
        args = ["router", "--config", str(DEMO_CONFIG), "--listen", f"tcp/127.0.0.1:{PORT}"]
        if side == "control":
            args += ["--listen", self.info["CONTROL_LISTEN"], "--listen", f"unixsock-stream/{self.sock}"]
            if self.sock.exists():
                self.sock.unlink()
        else:
            args += ["--connect", self.info["ROUTER_LINK"]]
        self.routers[side] = self._spawn(side, "router", *args)
        wait_until(lambda: connectable_in(self.ns[side], "127.0.0.1", PORT), 60,
                   what=f"the {side} router\n{self.log('router', side)}")

    def start_up(self, side: str, *args: str) -> None:
        self.ups[side] = self._spawn(side, "up", "up", "--config", str(DEMO_CONFIG), "--launch", str(self.launch),
                                     "--host", side, "--mode", "client", *args)

    def log(self, name: str, side: str) -> str:
        path = self.tmp / f"{name}-{side}.log"
        return path.read_text()[-3000:] if path.exists() else ""

    def __enter__(self) -> "TwoHosts":
        self.start_router("control")
        self.start_router("robot")
        self.rec = Recorder(f"unixsock-stream/{self.sock}")
        return self

    def stop(self) -> dict[str, int]:
        """SIGTERM both ``up``s, then the routers; every exit code."""
        codes = {}
        for group, prefix in ((self.ups, "up"), (self.routers, "router")):
            for p in group.values():
                if p.poll() is None:
                    p.send_signal(signal.SIGTERM)
            for side, p in group.items():
                try:
                    codes[f"{prefix}/{side}"] = p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    codes[f"{prefix}/{side}"] = p.wait()
        return codes

    def __exit__(self, *exc) -> None:
        codes = self.stop()
        if self.rec is not None:
            self.rec.close()
        if exc[0] is None:
            assert all(c == 0 for c in codes.values()), (codes, self.log("up", "robot"), self.log("up", "control"))

    # ---- what the control side sees
    def wait_mid_move(self, fraction: float = 0.3) -> float:
        def mid():
            plans, clock = self.rec.get("plan"), self.rec.get("clock")
            if not plans or not clock:
                return None
            t_mid = plans[-1].t0 + fraction * plans[-1].T
            return clock[-1].t if clock[-1].t >= t_mid else None
        return wait_until(mid, 300, poll=0.01, what=f"the move under way\n{self.log('up', 'control')}")

    def wait_done(self, timeout: float = 300.0) -> None:
        wait_until(lambda: planner_done(self.rec), timeout,
                   what=f"planner done\n{self.log('up', 'robot')}\n{self.log('up', 'control')}")

    def final_errors(self) -> list[float]:
        """Per segment |goal - mean measured| over the newest :data:`FINAL_N` measurements, m (the
        mean averages out the zero-mean measurement noise)."""
        plan = self.rec.get("plan")[-1]
        errors = []
        for k in range(K):
            me = self.rec.get("measured", k)[-FINAL_N:]
            errors.append(float(np.hypot(*np.subtract(plan.segments[k].goal, np.mean([m.rho for m in me], axis=0)))))
        return errors

    def check_goal_reached(self, timeout: float = 60.0, host: HostWindow | None = None) -> float:
        """The setpoints end at the goals and the robot gets there (within the noise amplitude);
        returns how long after the call it took, s: at once in lockstep, after a catch-up in
        realtime, where the sim's clock ran on while it held (judged in ``host.on_time`` if given:
        the catch-up presupposes a chain on time)."""
        plan = self.rec.get("plan")[-1]
        for k in range(K):
            np.testing.assert_allclose(self.rec.get("setpoint", k)[-1].rho, plan.segments[k].goal, atol=1e-12)
            assert self.rec.get("joints/measured", k), "robot-side data reached the control side"
        t0 = time.monotonic()
        with host.on_time("the catch-up to the goals") if host else contextlib.nullcontext():
            wait_until(lambda: max(self.final_errors()) < NOISE_M, timeout, poll=0.1,
                       what=f"the robot at the goals: errors {self.final_errors()} m")
        assert not self.rec.invalid
        return time.monotonic() - t0

    def sim_detail(self) -> dict:
        st = wait_until(lambda: self.rec.latest_status("sim"), 10, what="a sim Status")
        return st.detail


def test_lockstep_across_two_network_stacks_ends_at_the_goals(netns, tmp_path, figure):
    with TwoHosts(netns, tmp_path) as hosts:
        t0 = time.monotonic()
        hosts.start_up("robot", "--lockstep")
        hosts.start_up("control")
        hosts.wait_done()
        hosts.check_goal_reached()
        detail = hosts.sim_detail()
        figure("lockstep", **{"link": hosts.info["DELAY"], "ticks": detail["ticks"],
                               "wall_s": round(time.monotonic() - t0, 1)})


def test_realtime_link_cut_for_1_s_mid_move_holds_and_completes(netns, tmp_path, figure, host):
    with TwoHosts(netns, tmp_path) as hosts:
        hosts.start_up("robot")
        hosts.start_up("control")
        hosts.wait_mid_move(0.3)
        before = hosts.sim_detail()
        recipe(hosts.env, "cut")
        cut_at = time.monotonic()
        try:
            time.sleep(CUT_S)  # the fault's duration, not a synchronisation
        finally:
            recipe(hosts.env, "heal")
        healed_at = time.monotonic()
        item = wait_until(lambda: (st := hosts.rec.latest_status("sim")) is not None
                          and st.detail.get("resumes", 0) > before.get("resumes", 0) and st, 60,
                          what="the sim resuming after the cut")
        resumed_s = time.monotonic() - healed_at
        hosts.wait_done()
        catch_up_s = hosts.check_goal_reached(host=host)
        detail = hosts.sim_detail()
        sim = hosts.rec.latest_status("sim")
        assert sim.state == "running", sim
        # the hold and the rate-limited resume added no jump to the actuators (the bound's K_P x noise
        # part presupposes a chain on time, as in test_faults_realtime)
        with host.on_time("the actuator-state step"):
            assert detail["max_state_step_m"] <= STATE_BOUND_M, (detail["max_state_step_m"], STATE_BOUND_M)
        figure("realtime cut", **{"link": hosts.info["DELAY"], "cut_s": round(healed_at - cut_at, 3),
                                   "resumes": detail["resumes"] - before.get("resumes", 0),
                                   "resume_seen_s_after_heal": round(resumed_s, 3), "missed": sim.missed,
                                   "ticks": detail["ticks"], "at_goal_s_after_done": round(catch_up_s, 3),
                                   "final_error_m": max(hosts.final_errors()),
                                   "max_state_step_m": detail["max_state_step_m"],
                                   "state_bound_m": STATE_BOUND_M, "max_applied_step_m": detail["max_applied_step_m"]})
        assert item.detail["resumes"] >= 1


def test_router_of_the_robot_side_restarted_mid_run_rejoins(netns, tmp_path, figure):
    with TwoHosts(netns, tmp_path) as hosts:
        hosts.start_up("robot", "--lockstep")
        hosts.start_up("control")
        hosts.wait_mid_move(0.3)
        ticks_at_kill = len(hosts.rec.get("clock"))
        hosts.routers["robot"].send_signal(signal.SIGKILL)
        hosts.routers["robot"].wait()
        killed_at = time.monotonic()
        time.sleep(0.5)  # the fault's duration, not a synchronisation
        hosts.start_router("robot")
        restarted_at = time.monotonic()
        wait_until(lambda: len(hosts.rec.get("clock")) > ticks_at_kill + 10 or planner_done(hosts.rec), 120,
                   what=f"ticks across the link again\n{hosts.log('router', 'robot')}")
        rejoined_s = time.monotonic() - restarted_at
        hosts.wait_done()
        hosts.check_goal_reached()
        assert hosts.ups["robot"].poll() is None and hosts.ups["control"].poll() is None
        figure("robot router restart", **{"link": hosts.info["DELAY"], "down_s": round(restarted_at - killed_at, 3),
                                           "ticks_again_s_after_restart": round(rejoined_s, 3)})
