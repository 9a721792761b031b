"""The logger process on its own (real router, synthetic traffic from a test session): bad input,
SIGTERM and SIGKILL, sinks without a viewer."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.wire import messages as msg
from common.runtime.node import alive_services
from services.tools.demo import free_port
from services.logger.read import read_recording
from tests.integration.harness import DEMO_CONFIG, wait_until
from tests.test_logger import synthetic_run

pytestmark = pytest.mark.integration
RERUN = Path(sys.executable).parent / "rerun"


def start_logger(services, recorder, *args):
    p = services.start("logger", "--recording-id", "it-logger", "--strict", *args)
    wait_until(lambda: p.poll() is not None or "logger" in alive_services(recorder.session, recorder.keys, 0.3),
               30, what="logger alive")
    assert p.poll() is None, services.log("logger")
    time.sleep(0.3)  # subscriptions are declared right after the liveliness token
    return p


def publish(session, items, rate_hz: float | None = None):
    period = None if rate_hz is None else 1.0 / rate_hz
    t0 = time.monotonic()
    for key, m in items:
        session.put(key, msg.encode(m), congestion_control=zenoh.CongestionControl.BLOCK)
        if period and isinstance(m, msg.Tick):
            delay = t0 + (m.seq + 1) * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)


def wait_logged(recorder, count: int) -> None:
    """Wait until the logger's Status says it has handled ``count`` messages (all of them arrived)."""
    def logged() -> int:
        status = recorder.latest_status("logger")
        return (status.detail or {}).get("messages", 0) if status else 0
    wait_until(lambda: logged() >= count, 30, what=f"the logger handling {count} messages")


def stop_timed(services, p, sig=signal.SIGTERM) -> tuple[int, float]:
    t0 = time.monotonic()
    code = services.stop(p, sig)
    return code, time.monotonic() - t0


def test_bad_input_is_reported_and_recorded(services, recorder, session, keys, tmp_path):
    rrd = tmp_path / "bad.rrd"
    p = start_logger(services, recorder, "--rrd", str(rrd))
    good = msg.Clarke(seq=3, t=0.03, rho=(0.001, 0.002))
    session.put(keys.measured(0), b"\xc1not msgpack")
    session.put(keys.measured(1), msg.encode(msg.Clarke(seq=1, t=0.01, rho=(0.0, 0.0))).replace(b"rho", b"rhx"))
    session.put(keys.measured(0), msg.encode(good))
    errors = wait_until(lambda: [e for e in recorder.get("@errors", None) if e.key.startswith(keys.root)]
                        if len(recorder.get("@errors", None)) >= 2 else None, 10, what="two Errors from the logger")
    assert {e.key for e in errors} == {keys.measured(0), keys.measured(1)}
    assert p.poll() is None  # still running
    code, took = stop_timed(services, p)
    assert code == 0 and took < 5.0, services.log("logger")
    rec = read_recording(rrd)
    _, _, text = rec.texts("demo/errors/logger")
    assert any("not msgpack" in t for t in text) and any("missing field 'rho'" in t for t in text), text
    ticks, _, rho = rec.scalars("demo/seg/0/measured")
    assert ticks.tolist() == [3] and rho[0].tolist() == list(good.rho)


def test_sigterm_flushes_and_closes_a_complete_file(services, recorder, session, tmp_path):
    rrd = tmp_path / "term.rrd"
    p = start_logger(services, recorder, "--rrd", str(rrd))
    items = synthetic_run(services_config(), ticks=80)
    publish(session, items)
    last = [m for key, m in items if key.endswith("seg/3/measured")][-1]
    time.sleep(0.5)
    code, took = stop_timed(services, p)
    assert code == 0 and took < 5.0
    v = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stdout + v.stderr
    ticks, _, rho = read_recording(rrd).scalars("demo/seg/3/measured")
    assert ticks[-1] == last.seq and np.array_equal(rho[-1], last.rho)
    rt, _, _ = read_recording(rrd).column("demo/robot/measured/backbone", "LineStrips3D:strips")
    assert rt[-1] == last.seq  # the final, possibly incomplete, poses are written on exit too


def test_a_killed_logger_leaves_a_readable_file(services, recorder, session, tmp_path):
    rrd = tmp_path / "killed.rrd"
    p = start_logger(services, recorder, "--rrd", str(rrd))
    publish(session, synthetic_run(services_config(), ticks=150), rate_hz=100.0)
    time.sleep(1.5)  # > one sink flush period
    code, _ = stop_timed(services, p, signal.SIGKILL)
    assert code == -signal.SIGKILL
    services.procs = [(name, q) for name, q in services.procs if q is not p]  # killed on purpose
    ticks, _, _ = read_recording(rrd).scalars("demo/seg/0/measured")
    assert len(ticks) == 150


def test_no_viewer_does_not_block_or_delay_exit(services, recorder, session, tmp_path):
    rrd = tmp_path / "noviewer.rrd"
    nobody = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    p = start_logger(services, recorder, "--rrd", str(rrd), "--connect-viewer", nobody)
    items = list(synthetic_run(services_config(), ticks=20))
    publish(session, items)
    wait_logged(recorder, len(items))
    code, took = stop_timed(services, p)
    assert code == 0 and took < 3.0, (took, services.log("logger"))
    assert "no viewer at" in services.log("logger")
    assert len(read_recording(rrd).scalars("demo/seg/0/measured")[0]) == 20


def test_serve_web_prints_the_viewer_url_and_exits_quickly(services, recorder, session):
    web, grpc = free_port(), free_port()
    p = start_logger(services, recorder, "--serve-web", "--web-port", str(web), "--grpc-port", str(grpc))
    publish(session, synthetic_run(services_config(), ticks=20))
    import urllib.request
    with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=5) as r:
        assert r.status == 200
    code, took = stop_timed(services, p)
    assert code == 0 and took < 3.0, (took, services.log("logger"))
    assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in services.log("logger")


def services_config():
    from common.wire.config import load_config
    return load_config(DEMO_CONFIG)
