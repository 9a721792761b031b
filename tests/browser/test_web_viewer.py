"""The Rerun views in a real browser: Rerun's web viewer in headless Chromium, driven by Playwright.

Three checks of what a person sees in the page (``webviewer.py`` reads it: the viewer's own state and
egui's accessibility tree of the frame on screen, plus pixels of the 3D view):

1. the lockstep demo's recording file opens: the blueprint's five tabs are there and each shows its
   views when clicked, the 3D view shows the robot in its segment colours, and the timeline reaches
   the run's last tick;
2. live: a lockstep run streams through ``clarkeflow logger --serve-web`` into a page opened before
   the run started, and the page's time control advances while the run goes on;
3. the URL that ``--serve-web`` prints, copied as it is, opens that logger's recording.

Real processes (a router on a free loopback port, the services, the logger, ``rerun --serve-web``,
Chromium), all stopped at teardown. Skips, saying why, when Debian's ``chromium`` is missing
(``.ci/run`` installs it).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from common.wire.config import load_config
from tests.browser import webviewer as wv
from tests.integration.harness import DEMO_CONFIG, ROOT, HostWindow, Services, router, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.slow,
              pytest.mark.skipif(wv.skip_reason() is not None, reason=wv.skip_reason() or "")]

TABS = ["Closed loop", "Clarke", "Plan", "Services", "Setup"]  # the words, not the code's constant
ROBOT_VIEW = "robot (m): measured (colour), desired (white)"
WIDTH, HEIGHT = 1024, 640  # small: software rendering draws every pixel on the CPU
LOAD_TIMEOUT_S = 300.0  # for a machine loaded by others (seen: load average 40); quiet, the demo's file loads in ~25 s
READ_TIMEOUT_S = 120.0  # for each read of the live time control
CONFIG = load_config(DEMO_CONFIG)


@pytest.fixture(scope="module")
def browser():
    with wv.chromium() as b:
        yield b


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """``clarkeflow demo --lockstep --moves 1 --out DIR``: DIR/demo.rrd and DIR/summary.json."""
    out = tmp_path_factory.mktemp("browser-demo")
    r = subprocess.run([sys.executable, "-m", "services.cli", "demo", "--lockstep", "--moves", "1", "--out", str(out)],
                       cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out / "demo.rrd", json.loads((out / "summary.json").read_text())


def tab_buttons(page: wv.ViewerPage) -> list[wv.Node]:
    """The tab bar of the blueprint's Tabs container on screen: the row of unlabelled toggle buttons
    (egui_tiles draws a tab's title without naming it to the accessibility tree), left to right."""
    buttons = [n for n in page.tree().values() if n.role == "button" and n.toggled is not None and not n.label
               and n.bounds is not None]
    rows: dict[float, list[wv.Node]] = {}
    for b in buttons:
        rows.setdefault(b.bounds[1], []).append(b)
    row = max(rows.values(), key=len, default=[])
    return sorted(row, key=lambda n: n.bounds[0])


def panes_on_screen(page: wv.ViewerPage) -> set[str]:
    return {n.label for n in page.widgets("pane") if n.label}


# ------------------------------------------------------------------------------ 1. from a file

def test_demo_recording_opens_with_the_blueprint_the_robot_and_the_last_tick(demo_run, browser, tmp_path):
    from services.logger.read import read_recording

    rrd, summary = demo_run
    seen = summary["ticks"] + summary["recorded_ticks_missing"] - 1  # the demo's own recorder: highest tick
    # the recording's last tick, read from the file (the logger may hold a tick the recorder missed)
    last_tick = max(t for chunks in read_recording(rrd).temporal.values() for c in chunks
                    for t in c.to_record_batch().column("tick").to_pylist() if t is not None)
    assert last_tick >= seen, (last_tick, summary)
    www = tmp_path / "www"
    www.mkdir()
    (www / "demo.rrd").symlink_to(rrd)
    with wv.serve_dir(www) as files, wv.rerun_web_viewer(tmp_path / "rerun.log") as viewer, \
            wv.ViewerPage(browser, f"{viewer}/?url={files}/demo.rrd", WIDTH, HEIGHT) as page:
        state = page.wait(wv.loaded, LOAD_TIMEOUT_S, "whole recording loaded")
        (rec,) = state.recordings

        # the timeline reaches the run's last tick, and the time control (following) shows its time
        assert rec.timelines["tick"].end == last_tick, (rec.timelines, summary["ticks"])
        shown, ns = page.wait(lambda p: (t := p.time_control())[1] == round(last_tick * CONFIG.sim.dt * 1e9) and t,
                              30, f"time control at tick {last_tick}")
        assert wv.sim_seconds(shown) == pytest.approx(last_tick * CONFIG.sim.dt), shown

        # the blueprint's tabs, in order, the first one active ...
        assert page.tabs() == [(name, name == TABS[0]) for name in TABS]
        contents = {name: set(page.tab_contents(name)) for name in TABS}
        assert all(contents.values()), contents
        # ... drawn as a tab bar of five; a click on each shows that tab's views and only those
        buttons = tab_buttons(page)
        assert [b.toggled for b in buttons] == ["true"] + ["false"] * (len(TABS) - 1), buttons
        for name, button in zip(TABS, buttons):
            page.page.mouse.click(*button.center())
            views = contents[name]
            on_screen = page.wait(lambda p: (v := panes_on_screen(p)) >= views and v, 30,
                                  f"the views of tab {name!r} on screen ({sorted(views)})")
            others = set().union(*(contents[t] for t in TABS if t != name)) - views
            assert not others & on_screen, (name, others & on_screen)
            assert (name, True) in page.tabs(), page.tabs()

        # the 3D view is not blank: the robot, in each segment's colour
        from services.logger.blueprint import seg_color

        (robot,) = [n for n in page.widgets("pane") if n.label == ROBOT_VIEW]
        png = page.screenshot(tmp_path / "page.png")
        shot = page.screenshot(tmp_path / "robot.png", bounds=robot.bounds)
        counts = wv.hue_pixels(shot, [seg_color(k) for k in range(CONFIG.K)])
        assert all(c >= 40 for c in counts), f"robot segment colours in the 3D view: {counts} pixels"
        assert png[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------------------- live

class Live:
    """A router, ``clarkeflow logger --serve-web`` on free ports, and the URL it printed."""

    def __init__(self, services: Services, logger, url: str, recording_id: str, web_port: int, grpc_port: int):
        self.services, self.logger, self.url = services, logger, url
        self.recording_id, self.web_port, self.grpc_port = recording_id, web_port, grpc_port


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    log_dir = tmp_path_factory.mktemp("browser-live")
    with router(log_dir) as endpoint:
        services = Services(endpoint, log_dir)
        try:
            web_port, grpc_port = wv.free_port(), wv.free_port()
            recording_id = f"browser-live-{os.getpid()}"
            logger = services.start("logger", "--serve-web", "--web-port", str(web_port), "--grpc-port",
                                    str(grpc_port), "--recording-id", recording_id)
            line = wait_until(lambda: logger.poll() is not None or re.search(r"web viewer: (\S+)", services.log("logger")),
                              30, what="the logger printing its web viewer URL")
            assert logger.poll() is None, services.log("logger")
            yield Live(services, logger, line.group(1), recording_id, web_port, grpc_port)
        finally:
            codes = services.stop_all()
        assert all(c == 0 for c in codes.values()), (codes, services.log("logger")[-3000:])


def test_the_printed_url_opens_the_loggers_recording(live, browser):
    """A user copies the URL from the logger's output: exactly that URL shows this logger's recording
    (its id, its blueprint's tabs), with nothing else given to the page."""
    with wv.ViewerPage(browser, live.url, WIDTH, HEIGHT) as page:
        state = page.wait(lambda p: (s := p.state()).recordings and s, LOAD_TIMEOUT_S, "a recording")
        assert [r.store_id for r in state.recordings] == [f"Recording:clarkeflow:{live.recording_id}"]
        page.wait(lambda p: [name for name, _ in p.tabs()] == TABS, 30, "the blueprint's tabs")
        assert ROBOT_VIEW in {v.name for v in page.state().views}


def test_a_live_lockstep_run_streams_into_an_open_page(live, browser):
    """The page is open before the run starts; while the lockstep run goes on, the time control the
    person looks at shows later and later sim times, and the viewer's tick timeline grows. The page
    draws in software on the CPU the run uses: a page that falls behind on a busy machine is an
    expected failure (:class:`tests.integration.harness.HostWindow`)."""
    host = HostWindow()
    with wv.ViewerPage(browser, live.url, WIDTH, HEIGHT) as page:
        page.wait(lambda p: p.state().recordings, LOAD_TIMEOUT_S, "the logger's recording")
        before = page.state().recordings[0].timelines.get("tick")
        assert before is None or before.end == 0, before  # nothing has run yet (heartbeats carry tick 0)
        s = live.services
        # three moves (~16 s of sim time), the clock bounded to 2000 ticks: an unbounded lockstep run
        # outpaces the logger's viewer stream (its memory grows by ~1 GB a minute and the page falls
        # behind), see the README
        s.start_system(lockstep=True, planner_args=("--moves", "3"), sim_args=("--max-ticks", "2000"))
        sim = next(proc for name, proc in s.procs if name == "sim")
        step_ns = 10**9  # successive reads at least 1 s of sim time apart
        reads: list[tuple[str, int]] = []
        for i in range(3):
            floor = reads[-1][1] + step_ns if reads else 1

            def later(p, floor=floor):
                shown, ns = p.time_control()
                return ns is not None and ns >= floor and (shown, ns)

            with host.on_time("the page following the live run"):
                reads.append(page.wait(later, READ_TIMEOUT_S, f"the time control at or past {floor} ns (reads {reads})"))
                assert sim.poll() is None, "the run must still be going"
        assert len({shown for shown, _ in reads}) == 3, reads
        tick = page.state().recordings[0].timelines["tick"]
        assert tick.end >= round(reads[-1][1] / (CONFIG.sim.dt * 1e9)), (tick, reads)
