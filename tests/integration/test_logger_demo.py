"""A short lockstep demo with the logger (real processes), its ``.rrd`` read back in Python.

One module-scoped run of ``services.tools.demo.run_demo`` (the logger started first, Rerun strict mode in
every process through ``RERUN_STRICT=1``); the recording is compared with what was published, as the
logger's message log (the demo's summary's source) holds it.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from common.wire.config import load_config
from common.kinematics import segment_transform
from services.tools import demo
from services.tools.launcher import default_launch_path
from services.logger.geometry import RobotShape
from services.logger.read import read_recording
from services.logger.rows import entity_tree
from services.tools.recorder import MessageStore
from tests.integration.harness import DEMO_CONFIG

pytestmark = pytest.mark.integration
CONFIG = load_config(DEMO_CONFIG)
RERUN = Path(sys.executable).parent / "rerun"
STREAMS = ("setpoint", "measured", "command", "joints/measured", "joints/command")


def run_demo_capturing(out: Path, lockstep: bool, run_id: str, moves: int = 1):
    """``run_demo`` with the logger; ``rec``: every message of the run, from the logger's message log
    (what the summary is computed from; ``test_logger_service`` checks that log against a recorder)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("RERUN_STRICT", "1")
    mp.setenv("CLARKEFLOW_RUN_ID", run_id)
    t0 = time.monotonic()
    try:
        summary = demo.run_demo(str(DEMO_CONFIG), out, lockstep=lockstep, seed=1, moves=moves,
                                launch_path=str(default_launch_path()), rrd=True, quiet=True, timeout_s=300.0)
    finally:
        mp.undo()
    return SimpleNamespace(summary=summary, rec=MessageStore.from_log(out / demo.MESSAGE_LOG), out=out,
                           wall=time.monotonic() - t0, log=(out / "services.log").read_text())


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    r = run_demo_capturing(tmp_path_factory.mktemp("logger-demo"), lockstep=True, run_id="it-logger-demo")
    r.recording = read_recording(r.out / "demo.rrd")
    return r


def messages_by_seq(rec, kind, k):
    return {m.seq: m for m in rec.get(kind, k)}


def test_demo_writes_and_announces_the_recording(run, capsys):
    s = run.summary
    assert s["ok"], s["checks"]
    assert s["recording"] == str(run.out / "demo.rrd")
    loggers = [p for p in s["processes"] if p["service"] == "logger"]
    assert loggers and all(p["exit"] == 0 for p in loggers), loggers
    assert "Traceback" not in run.log
    demo.print_summary(s, run.out)
    assert f"rerun {run.out / 'demo.rrd'}" in capsys.readouterr().out
    assert run.recording.recording_ids == ["it-logger-demo"]
    assert run.recording.blueprints == 1


def test_rerun_rrd_verify_passes(run):
    p = subprocess.run([str(RERUN), "rrd", "verify", str(run.out / "demo.rrd")], capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr


def test_every_expected_entity_exists_for_every_segment(run):
    rec = run.recording
    expected = {p for p, what in entity_tree(CONFIG).items() if "static" not in what}
    services = {"sim", "trajectory", "planner", "logger"} | {f"{s}/{k}" for s in ("encoder", "controller")
                                                             for k in range(CONFIG.K)}
    expected |= {f"demo/status/{s}" for s in services} | {f"demo/missed/{s}" for s in services}
    assert not expected - rec.entities, sorted(expected - rec.entities)
    for entity in expected:
        assert rec.timelines(entity) == {"tick", "sim_time"}, entity  # never the logger's clock (log_time)
    for k, seg in enumerate(CONFIG.segments):
        _, _, q = rec.scalars(f"demo/seg/{k}/joints/measured")
        assert q.shape[1] == seg.n
    assert "StateChange:state" in rec.components("demo/status/sim")


def test_recorded_values_match_what_was_published(run):
    rec, recording = run.rec, run.recording
    for k in range(CONFIG.K):
        for kind in STREAMS:
            published = messages_by_seq(rec, kind, k)
            ticks, times, values = recording.scalars(f"demo/seg/{k}/{kind}")
            assert len(set(ticks.tolist())) == len(ticks), f"{kind} {k}: duplicate rows"
            assert ticks[0] == 0, f"{kind} {k}: the logger missed the start"
            common = [i for i, tk in enumerate(ticks) if tk in published]
            assert len(common) >= 0.99 * len(published), f"{kind} {k}: {len(common)} of {len(published)}"
            field = "q" if kind.startswith("joints") else "rho"
            np.testing.assert_array_equal(values[common], [getattr(published[ticks[i]], field) for i in common])
            np.testing.assert_allclose(times, ticks * CONFIG.sim.dt, rtol=0, atol=1e-9)
        last = rec.get("measured", k)[-1]
        ticks, _, rho = recording.scalars(f"demo/seg/{k}/measured")
        # the recording ends at the last tick the logger received
        assert ticks[-1] == last.seq, (ticks[-1], last.seq)
        np.testing.assert_array_equal(rho[list(ticks).index(last.seq)], last.rho)


def test_backbone_tip_is_the_segment_transform_of_the_measured_coordinates(run):
    recording, shape = run.recording, RobotShape.from_config(CONFIG)
    ticks, _, strips = recording.column("demo/robot/measured/backbone", "LineStrips3D:strips")
    meas = {k: dict(zip(*recording.scalars(f"demo/seg/{k}/measured")[::2])) for k in range(CONFIG.K)}
    for i in (len(ticks) // 2, len(ticks) - 1):
        tick = int(ticks[i])
        assert len(strips[i]) == CONFIG.K
        T = np.eye(4)
        for k in range(CONFIG.K):
            rho = np.asarray(meas[k][tick])
            local = segment_transform(rho, shape.d_ref[k], shape.l[k])
            T = T @ local
            tip = np.asarray(strips[i][k][-1])
            np.testing.assert_allclose(tip, T[:3, 3], atol=1e-6)  # float32 in the recording
            if k == 0:
                np.testing.assert_allclose(tip, local[:3, 3], atol=1e-6)
            assert len(strips[i][k]) == shape.points
        tips = [recording.column(f"demo/robot/measured/tip/{k}", c) for k in range(CONFIG.K)
                for c in ("Transform3D:translation", "Transform3D:mat3x3")]
        tt, _, trans = tips[-2]
        _, _, mat = tips[-1]
        j = int(np.searchsorted(tt, tick))
        np.testing.assert_allclose(trans[j][0] if np.ndim(trans[j]) == 2 else trans[j], T[:3, 3], atol=1e-6)
        m = np.asarray(mat[j]).reshape(-1)[:9].reshape(3, 3).T  # stored column-major
        np.testing.assert_allclose(m, T[:3, :3], atol=1e-6)
    _, _, tendons = recording.column("demo/robot/measured/tendons", "LineStrips3D:strips")
    assert len(tendons[-1]) == sum(s.n for s in CONFIG.segments)
    _, _, disks = recording.column("demo/robot/measured/disks", "Cylinders3D:centers")
    assert len(disks[-1]) == CONFIG.K * shape.disks


def test_static_metadata_is_logged_once(run):
    recording = run.recording
    assert len(recording.static["demo/config"]) == 1
    text = recording.static_value("demo/config", "TextDocument:text")
    text = text[0] if isinstance(text, list) else text
    assert "Table I" in text and "v_max" in text
    for k, seg in enumerate(CONFIG.segments):
        n = recording.static_value(f"demo/seg/{k}", "n")
        assert (n[0] if isinstance(n, list) else n) == seg.n
        np.testing.assert_allclose(recording.static_value(f"demo/seg/{k}", "psi"), seg.psi)


def test_the_plan_is_sampled_over_the_whole_move(run):
    plan = run.rec.get("plan")[-1]
    for k in range(CONFIG.K):
        ticks, times, rho = run.recording.scalars(f"demo/plan/seg/{k}")
        assert times[0] == pytest.approx(plan.t0) and times[-1] >= plan.t_end - 1e-9
        np.testing.assert_allclose(rho[-1], plan.segments[k].goal, atol=1e-12)
        sp = messages_by_seq(run.rec, "setpoint", k)
        both = [i for i, tk in enumerate(ticks) if tk in sp]
        np.testing.assert_allclose(rho[both], [sp[ticks[i]].rho for i in both], atol=1e-12)


@pytest.mark.slow
def test_logger_cpu_at_100_hz_four_segments(tmp_path):
    """Realtime 100 Hz x 4 segments: the logger's own CPU (it reports utime + stime over its run on
    its Status, ``detail.cpu_share``, and in its last log line). Noisy on a shared machine: the bound
    is generous; the figure is printed."""
    r = run_demo_capturing(tmp_path, lockstep=False, run_id="it-logger-cpu")
    status = r.rec.latest_status("logger")
    assert status is not None and "cpu_share" in status.detail, status
    line = [ln for ln in r.log.splitlines() if "[logger] logged" in ln][-1]
    print(f"\nlogger at 100 Hz x {CONFIG.K} segments: {line.split('; ', 1)[1]}")
    assert status.detail["cpu_share"] < 0.6, line
