"""Screenshot of a clarkeflow recording in Rerun's web viewer, taken with headless Chromium.

    .venv/bin/python tests/browser/screenshot.py out/demo.rrd --out docs/demo.png [--width 1600 --height 900]

Hosts the web viewer with ``rerun --serve-web`` and the recording over plain HTTP on free loopback
ports, opens the viewer in Debian's headless Chromium (software rendering) under Playwright
(``webviewer.py``), waits until the viewer says the whole recording is in, lets it draw for
``--settle`` seconds and saves a PNG. ``--thumb W`` also scales the image down to W pixels wide
(Pillow) for a small file to commit.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.parse
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a script: python tests/browser/screenshot.py
    sys.path.insert(0, str(ROOT))

from tests.browser import webviewer as wv  # noqa: E402

CHROMIUM = wv.CHROMIUM


def tab_blueprint(tab: str, path: Path, config_path: str | None = None, robot: str | None = None) -> Path:
    """Write an ``.rbl`` with the logger's blueprint showing ``tab`` (it replaces the recording's own)."""
    from common.wire.config import default_config_path, load_config
    from services.logger.blueprint import blueprint
    from services.logger.service import APPLICATION_ID

    config = load_config(config_path or default_config_path())
    blueprint(config, robot or config.robot.name, active_tab=tab).save(APPLICATION_ID, path)
    return path


def screenshot(rrd: str | Path, out: str | Path, width: int = 1600, height: int = 900, settle_s: float = 3.0,
               timeout_s: float = 180.0, chromium: str = CHROMIUM, tab: str | None = None, optimize: bool = False,
               log=lambda text: None) -> Path:
    """Show ``rrd`` in the web viewer in headless Chromium and save a PNG of the page to ``out``.

    Waits until the viewer has the whole recording (at most ``timeout_s``; a software-rendered page
    ingests the 5.5 MB lockstep demo in about 25 s on two quiet cores), then ``settle_s`` more for
    the last frames. ``tab``: show this tab of the logger's blueprint instead of the recording's
    default. ``optimize``: serve a compacted copy (``rerun rrd optimize``: fewer chunks, loads about
    twice as fast).
    """
    rrd, out = Path(rrd).resolve(), Path(out)
    if not rrd.exists():
        raise FileNotFoundError(rrd)
    tmp = Path(tempfile.mkdtemp(prefix="clarkeflow-shot-"))
    try:
        www = tmp / "www"
        www.mkdir()
        if optimize:
            with open(www / "recording.rrd", "wb") as f:
                subprocess.run([wv.rerun_executable(), "rrd", "optimize", str(rrd)], stdout=f,
                               stderr=subprocess.DEVNULL, check=True, timeout=timeout_s)
        else:
            (www / "recording.rrd").symlink_to(rrd)
        if tab:
            tab_blueprint(tab, www / "tab.rbl")
        with wv.serve_dir(www) as files, wv.rerun_web_viewer(tmp / "rerun.log") as viewer, \
                wv.chromium(chromium) as browser:
            sources = [f"{files}/recording.rrd"] + ([f"{files}/tab.rbl"] if tab else [])
            url = f"{viewer}/?" + "&".join(f"url={urllib.parse.quote(u, safe='')}" for u in sources)
            log(f"viewer: {url}")
            t0 = time.monotonic()
            with wv.ViewerPage(browser, url, width, height, timeout_s=timeout_s) as page:
                page.wait(wv.loaded, timeout_s, "whole recording loaded")
                log(f"recording loaded in {time.monotonic() - t0:.1f} s; letting it draw for {settle_s} s")
                page.page.wait_for_timeout(settle_s * 1000)
                out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(out)
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def thumbnail(src: Path, dst: Path, width: int, colors: int = 128) -> Path:
    """A smaller PNG (Pillow): scaled to ``width`` and palette-quantised."""
    from PIL import Image

    img = Image.open(src).convert("RGB")
    h = round(img.height * width / img.width)
    img = img.resize((width, h), Image.LANCZOS).quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    img.save(dst, optimize=True)
    return dst


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("rrd", help="recording to show (e.g. out/demo.rrd)")
    p.add_argument("--out", default="out/demo.png", help="PNG to write (default out/demo.png)")
    p.add_argument("--width", type=int, default=1600)
    p.add_argument("--height", type=int, default=900)
    p.add_argument("--settle", type=float, default=3.0,
                   help="seconds to let the viewer draw after the whole recording is in (default 3)")
    p.add_argument("--timeout", type=float, default=180.0, help="give up loading after this many seconds")
    p.add_argument("--tab", help="show this tab of the logger's blueprint (Closed loop, Clarke, Plan, Services, Setup)")
    p.add_argument("--thumb", type=int, metavar="W", help="also scale the PNG down to W pixels wide (in place)")
    p.add_argument("--chromium", default=CHROMIUM)
    p.add_argument("--optimize", action="store_true",
                   help="serve a compacted copy (rerun rrd optimize): fewer chunks, loads faster")
    args = p.parse_args(argv)
    if not Path(args.chromium).exists():
        print(f"{args.chromium} not found: install Debian's chromium (apt-get install chromium)", file=sys.stderr)
        return 2
    out = screenshot(args.rrd, args.out, args.width, args.height, args.settle, args.timeout, chromium=args.chromium,
                     tab=args.tab, optimize=args.optimize, log=lambda text: print(text, file=sys.stderr))
    if args.thumb:
        thumbnail(out, out, args.thumb)
    print(f"{out} ({out.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
