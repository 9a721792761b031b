"""A TCP delay line: forwards connections to one address, delaying every byte by a fixed time each way.

``deploy/two-hosts-netns.sh`` puts ``tc netem delay`` on the veth pair between the two network
namespaces; a kernel built without ``sch_netem`` (some VMs) rejects that qdisc, and the recipe then
runs this instead, inside the robot namespace, in front of the robot router's link to the control
router::

    python3 deploy/delay_link.py --listen 127.0.0.1:7448 --to 10.77.0.2:7447 --delay-ms 1

Each accepted connection gets its own upstream connection; every chunk read from one side is
written to the other ``--delay-ms`` after it was read (order kept), which is what ``netem delay``
does to the packets of a TCP stream, minus the packet granularity. The link still goes through
the veth pair, so cutting the pair (``two-hosts-netns.sh cut``) cuts this path too. Standard
library only; runs until SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import collections
import signal
import socket
import sys
import threading
import time

CHUNK = 65536


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host, int(port)


class Direction:
    """One direction of a connection: read chunks from ``src``, write each to ``dst`` ``delay_s`` after it was read."""

    def __init__(self, src: socket.socket, dst: socket.socket, delay_s: float) -> None:
        self.src, self.dst, self.delay_s = src, dst, delay_s
        self.queue: collections.deque[tuple[float, bytes]] = collections.deque()
        self.cv = threading.Condition()
        self.eof = False

    def read(self) -> None:
        try:
            while data := self.src.recv(CHUNK):
                with self.cv:
                    self.queue.append((time.monotonic() + self.delay_s, data))
                    self.cv.notify()
        except OSError:
            pass
        with self.cv:
            self.eof = True
            self.cv.notify()

    def write(self) -> None:
        try:
            while True:
                with self.cv:
                    while not self.queue and not self.eof:
                        self.cv.wait()
                    if not self.queue:
                        break
                    due, data = self.queue.popleft()
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                self.dst.sendall(data)
            self.dst.shutdown(socket.SHUT_WR)
        except OSError:
            pass


def forward(client: socket.socket, target: tuple[str, int], delay_s: float) -> None:
    """Serve one accepted connection until both directions have ended."""
    try:
        upstream = socket.create_connection(target, timeout=10.0)
    except OSError as e:
        print(f"[delay-link] cannot reach {target[0]}:{target[1]}: {e}", file=sys.stderr, flush=True)
        client.close()
        return
    upstream.settimeout(None)
    for s in (client, upstream):
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    threads = []
    for src, dst in ((client, upstream), (upstream, client)):
        d = Direction(src, dst, delay_s)
        threads += [threading.Thread(target=d.read, daemon=True), threading.Thread(target=d.write, daemon=True)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    client.close()
    upstream.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--listen", required=True, metavar="HOST:PORT", help="address to accept connections on")
    p.add_argument("--to", required=True, metavar="HOST:PORT", help="address every connection is forwarded to")
    p.add_argument("--delay-ms", type=float, default=1.0, help="delay of each direction, ms (default 1)")
    args = p.parse_args(argv)
    if not args.delay_ms >= 0:
        p.error(f"--delay-ms must be >= 0, got {args.delay_ms}")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    server = socket.create_server(_address(args.listen), reuse_port=False)
    server.settimeout(0.2)
    target = _address(args.to)
    print(f"[delay-link] {args.listen} -> {args.to}, {args.delay_ms:g} ms each way", file=sys.stderr, flush=True)
    while not stop.is_set():
        try:
            client, _ = server.accept()
        except socket.timeout:
            continue
        client.settimeout(None)
        threading.Thread(target=forward, args=(client, target, args.delay_ms / 1e3), daemon=True).start()
    server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
