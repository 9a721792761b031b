"""Several machines, simulated on loopback: two routers linked to each other, services split across
them (the robot side and the control side of ``deploy/two-hosts.toml``), clients of their local router."""

import subprocess
import sys

import numpy as np

from services.tools.demo import free_port, wait_port
from services.tools.launcher import load_launch
from services.tools.recorder import Recorder
from tests.integration.harness import DEMO_CONFIG, ROOT, Services, planner_done, wait_until


def _router(listen: str, connect: str | None, log_path):
    cmd = [sys.executable, "-m", "services.cli", "router", "--config", str(DEMO_CONFIG), "--listen", listen]
    if connect:
        cmd += ["--connect", connect]
    with open(log_path, "w") as log:
        return subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)


def test_services_split_over_two_linked_routers(tmp_path):
    a, b = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    routers = [_router(a, None, tmp_path / "router-a.log")]
    assert wait_port(a)
    routers.append(_router(b, a, tmp_path / "router-b.log"))
    assert wait_port(b)
    specs = load_launch(ROOT / "deploy" / "two-hosts.toml", 4)
    host_endpoint = {"robot": a, "control": b}
    procs = {}
    try:
        with Recorder(b) as rec:  # observes from the control side
            for spec in specs:
                if spec.service == "logger":
                    continue
                s = procs.setdefault(spec.host, Services(host_endpoint[spec.host], tmp_path))
                extra = ("--lockstep",) if spec.service == "sim" else ()
                s.start(spec.service, "--mode", "client", *extra, segment=spec.segment)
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
        for r in routers:
            r.terminate()
            r.wait(10)
    assert all(c == 0 for c in codes.values()), codes
