"""Browser check: the web viewer shows a logger recording in headless Chromium (``screenshot.py``).

Skips when Debian's ``chromium`` is not installed (``apt-get install chromium``). The recording is a
short synthetic one written by the logger's own writer (loads in seconds in a software-rendered page).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import screenshot  # noqa: E402

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not Path(screenshot.CHROMIUM).exists(),
                                 reason=f"{screenshot.CHROMIUM} not installed (Debian package chromium): "
                                        f"the browser check needs a headless Chromium")]


def synthetic_recording(path: Path) -> Path:
    import rerun as rr

    from services.logger.service import APPLICATION_ID, RerunWriter
    from services.logger.blueprint import blueprint
    from services.logger.rows import LogModel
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


def test_web_viewer_renders_a_recording(tmp_path):
    rrd = synthetic_recording(tmp_path / "synthetic.rrd")
    png = screenshot.screenshot(rrd, tmp_path / "shot.png", width=1280, height=720, settle_s=15.0, timeout_s=120.0)
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    try:
        from PIL import Image
    except ImportError:  # Pillow is optional: size is a weaker proxy for "something was drawn"
        assert len(data) > 30_000
        return
    img = Image.open(png).convert("RGB")
    assert img.size == (1280, 720)
    colours = img.getcolors(maxcolors=1 << 20)
    # the loading screens have < 1000 colours; the drawn robot and plots ~10 000
    assert colours is not None and len(colours) > 3000, len(colours or [])
