"""Screenshot of a clarkeflow recording in Rerun's web viewer, taken with headless Chromium.

    .venv/bin/python tests/browser/screenshot.py out/demo.rrd --out docs/demo.png [--width 1600 --height 900]

Serves the recording with ``rerun --serve-web`` (web viewer over HTTP + a gRPC server that holds
the file) on free loopback ports, opens the viewer in headless Chromium (Debian's ``chromium``,
software rendering), waits until the viewer has loaded and drawn the data, and saves a PNG via
the DevTools protocol (stdlib only: a minimal WebSocket client). ``--thumb W`` also scales the
image down to W pixels wide (Pillow, when installed) for a small file to commit.
"""

from __future__ import annotations

import argparse
import base64
import functools
import http.server
import threading
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader", "--hide-scrollbars", "--mute-audio"]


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


class DevTools:
    """A minimal Chrome DevTools Protocol client over one WebSocket (RFC 6455, text frames)."""

    def __init__(self, ws_url: str, timeout: float = 30.0) -> None:
        u = urllib.parse.urlparse(ws_url)
        self.sock = socket.create_connection((u.hostname, u.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {u.path} HTTP/1.1\r\nHost: {u.hostname}:{u.port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools closed the connection during the handshake")
            head += chunk
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"DevTools refused the WebSocket: {head[:200]!r}")
        self._buf = head.split(b"\r\n\r\n", 1)[1]
        self._id = 0

    def _recv_exact(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools closed the connection")
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _send(self, text: str) -> None:
        data = text.encode()
        mask = os.urandom(4)
        n = len(data)
        if n < 126:
            header = struct.pack("!BB", 0x81, 0x80 | n)
        elif n < 1 << 16:
            header = struct.pack("!BBH", 0x81, 0x80 | 126, n)
        else:
            header = struct.pack("!BBQ", 0x81, 0x80 | 127, n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
        self.sock.sendall(header + mask + masked)

    def _recv(self) -> str:
        parts = []
        while True:
            b0, b1 = self._recv_exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack("!H", self._recv_exact(2))[0]
            elif n == 127:
                n = struct.unpack("!Q", self._recv_exact(8))[0]
            payload = self._recv_exact(n)
            opcode = b0 & 0x0F
            if opcode == 0x8:
                raise ConnectionError("DevTools closed the WebSocket")
            if opcode in (0x9, 0xA):  # ping/pong: ignore
                continue
            parts.append(payload)
            if b0 & 0x80:
                return b"".join(parts).decode()

    def call(self, method: str, **params) -> dict:
        self._id += 1
        self._send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            reply = json.loads(self._recv())
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True).get("result", {}).get("value")

    def close(self) -> None:
        self.sock.close()


class _CorsFiles(http.server.SimpleHTTPRequestHandler):
    """Static files with CORS (the web viewer on another port fetches the .rrd)."""

    def end_headers(self) -> None:
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args) -> None:
        pass


def serve_dir(directory: Path) -> tuple[http.server.ThreadingHTTPServer, str]:
    """Serve ``directory`` over HTTP on a free loopback port; (server, base URL)."""
    handler = functools.partial(_CorsFiles, directory=str(directory))
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv, f"http://127.0.0.1:{srv.server_address[1]}"


def _stop(p: subprocess.Popen) -> None:
    """Stop ``p`` and everything it started (``.venv/bin/rerun`` is a wrapper around the real
    binary, ``/usr/bin/chromium`` a shell script around the browser): both run in their own session."""
    if p.poll() is None:
        try:
            os.killpg(p.pid, signal.SIGTERM)
        except ProcessLookupError:
            pass
        try:
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    try:  # children that outlived the leader
        os.killpg(p.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def tab_blueprint(tab: str, path: Path, config_path: str | None = None, robot: str | None = None) -> Path:
    """Write an ``.rbl`` with the logger's blueprint showing ``tab`` (it replaces the recording's own)."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from common.wire.config import default_config_path, load_config
    from services.logger.service import APPLICATION_ID
    from services.logger.blueprint import blueprint

    config = load_config(config_path or default_config_path())
    blueprint(config, robot or config.robot.name, active_tab=tab).save(APPLICATION_ID, path)
    return path


def screenshot(rrd: str | Path, out: str | Path, width: int = 1600, height: int = 900, settle_s: float = 60.0,
               timeout_s: float = 120.0, chromium: str = CHROMIUM, tab: str | None = None, optimize: bool = False,
               log=lambda text: None) -> Path:
    """Serve ``rrd`` in the web viewer, open it in headless Chromium and save a PNG to ``out``.

    ``settle_s``: how long to let the viewer load and draw after it started (a software-rendered
    page ingests a 5 MB demo recording in about 40 s on two busy cores). ``tab``: show this tab of
    the logger's blueprint instead of the recording's default. ``optimize``: serve a compacted copy
    (``rerun rrd optimize``: fewer chunks, so the page loads it faster).
    """
    rrd, out = Path(rrd).resolve(), Path(out)
    if not rrd.exists():
        raise FileNotFoundError(rrd)
    web_port, grpc_port, cdp_port = free_port(), free_port(), free_port()
    tmp = Path(tempfile.mkdtemp(prefix="clarkeflow-shot-"))
    # The viewer fetches the whole file over HTTP (much faster than streaming it through the gRPC
    # proxy into a software-rendered page); `rerun --serve-web` only hosts the viewer itself.
    www = tmp / "www"
    www.mkdir()
    if optimize:
        with open(www / "recording.rrd", "wb") as f:
            subprocess.run([rerun_executable(), "rrd", "optimize", str(rrd)], stdout=f, stderr=subprocess.DEVNULL,
                           check=True, timeout=timeout_s)
    else:
        (www / "recording.rrd").symlink_to(rrd)
    files, base = serve_dir(www)
    urls = [f"{base}/recording.rrd"]
    if tab:
        tab_blueprint(tab, www / "tab.rbl")
        urls.append(f"{base}/tab.rbl")
    server = subprocess.Popen([rerun_executable(), "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port",
                               str(web_port), "--port", str(grpc_port)],
                              stdin=subprocess.DEVNULL, stdout=open(tmp / "rerun.log", "w"), stderr=subprocess.STDOUT,
                              start_new_session=True)
    browser = None
    try:
        wait_http(f"http://127.0.0.1:{web_port}/", 30.0)
        url = f"http://127.0.0.1:{web_port}/?" + "&".join(f"url={urllib.parse.quote(u, safe='')}" for u in urls)
        log(f"viewer: {url}")
        browser = subprocess.Popen([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={tmp / 'profile'}",
                                    f"--remote-debugging-port={cdp_port}", f"--window-size={width},{height}",
                                    "about:blank"],
                                   stdin=subprocess.DEVNULL, stdout=open(tmp / "chromium.log", "w"),
                                   stderr=subprocess.STDOUT, start_new_session=True)
        wait_http(f"http://127.0.0.1:{cdp_port}/json/version", 30.0)
        with urllib.request.urlopen(f"http://127.0.0.1:{cdp_port}/json/list", timeout=5.0) as r:
            pages = [t for t in json.load(r) if t.get("type") == "page"]
        dev = DevTools(pages[0]["webSocketDebuggerUrl"], timeout=timeout_s)
        try:
            dev.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                     mobile=False)
            dev.call("Page.enable")
            dev.call("Page.navigate", url=url)
            deadline = time.monotonic() + timeout_s
            # The page shows "Loading Application Bundle..." until the wasm viewer runs; then it draws
            # into a canvas. Wait for the canvas, then let it stream and render the recording.
            while not dev.evaluate("!!document.querySelector('canvas') && "
                                   "!document.body.innerText.includes('Loading')"):
                if time.monotonic() > deadline:
                    raise TimeoutError(f"the web viewer did not start within {timeout_s} s")
                time.sleep(0.5)
            log("viewer running; letting it load and draw the recording")
            time.sleep(settle_s)
            png = base64.b64decode(dev.call("Page.captureScreenshot", format="png")["data"])
        finally:
            dev.close()
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
        return out
    finally:
        if browser is not None:
            _stop(browser)
        _stop(server)
        files.shutdown()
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
    p.add_argument("--settle", type=float, default=60.0, help="seconds to let the viewer load and draw after it started")
    p.add_argument("--tab", help="show this tab of the logger's blueprint (Closed loop, Clarke, Plan, Services, Setup)")
    p.add_argument("--thumb", type=int, metavar="W", help="also scale the PNG down to W pixels wide (in place)")
    p.add_argument("--chromium", default=CHROMIUM)
    p.add_argument("--optimize", action="store_true",
                   help="serve a compacted copy (rerun rrd optimize): fewer chunks, loads faster")
    args = p.parse_args(argv)
    if not Path(args.chromium).exists():
        print(f"{args.chromium} not found: install Debian's chromium (apt-get install chromium)", file=sys.stderr)
        return 2
    out = screenshot(args.rrd, args.out, args.width, args.height, args.settle, chromium=args.chromium, tab=args.tab,
                     optimize=args.optimize,
                     log=lambda text: print(text, file=sys.stderr))
    if args.thumb:
        thumbnail(out, out, args.thumb)
    print(f"{out} ({out.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
