"""Fixtures for multi-process tests: a real router on a free loopback port, real service processes.

Every process is started with the same command line a user types (``python -m services.cli
<service> --config ... --connect <endpoint>``), multicast scouting is off (``common.runtime.session``), and
teardown stops every process with SIGTERM and checks that it exited 0 (no process is left behind).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.runtime.session import zenoh_config
from common.wire.config import BusSettings
from common.wire.messages import State
from common.wire.keys import Keys
from services.tools.demo import free_port, wait_port
from services.tools.host_cpu import STEAL_NOTE_PERCENT, HostMeter, load_average_1min
from services.tools.recorder import Recorder

ROOT = Path(__file__).resolve().parents[2]
DEMO_CONFIG = ROOT / "deploy" / "demo.toml"
STOP_TIMEOUT_S = 10.0



class Services:
    """Starts service processes against one router; stops them all at teardown."""

    def __init__(self, endpoint: str, log_dir: Path, config: Path = DEMO_CONFIG) -> None:
        self.endpoint, self.log_dir, self.config = endpoint, log_dir, config
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, service: str, *args: str, segment: int | None = None, config: Path | None = None,
              env: dict[str, str] | None = None) -> subprocess.Popen:
        cmd = [sys.executable, "-m", "services.cli", service, "--config", str(config or self.config),
               "--connect", self.endpoint]
        if segment is not None:
            cmd += ["--segment", str(segment)]
        cmd += list(args)
        name = service if segment is None else f"{service}-{segment}"
        log = open(self.log_dir / f"{name}-{len(self.procs)}.log", "w")
        p = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                             env=None if env is None else {**os.environ, **env})
        log.close()
        self.procs.append((name, p))
        return p

    def start_system(self, *, lockstep: bool = True, segments: int = 4, planner_args: tuple[str, ...] = (),
                     sim_args: tuple[str, ...] = (), config: Path | None = None) -> None:
        """sim, one encoder and controller per segment, trajectory and planner."""
        self.start("sim", *(("--lockstep",) if lockstep else ()), *sim_args, config=config)
        for k in range(segments):
            self.start("encoder", segment=k, config=config)
            self.start("controller", segment=k, config=config)
        self.start("trajectory", config=config)
        self.start("planner", *planner_args, config=config)

    def stop(self, p: subprocess.Popen, sig: int | None = signal.SIGTERM) -> int:
        """Signal ``p`` once (a second SIGTERM during interpreter shutdown would kill it) and reap it."""
        if sig is not None and p.poll() is None:
            p.send_signal(sig)
        try:
            return p.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            return -9

    def stop_all(self) -> dict[str, int]:
        for _, p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        return {f"{name}#{i}": self.stop(p, None) for i, (name, p) in enumerate(self.procs)}

    def log(self, name_prefix: str) -> str:
        return "\n".join(f.read_text() for f in sorted(self.log_dir.glob(f"{name_prefix}*.log")))


@contextlib.contextmanager
def router(log_dir: Path, scheme: str = "tcp", args: tuple[str, ...] = ()):
    """A real ``clarkeflow router`` (with ``args``) on a free loopback port; yields its
    ``<scheme>/`` endpoint, stops it (exit 0)."""
    ep = f"{scheme}/127.0.0.1:{free_port()}"
    log = open(log_dir / "router.log", "w")
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--config", str(DEMO_CONFIG),
                          "--listen", ep, *args], cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log,
                         stderr=subprocess.STDOUT)
    log.close()
    try:
        assert wait_port(ep), (log_dir / "router.log").read_text()
        yield ep
    finally:
        p.terminate()
        try:
            assert p.wait(STOP_TIMEOUT_S) == 0
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
            raise


def run_split_over_two_routers(rec, services_of_host, start_args: tuple[str, ...] = ()) -> dict[str, int]:
    """``deploy/two-hosts.toml`` across two routers, observed by ``rec`` on the control side:
    ``services_of_host(host)`` gives the (cached) Services of a host; every service but the logger
    is started with ``start_args`` (the sim in lockstep), the run must end at the goals with the
    robot side's data on the control side. Returns the exit codes of every process stopped."""
    from services.tools.launcher import load_launch
    procs: dict[str, Services] = {}
    try:
        for spec in load_launch(ROOT / "deploy" / "two-hosts.toml", 4):
            if spec.service == "logger":
                continue
            s = procs.setdefault(spec.host, services_of_host(spec.host))
            s.start(spec.service, *start_args, *(("--lockstep",) if spec.service == "sim" else ()),
                    segment=spec.segment)
        wait_until(lambda: planner_done(rec), 180, what="planner done across two routers")
        plan = rec.get("plan")[-1]
        for k in range(4):
            np.testing.assert_allclose(rec.get("setpoint", k)[-1].rho, plan.segments[k].goal, atol=1e-12)
            assert rec.get("joints/measured", k), "robot-side data reached the control side"
        assert not rec.invalid
    finally:
        codes = {}
        for s in procs.values():
            codes.update(s.stop_all())
    return codes


@pytest.fixture
def endpoint(tmp_path: Path):
    """A real ``clarkeflow router`` on a free loopback port; yields its endpoint."""
    with router(tmp_path) as ep:
        yield ep


@pytest.fixture
def services(endpoint: str, tmp_path: Path):
    """Start service processes with ``services.start(...)``; all are stopped and must exit 0."""
    s = Services(endpoint, tmp_path)
    yield s
    codes = s.stop_all()
    bad = {name: code for name, code in codes.items() if code != 0}
    assert not bad, f"processes did not exit 0: {bad}\n" + "\n".join(
        f"--- {f.name}\n{f.read_text()[-2000:]}" for f in sorted(tmp_path.glob("*.log")))


@pytest.fixture
def recorder(endpoint: str):
    """A :class:`services.tools.recorder.Recorder` on the router (decodes everything it sees)."""
    with Recorder(endpoint) as rec:
        yield rec


@pytest.fixture
def session(endpoint: str):
    """A raw Zenoh client session on the router, for publishing test input."""
    s = zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))
    yield s
    s.close()


@pytest.fixture
def keys() -> Keys:
    return Keys("demo")


def machine_busy(load_before: float, steal_percent: float | None) -> str | None:
    """Why a realtime figure says more about the machine than about the chain, or None: other jobs
    held more than every core before the run started, or the hypervisor took a share of the CPU
    time during it that explains missed deadlines (the demo's own criterion)."""
    why = []
    if load_before > (os.cpu_count() or 1):
        why.append(f"machine oversubscribed by other jobs (load average {load_before:.2f} before the run)")
    if steal_percent is not None and steal_percent >= STEAL_NOTE_PERCENT:
        why.append(f"the hypervisor took {steal_percent} % of this machine's CPU time during the run")
    return "; ".join(why) or None


class HostWindow:
    """The machine over a test's run: the load average before it and the host steal since.

    A check that needs the CPU on time (a tracking or step bound that presupposes a real-time chain,
    a wall-clock budget for getting somewhere) runs inside :meth:`on_time`: when it fails and
    :func:`machine_busy` explains the failure, the test is an expected failure saying both; on a
    quiet machine it fails. Checks of correctness (causality, limits, the manifold) stay outside.
    """

    def __init__(self) -> None:
        self.load_before = load_average_1min() or 0.0
        self.meter = HostMeter()

    def busy(self) -> str | None:
        return machine_busy(self.load_before, self.meter.figures()["steal_percent"])

    @contextlib.contextmanager
    def on_time(self, what: str):
        """Run the checks of ``what``; their failure on a busy machine is an expected failure."""
        try:
            yield
        except (AssertionError, TimeoutError, pytest.fail.Exception) as e:
            if busy := self.busy():
                pytest.xfail(f"{what}, a check that needs the CPU on time, failed on a busy machine ({busy}): {e}")
            raise


@pytest.fixture
def host() -> HostWindow:
    """The machine over this test's run (:class:`HostWindow`), from the test's start."""
    return HostWindow()


def wait_until(predicate, timeout: float, poll: float = 0.05, what: str = "condition"):
    """Poll until ``predicate()`` is truthy; fail the test with ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


def planner_done(rec: Recorder) -> bool:
    st = rec.latest_status("planner")
    return st is not None and st.state == State.DONE


def dump(obj) -> str:
    return json.dumps(obj, indent=1, default=str)
