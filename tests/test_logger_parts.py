"""The logger's files without Zenoh: numbered parts, the journal, rows above a floor, and the
take-over of a killed logger's files (a footerless part, a journal) read back as one recording."""

from __future__ import annotations

import subprocess

import msgpack
import numpy as np
import rerun as rr

from services.logger.blueprint import blueprint
from services.logger.parts import (Journal, clean, column_entity, existing_parts, finalize, has_footer,
                                   journal_path, part_number, part_path, recover, rerun_cli)
from services.logger.read import read_recording
from services.logger.rows import Columns, LogModel
from services.logger.service import RerunWriter
from tests.test_logger import CONFIG, synthetic_run


def test_part_names_and_which_files_belong_to_a_recording(tmp_path):
    base = tmp_path / "run.rrd"
    assert part_path(base, 0) == base and part_path(base, 12) == tmp_path / "run.12.rrd"
    for name in ("run.rrd", "run.2.rrd", "run.10.rrd", "run.x.rrd", "other.1.rrd", "run.1.rrd.tmp", "run.1.mcap"):
        (tmp_path / name).write_bytes(b"")
    assert existing_parts(base) == [base, tmp_path / "run.2.rrd", tmp_path / "run.10.rrd"]
    assert part_number(base, tmp_path / "run.10.rrd") == 10 and part_number(base, tmp_path / "run.x.rrd") is None
    journal_path(base).write_bytes(b"x")
    clean(base)  # a fresh recording: numbered parts and the journal of an earlier run go
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.1.rrd", "run.1.mcap", "run.1.rrd.tmp", "run.rrd",
                                                        "run.x.rrd"]
    assert existing_parts(tmp_path / "missing" / "run.rrd") == []
    assert column_entity("/demo/robot/measured/tip/3") == "robot/measured"
    assert column_entity("/demo/seg/2/setpoint/joints") == "seg/2/setpoint/joints"


def test_journal_round_trip_torn_frame_and_clear_keeps_the_last_appends(tmp_path):
    path = tmp_path / ".j"
    j = Journal(path, keep=1)
    j.append([("clarke/demo/clock", b"\x01"), ("clarke/demo/seg/0/measured", b"\x02\x03")])
    j.append([("clarke/demo/clock", b"\x04")])
    assert Journal.read(path) == [("clarke/demo/clock", b"\x01"), ("clarke/demo/seg/0/measured", b"\x02\x03"),
                                  ("clarke/demo/clock", b"\x04")]
    j.clear()
    assert Journal.read(path) == [("clarke/demo/clock", b"\x04")]
    j.append([("k", b"\x05")])
    j.close(remove=False)
    torn = path.read_bytes() + msgpack.packb(("k", b"\x06" * 50))[:-10]  # a kill in the middle of a write
    path.write_bytes(torn + b"")
    assert Journal.read(path) == [("clarke/demo/clock", b"\x04"), ("k", b"\x05")]
    path.write_bytes(msgpack.packb(["not", "a", "frame"]) + msgpack.packb(("k", b"\x07")))
    assert Journal.read(path) == [("k", b"\x07")]
    assert Journal.read(tmp_path / "none") == []


def test_columns_after_a_floor():
    ticks, times = np.arange(5, dtype=np.int64), np.arange(5) * 0.01
    c = Columns("seg/0/measured", "scalars", ticks, times, {"scalars": np.arange(10.0).reshape(5, 2)})
    up = c.after(2)
    assert up.ticks.tolist() == [3, 4] and up.data["scalars"].tolist() == [[6.0, 7.0], [8.0, 9.0]]
    assert up.times.tolist() == [0.03, 0.04] and c.after(-1) is c and len(c.after(4)) == 0
    ragged = Columns("seg/0/joints/external", "scalars", ticks[:3], times[:3],
                     {"scalars": [np.zeros(3), np.ones(5), np.full(3, 2.0)]})
    assert [v.tolist() for v in ragged.after(0).data["scalars"]] == [[1.0] * 5, [2.0] * 3]
    text = Columns("plan", "text", ticks[:2], times[:2], {"text": ["a", "b"], "level": ["INFO", "WARN"]})
    assert text.after(0).data == {"text": ["b"], "level": ["WARN"]}


def write_part(path, items, recording_id, floors=None, footer=True, robot_every=1):
    """Record ``items`` into ``path`` as the logger does (footerless = what a SIGKILL leaves)."""
    rec = rr.RecordingStream("clarkeflow", recording_id=recording_id)
    if footer:
        rec.set_sinks(rr.FileSink(str(path)), default_blueprint=blueprint(CONFIG, "demo"))
    else:
        rec.save(str(path), default_blueprint=blueprint(CONFIG, "demo"), write_footer=False)
    writer = RerunWriter(rec, CONFIG, "demo")
    writer.floors.update(floors or {})
    writer.write_static()
    model = LogModel(CONFIG, "demo", robot_every=robot_every)
    for key, m in items:
        model.add(key, m)
    writer.write(model.take(final=True))
    rec.flush(timeout_sec=5.0)
    rec.disconnect()
    return writer


def test_a_killed_loggers_files_are_taken_over(tmp_path):
    """A footerless part and a journal: finalised (``rerun rrd verify`` passes), its id and newest
    ticks read, the journal handed back for replay; the next part skips rows at or before the floors."""
    rr.set_strict_mode(True)
    base = tmp_path / "run.rrd"
    items = synthetic_run(CONFIG, ticks=80, seed=5)
    cut = next(i for i, (_, m) in enumerate(items) if type(m).__name__ == "Tick" and m.seq == 49) + 1
    write_part(base, items[:cut], "the-run", footer=False)
    assert not has_footer(base)
    Journal(journal_path(base)).append([("clarke/demo/clock", b"raw")])
    got = recover(base)
    assert got.recording_id == "the-run" and got.next_part == 1 and got.finalized == [base]
    assert got.replay == [("clarke/demo/clock", b"raw")]
    assert got.floors["seg/0/measured"] == 49 and got.floors["robot/measured"] == 49 and got.floors["clock"] == 49
    assert has_footer(base)
    v = subprocess.run([str(rerun_cli()), "rrd", "verify", str(base)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0, v.stdout + v.stderr
    # the successor gets some of the same messages again (latched goals, a replayed tail): skipped
    writer = write_part(part_path(base, 1), items[cut - 40:], "the-run", floors=got.floors)
    assert "seg/0/measured" not in writer.floors  # past the floor: no longer checked
    rec = read_recording(base)
    assert rec.recording_ids == ["the-run"] and rec.parts == [str(base), str(part_path(base, 1))]
    for entity in ("demo/seg/0/measured", "demo/seg/2/error", "demo/clock"):
        assert rec.scalars(entity)[0].tolist() == list(range(80)), entity
    assert len(rec.scalars("demo/seg/0/goal")[0]) == 1
    rt, _, _ = rec.column("demo/robot/measured/backbone", "LineStrips3D:strips")
    assert rt.tolist() == list(range(80))


def test_finalize_keeps_a_damaged_original_aside(tmp_path):
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not an rrd at all")
    kept = finalize(bad)
    assert kept == tmp_path / "bad.rrd.orphan" and kept.read_bytes() == b"not an rrd at all"
    v = subprocess.run([str(rerun_cli()), "rrd", "verify", str(bad)], capture_output=True, text=True, timeout=60)
    assert v.returncode == 0 and not list(tmp_path.glob(".*finalize")), v.stdout + v.stderr
