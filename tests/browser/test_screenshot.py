"""The tool that makes ``docs/demo.png`` (``screenshot.py``): a PNG of the web viewer with the robot drawn.

Skips, saying why, when Debian's ``chromium`` is not installed (``.ci/run`` installs it). The recording is
a short synthetic one written by the logger's own writer (it loads in seconds in a software-rendered page).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.browser import screenshot
from tests.browser import webviewer as wv

pytestmark = [pytest.mark.integration, pytest.mark.slow,
              pytest.mark.skipif(wv.skip_reason() is not None, reason=wv.skip_reason() or "")]


def synthetic_recording(path: Path) -> Path:
    import rerun as rr

    from services.logger.blueprint import blueprint
    from services.logger.rows import LogModel
    from services.logger.service import APPLICATION_ID, RerunWriter
    from tests.test_logger import CONFIG, synthetic_run

    rec = rr.RecordingStream(APPLICATION_ID, recording_id="browser-check")
    rec.set_sinks(rr.FileSink(str(path)), default_blueprint=blueprint(CONFIG, "demo"))
    model, writer = LogModel(CONFIG), RerunWriter(rec, CONFIG, "demo")
    writer.write_static()
    for key, m in synthetic_run(CONFIG, ticks=120):
        model.add(key, m)
    writer.write(model.take(final=True))
    rec.flush(timeout_sec=5.0)
    rec.disconnect()
    return path


def test_screenshot_tool_draws_the_robot(tmp_path):
    from PIL import Image

    from services.logger.blueprint import seg_color
    from tests.test_logger import CONFIG

    rrd = synthetic_recording(tmp_path / "synthetic.rrd")
    png = screenshot.screenshot(rrd, tmp_path / "shot.png", width=1024, height=640, settle_s=1.0, timeout_s=120.0)
    img = Image.open(png)
    assert img.size == (1024, 640)
    # the blueprint puts the 3D view in the left 2/5 of the page, under the top bar: the robot is
    # there, every segment in its colour
    left = tmp_path / "left.png"
    img.crop((0, 64, 400, 600)).save(left)
    counts = wv.hue_pixels(left.read_bytes(), [seg_color(k) for k in range(CONFIG.K)])
    assert all(c >= 40 for c in counts), f"robot segment colours in the 3D view: {counts} pixels"
