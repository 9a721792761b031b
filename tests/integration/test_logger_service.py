"""The logger process on its own (real router, synthetic traffic from a test session): bad input,
SIGTERM, SIGKILL and the restart that takes over, rotation, sinks without a viewer."""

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
from services.tools.recorder import MessageStore
from tests.integration.harness import DEMO_CONFIG, wait_until
from tests.test_logger import synthetic_run

pytestmark = pytest.mark.integration
RERUN = Path(sys.executable).parent / "rerun"


def start_logger(services, recorder, *args, recording_id: str | None = "it-logger", env=None):
    ids = ("--recording-id", recording_id) if recording_id else ()
    p = services.start("logger", *ids, "--strict", *args, env=env)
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


def wait_logged(recorder, count: int, pid: int | None = None) -> dict:
    """Wait until the logger's Status says it has handled ``count`` messages (all of them arrived),
    besides those it replayed from a predecessor's journal; its Status ``detail``."""
    def detail() -> dict:
        status = recorder.latest_status("logger")
        return (status.detail or {}) if status else {}
    wait_until(lambda: detail().get("messages", 0) >= count + detail().get("replayed", 0), 30,
               what=f"the logger handling {count} messages")
    return detail()


def verify(path) -> None:
    v = subprocess.run([str(RERUN), "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, f"{path}: {v.stdout + v.stderr}"


def split_at_ticks(items, *ticks):
    """``items`` cut after the Tick of each of ``ticks`` (synthetic_run ends every tick with its Tick)."""
    cuts = [i + 1 for i, (_, m) in enumerate(items) if isinstance(m, msg.Tick) and m.seq in ticks]
    return [items[a:b] for a, b in zip([0] + cuts, cuts + [len(items)])]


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


def test_the_message_log_holds_every_stream_sample_a_recorder_of_the_same_traffic_holds(services, recorder, session,
                                                                                          keys, tmp_path):
    """``--messages``: read back (:meth:`MessageStore.from_log`), the logger's message log files every
    data sample as the independent recorder on the router does: the same messages per key, the same
    payloads that do not decode."""
    log = tmp_path / "messages.msgpack"
    p = start_logger(services, recorder, "--rrd", str(tmp_path / "m.rrd"), "--messages", str(log))
    items = synthetic_run(services_config(), ticks=60)
    publish(session, items)
    session.put(keys.measured(2), b"\xc1not msgpack")
    wait_logged(recorder, len(items) + 1)
    code, _ = stop_timed(services, p)
    assert code == 0, services.log("logger")
    logged = MessageStore.from_log(log)
    data = {where: v for where, v in recorder.data.items() if not where[0].startswith("@")}
    assert data and {where: v for where, v in logged.data.items() if not where[0].startswith("@")} == data
    assert logged.invalid_foreign == recorder.invalid_foreign == [(keys.measured(2), logged.invalid_foreign[0][1])]
    assert logged.latest_status("logger") is not None  # the @status space too, the logger's own included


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


def test_a_killed_logger_is_taken_over_by_its_restart(services, recorder, session, tmp_path):
    """SIGKILL, then the restart ``clarkeflow up`` does (``CLARKEFLOW_RESTART=1``): every file passes
    ``rerun rrd verify``, one recording id (the killed logger's), and every tick that reached a
    logger is in the files exactly once; the ticks published while no logger ran are the gap."""
    rrd = tmp_path / "killed.rrd"
    items = synthetic_run(services_config(), ticks=300)
    first, gap, second = split_at_ticks(items, 149, 199)
    p = start_logger(services, recorder, "--rrd", str(rrd), "--flush-s", "0.2", "--derived-every", "1", recording_id=None)
    publish(session, first, rate_hz=100.0)
    wait_logged(recorder, len(first))  # the file holds the rows of the last sync, the journal the rest
    code, _ = stop_timed(services, p, signal.SIGKILL)
    assert code == -signal.SIGKILL
    services.procs = [(name, q) for name, q in services.procs if q is not p]  # killed on purpose
    publish(session, gap)  # nobody records these
    killed_id = read_recording(rrd).recording_ids
    q = start_logger(services, recorder, "--rrd", str(rrd), "--derived-every", "1", recording_id=None,
                     env={"CLARKEFLOW_RESTART": "1"})
    publish(session, second, rate_hz=100.0)
    detail = wait_logged(recorder, len(second))
    code, took = stop_timed(services, q)
    assert code == 0 and took < 5.0, services.log("logger")
    parts = [rrd, tmp_path / "killed.1.rrd"]
    assert set(tmp_path.glob("*.rrd")) == set(parts) and detail["replayed"] > 0, detail
    for part in parts:
        verify(part)
    rec = read_recording(rrd)
    assert rec.parts == [str(x) for x in parts] and rec.recording_ids == killed_id, rec.recording_ids
    expected = list(range(150)) + list(range(200, 300))
    for entity in ("demo/seg/0/measured", "demo/seg/3/joints/command", "demo/seg/2/setpoint/joints/open_loop",
                   "demo/clock", "demo/seg/1/error"):
        ticks, _, _ = rec.scalars(entity)
        assert ticks.tolist() == expected, (entity, sorted(set(range(300)) - set(ticks.tolist()))[:20])
    _, _, goals = rec.scalars("demo/seg/0/goal")
    assert len(goals) == 1  # not written twice
    assert not (tmp_path / ".killed.rrd.journal").exists()  # the complete recording needs none


def test_rotation_by_age_keeps_every_tick_in_verified_parts(services, recorder, session, tmp_path):
    rrd = tmp_path / "rot.rrd"
    p = start_logger(services, recorder, "--rrd", str(rrd), "--rrd-rotate-s", "1", "--flush-s", "0.2",
                     "--robot-every", "1", "--derived-every", "1")
    items = synthetic_run(services_config(), ticks=350)
    publish(session, items, rate_hz=100.0)
    wait_logged(recorder, len(items))
    code, _ = stop_timed(services, p)
    assert code == 0, services.log("logger")
    parts = sorted(tmp_path.glob("rot*.rrd"), key=lambda x: (len(x.name), x.name))
    assert len(parts) >= 3 and parts[0] == rrd, parts
    for part in parts:
        verify(part)
        alone = read_recording(part, parts=False)
        assert alone.recording_ids == ["it-logger"] and alone.blueprints == 1
        assert alone.static_value("demo/config", "TextDocument:text")  # each part stands alone
    rec = read_recording(rrd)
    assert len(rec.parts) == len(parts)
    for entity in ("demo/seg/0/measured", "demo/seg/3/setpoint/joints", "demo/clock"):
        ticks, _, _ = rec.scalars(entity)
        assert ticks.tolist() == list(range(350)), entity
    rt, _, _ = rec.column("demo/robot/measured/backbone", "LineStrips3D:strips")
    assert rt.tolist() == list(range(350))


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
    # the token is up before the recording opens: the web server is up once its URL is printed
    wait_until(lambda: "web viewer:" in services.log("logger"), 30, what="the web viewer's URL")
    import urllib.request
    with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=5) as r:
        assert r.status == 200
    code, took = stop_timed(services, p)
    assert code == 0 and took < 3.0, (took, services.log("logger"))
    assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in services.log("logger")


def services_config():
    from common.wire.config import load_config
    return load_config(DEMO_CONFIG)
