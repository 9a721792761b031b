"""Rerun's web viewer in headless Chromium, driven by Playwright, and what the page shows a person.

Playwright (PyPI ``playwright``) drives Debian's ``/usr/bin/chromium`` (``executable_path``: it cannot
download a browser of its own here), software rendering, in a fresh profile per launch. The page is the
viewer that ``rerun --serve-web`` or ``clarkeflow logger --serve-web`` hosts; once its wasm app has
started, the page's ``window._handle`` (Rerun's ``WebHandle``) answers two kinds of question:

- **what the viewer shows** (``viewer_control``): the open recordings, each timeline's range, the time
  cursor, what is still loading, the active blueprint (containers, tabs, views). Requests and answers
  are protobuf messages of Rerun's ``rerun.viewer_control.v1alpha1`` (field numbers below, read off the
  descriptor that rerun-sdk 0.41 embeds); the few fields used here are coded by hand (:func:`pb_field`,
  :func:`pb_decode`) instead of pulling in protobuf and generated code for ten numbers.
- **what is on the screen** (``inspect``): egui's accessibility tree of the current frame, every
  widget with its role, label, value and bounds (msgpack bodies of egui's inspection protocol), e.g.
  the time control's text or where the 3D view is on the page.

Both are experimental interfaces of the viewer (rerun-sdk is pinned to 0.41.*): when an upgrade changes
them, these functions fail loudly, never skip.
"""

from __future__ import annotations

import colorsys
import contextlib
import functools
import http.server
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

CHROMIUM = "/usr/bin/chromium"
# What Debian's Chromium needs on this machine (root, no GPU, closed network); Playwright adds
# --headless and a fresh --user-data-dir of its own.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--enable-unsafe-swiftshader", "--hide-scrollbars", "--mute-audio"]


REQUIRE_ENV = "CLARKEFLOW_REQUIRE_BROWSER"
"""Set (to 1) by ``.ci/run``: a missing browser then fails the browser checks instead of skipping them."""


def chromium_missing() -> str | None:
    """Why the browser checks cannot run here, or None when they can."""
    if not Path(CHROMIUM).exists():
        return (f"{CHROMIUM} not installed (Debian package chromium; .ci/run installs it): "
                f"the browser checks need a headless Chromium")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[test]')"
    return None


def skip_reason() -> str | None:
    """The reason to skip the browser checks, or None to run them: they run whenever the browser is
    there, and always when ``$CLARKEFLOW_REQUIRE_BROWSER`` is set (then a missing one is a failure)."""
    return None if os.environ.get(REQUIRE_ENV) else chromium_missing()


# ------------------------------------------------------------------------------------ processes

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_http(url: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=1.0) as r:
                r.read()
                return
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"nothing answers at {url} after {timeout} s") from None
            time.sleep(0.1)


def rerun_executable() -> str:
    here = Path(sys.executable).parent / "rerun"
    return str(here) if here.exists() else (shutil.which("rerun") or "rerun")


def stop(p: subprocess.Popen) -> None:
    """Stop ``p`` and everything it started (``.venv/bin/rerun`` is a wrapper around the real
    binary): started with ``start_new_session=True``, so its process group is its own."""
    if p.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    with contextlib.suppress(ProcessLookupError, PermissionError):  # children that outlived the leader
        os.killpg(p.pid, signal.SIGKILL)


class _CorsFiles(http.server.SimpleHTTPRequestHandler):
    """Static files with CORS (the web viewer on another port fetches the .rrd)."""

    def end_headers(self) -> None:
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args) -> None:
        pass


@contextlib.contextmanager
def serve_dir(directory: Path):
    """Serve ``directory`` over HTTP on a free loopback port; yields the base URL."""
    handler = functools.partial(_CorsFiles, directory=str(directory))
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}"
    finally:
        srv.shutdown()
        srv.server_close()
        thread.join()


@contextlib.contextmanager
def rerun_web_viewer(log_path: Path):
    """``rerun --serve-web`` on free loopback ports (hosts the viewer itself); yields its base URL.

    The viewer then fetches a recording over plain HTTP (``?url=http://.../x.rrd``), much faster than
    streaming it through the gRPC proxy into a software-rendered page."""
    web_port, grpc_port = free_port(), free_port()
    with open(log_path, "w") as log:
        server = subprocess.Popen([rerun_executable(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
                                   str(web_port), "--port", str(grpc_port)],
                                  stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                  start_new_session=True)
    try:
        wait_http(f"http://127.0.0.1:{web_port}/", 30.0)
        yield f"http://127.0.0.1:{web_port}"
    finally:
        stop(server)


@contextlib.contextmanager
def chromium(executable: str = CHROMIUM):
    """A headless Chromium (Debian's) under Playwright; closed with everything it opened."""
    missing = chromium_missing() if executable == CHROMIUM else None
    if missing:
        raise RuntimeError(missing)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS, headless=True)
        try:
            yield browser
        finally:
            browser.close()


# ----------------------------------------------------------------------------- protobuf, by hand

def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        b, n = n & 0x7F, n >> 7
        out.append(b | (0x80 if n else 0))
        if not n:
            return bytes(out)


def pb_field(number: int, payload: bytes = b"") -> bytes:
    """One length-delimited protobuf field (a sub-message, string or bytes)."""
    return _varint(number << 3 | 2) + _varint(len(payload)) + payload


def pb_decode(buf: bytes) -> dict[int, list]:
    """A protobuf message as ``{field number: [values]}``: varints as int, length-delimited as bytes."""
    out: dict[int, list] = {}
    i = 0

    def varint() -> int:
        nonlocal i
        n = shift = 0
        while True:
            b = buf[i]
            i += 1
            n |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return n

    while i < len(buf):
        key = varint()
        number, wire = key >> 3, key & 7
        if wire == 0:
            value = varint()
        elif wire == 2:
            n = varint()
            value, i = bytes(buf[i:i + n]), i + n
        elif wire in (1, 5):
            n = 8 if wire == 1 else 4
            value, i = bytes(buf[i:i + n]), i + n
        else:
            raise ValueError(f"protobuf wire type {wire} at byte {i}")
        out.setdefault(number, []).append(value)
    return out


def _one(msg: dict[int, list], number: int, default=None):
    return msg[number][0] if number in msg else default


def _int64(v: int | None) -> int | None:
    return None if v is None else (v - (1 << 64) if v >= 1 << 63 else v)


def _text(msg: dict[int, list], number: int) -> str:
    return _one(msg, number, b"").decode()


# rerun.viewer_control.v1alpha1 (rerun-sdk 0.41): ViewerControlRequest/Response oneof `kind`
GET_STATE, GET_BLUEPRINT = 3, 12
TIME_TYPES = {0: "unspecified", 1: "sequence", 2: "duration", 3: "timestamp"}


@dataclass
class Timeline:
    name: str
    time_type: str
    start: int | None
    end: int | None


@dataclass
class Recording:
    store_id: str
    timelines: dict[str, Timeline]
    cursor_timeline: str | None
    cursor: int | None


@dataclass
class View:
    view_id: str
    view_class: str
    name: str


@dataclass
class ViewerState:
    recordings: list[Recording]
    views: list[View]
    loading: list[str]
    active_recording: str | None

    def __str__(self) -> str:
        recs = "; ".join(f"{r.store_id} " + ", ".join(f"{t.name} {t.start}..{t.end}" for t in r.timelines.values())
                         + f" (cursor {r.cursor_timeline} {r.cursor})" for r in self.recordings)
        return f"recordings [{recs}], {len(self.views)} views, loading {self.loading}"


def _timeline(msg: dict) -> Timeline:
    name = _text(pb_decode(_one(msg, 1, b"")), 1)
    rng = pb_decode(msg[3][0]) if 3 in msg else None
    start = end = None
    if rng is not None:
        start, end = _int64(_one(rng, 1, 0)), _int64(_one(rng, 2, 0))
    return Timeline(name, TIME_TYPES.get(_one(msg, 2, 0), "?"), start, end)


def parse_state(buf: bytes) -> ViewerState:
    """A ``GetStateResponse``."""
    st = pb_decode(buf)
    recordings = []
    for raw in st.get(3, []):
        r = pb_decode(raw)
        tls = [_timeline(pb_decode(t)) for t in r.get(2, [])]
        cur = pb_decode(r[3][0]) if 3 in r else {}
        cursor_tl = _text(pb_decode(cur[1][0]), 1) if 1 in cur else None
        cursor = _int64(_one(pb_decode(cur[3][0]), 1, 0)) if 3 in cur else None
        recordings.append(Recording(_text(r, 1), {t.name: t for t in tls}, cursor_tl, cursor))
    views = [View(_text(v, 1), _text(v, 2), _text(v, 3)) for v in map(pb_decode, st.get(5, []))]
    loading = [_text(s, 2) or _text(s, 1) for s in map(pb_decode, st.get(7, []))]
    active = _text(st, 2) if 2 in st else None
    return ViewerState(recordings, views, loading, active)


# -------------------------------------------------------------------------- accessibility tree

@dataclass
class Node:
    """One widget of the frame on screen (AccessKit node)."""

    role: str
    label: str = ""
    value: str = ""
    description: str = ""
    toggled: str | None = None
    bounds: tuple[float, float, float, float] | None = None  # x0, y0, x1, y1 in CSS pixels
    children: list[int] = field(default_factory=list)

    def center(self) -> tuple[float, float]:
        x0, y0, x1, y1 = self.bounds
        return (x0 + x1) / 2, (y0 + y1) / 2


def parse_tree(body: dict) -> dict[int, Node]:
    """egui inspection's ``Tree`` answer (an AccessKit ``TreeUpdate``) as ``{node id: Node}``."""
    update = body["Tree"]
    nodes = {}
    for nid, raw in update[2][0]:
        role, props = raw[0], raw[-1]
        nodes[nid] = Node(role, str(props.get("label", "")), str(props.get("value", "")),
                          str(props.get("description", "")), props.get("toggled"),
                          tuple(props["bounds"]) if "bounds" in props else None, list(props.get("children", [])))
    return nodes


# ------------------------------------------------------------------------------------ the page

class ViewerPage:
    """One page with Rerun's web viewer, and what it shows."""

    def __init__(self, browser, url: str, width: int = 1024, height: int = 640, timeout_s: float = 60.0) -> None:
        self.context = browser.new_context(viewport={"width": width, "height": height})
        self.page = self.context.new_page()
        self.console: list[str] = []
        self.page.on("console", lambda m: self.console.append(f"{m.type}: {m.text}"))
        self.page.on("pageerror", lambda e: self.console.append(f"pageerror: {e}"))
        self.url = url
        self.page.goto(url)
        # index.html sets window._handle once the wasm app has started drawing into its canvas
        self.page.wait_for_function("() => !!window._handle", timeout=timeout_s * 1000)

    def close(self) -> None:
        self.context.close()

    def __enter__(self) -> ViewerPage:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # what the viewer shows ----------------------------------------------------------------------
    def control(self, kind: int, request: bytes = b"") -> bytes:
        """One ``viewer_control`` operation; returns the body of the response's ``kind``."""
        raw = self.page.evaluate(
            "async (req) => Array.from(await window._handle.viewer_control(new Uint8Array(req)))",
            list(pb_field(kind, request)))
        resp = pb_decode(bytes(raw))
        if kind not in resp:
            raise RuntimeError(f"viewer_control answered {sorted(resp)} to request {kind}")
        return resp[kind][0]

    def state(self) -> ViewerState:
        return parse_state(self.control(GET_STATE))

    def blueprint(self) -> dict:
        """The active blueprint of the active recording, as the viewer holds it (its JSON form)."""
        body = pb_decode(self.control(GET_BLUEPRINT, pb_field(2)))  # target: recording (the active one)
        return json.loads(_text(body, 2))

    def _items(self) -> dict[str, dict]:
        """The blueprint's items by path without the leading "/" (the viewer writes references to
        other items both ways: ``container/<id>`` as logged, ``/container/<id>`` once it rewrote them)."""
        return {k.lstrip("/"): v for k, v in self.blueprint().items()}

    def tabs(self) -> list[tuple[str, bool]]:
        """Every tab container of the blueprint: ``[(tab name, is active)]``, in order."""
        items = self._items()
        out = []
        for item in items.values():
            c = item.get("ContainerBlueprint", {})
            if c.get("container_kind") == "Tabs":
                active = c.get("active_tab", "").lstrip("/")
                for child in (x.lstrip("/") for x in c.get("contents", [])):
                    name = items.get(child, {}).get("ContainerBlueprint", {}).get("display_name", "")
                    out.append((name, child == active))
        return out

    def tab_contents(self, name: str) -> list[str]:
        """The names of the views inside the blueprint's tab ``name`` (any depth)."""
        items = self._items()
        tab = next(k for k, v in items.items() if v.get("ContainerBlueprint", {}).get("display_name") == name)
        names, todo = [], [tab]
        while todo:
            item = items.get(todo.pop().lstrip("/"), {})
            if "ViewBlueprint" in item:
                names.append(item["ViewBlueprint"].get("display_name", ""))
            todo.extend(item.get("ContainerBlueprint", {}).get("contents", []))
        return names

    # what is on the screen ----------------------------------------------------------------------
    def inspect(self, request) -> dict:
        raw = self.page.evaluate(
            "async (req) => Array.from(await window._handle.inspect(new Uint8Array(req)))",
            list(msgpack.packb(request)))
        return msgpack.unpackb(bytes(raw), raw=False, strict_map_key=False)

    def tree(self) -> dict[int, Node]:
        return parse_tree(self.inspect("GetTree"))

    def widgets(self, role: str | None = None, label: str | None = None) -> list[Node]:
        return [n for n in self.tree().values() if (role is None or n.role == role)
                and (label is None or n.label == label)]

    def time_control(self) -> tuple[str, int | None]:
        """The time panel's current time as the page shows it (e.g. ``"+5.470s"``) and, from the
        widget's description ("Timestamp: 5 470 000 000"), in the timeline's unit (ns for sim_time);
        ``("", None)`` while the frame on screen has no time control (seen once in CI, in the
        middle of a live run on a loaded host); a wait on it then goes on until its timeout."""
        boxes = self.widgets("textInput", "Current time")
        if not boxes:
            return "", None
        (box,) = boxes
        digits = re.sub(r"\D", "", box.description)
        return box.value, int(digits) if digits else None

    def screenshot(self, path: Path | None = None, bounds=None) -> bytes:
        """A PNG of the page, or of ``bounds`` (x0, y0, x1, y1) of it."""
        clip = None
        if bounds is not None:
            x0, y0, x1, y1 = bounds
            clip = {"x": x0, "y": y0, "width": x1 - x0, "height": y1 - y0}
        return self.page.screenshot(path=None if path is None else str(path), clip=clip)

    def wait(self, predicate, timeout_s: float, what: str, poll_s: float = 0.5):
        """Poll ``predicate(self)`` until truthy (returns it); TimeoutError naming ``what`` and the
        viewer's last state otherwise."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = predicate(self)
            if value:
                return value
            if time.monotonic() > deadline:
                errors = [c[:300] for c in self.console if c.startswith(("error", "pageerror"))]
                raise TimeoutError(f"web viewer at {self.url}: no {what} after {timeout_s} s; viewer: {self.state()}; "
                                   f"page errors (last 3): {errors[-3:]}")
            self.page.wait_for_timeout(poll_s * 1000)


def loaded(page: ViewerPage, timeline: str = "tick") -> ViewerState | None:
    """The viewer's state once its active recording has data on ``timeline`` and nothing is
    still loading (the whole file is in), else None; for :meth:`ViewerPage.wait`."""
    st = page.state()
    rec = next((r for r in st.recordings if r.store_id == st.active_recording), None)
    if rec is None or timeline not in rec.timelines or st.loading:
        return None
    return st


def hue_pixels(png: bytes, colours) -> list[int]:
    """How many clearly coloured pixels of ``png`` have the hue of each of ``colours`` (RGB):
    a grey background, grid and text count for none."""
    import io

    import numpy as np
    from PIL import Image

    hsv = np.asarray(Image.open(io.BytesIO(png)).convert("RGB").convert("HSV")).astype(float)
    hue, sat, val = hsv[..., 0] * 360 / 255, hsv[..., 1] / 255, hsv[..., 2] / 255
    colourful = (sat > 0.25) & (val > 0.3)
    out = []
    for c in colours:
        h = colorsys.rgb_to_hsv(*(x / 255 for x in c[:3]))[0] * 360
        near = np.abs((hue - h + 180) % 360 - 180) < 12
        out.append(int((colourful & near).sum()))
    return out


def sim_seconds(shown: str) -> float:
    """The time control's text for a duration timeline (``"+5.470s"``) in seconds."""
    m = re.fullmatch(r"\+?(-?\d+(?:\.\d+)?)s", re.sub(r"\s", "", shown))  # digit groups: thin spaces
    if m is None:
        raise ValueError(f"not a time in seconds: {shown!r}")
    return float(m.group(1))
