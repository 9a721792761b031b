"""Several machines, simulated on loopback: two routers linked to each other, services split across
them (the robot side and the control side of ``deploy/two-hosts.toml``), clients of their local router."""

import subprocess
import sys

from services.tools.demo import free_port, wait_port
from services.tools.recorder import Recorder
from tests.integration.harness import DEMO_CONFIG, ROOT, Services, run_split_over_two_routers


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
    host_endpoint = {"robot": a, "control": b}
    try:
        with Recorder(b) as rec:  # observes from the control side
            codes = run_split_over_two_routers(rec, lambda host: Services(host_endpoint[host], tmp_path),
                                               ("--mode", "client"))
    finally:
        for r in routers:
            r.terminate()
            r.wait(10)
    assert all(c == 0 for c in codes.values()), codes
