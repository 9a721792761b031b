"""A passive observer: records every message of a robot, decoded, for the demo's summary and tests.

It opens its own Zenoh session (client of a router), subscribes to ``clarke/<robot>/**`` and the
``@status``/``@errors`` spaces, and keeps each valid message by kind and segment. Payloads that do
not decode are kept too (``invalid``): what the services published must always decode.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import zenoh

from common import messages as msg
from common.bus import BusSettings, Keys, key_kind, message_type, zenoh_config


class Recorder:
    """Records decoded messages per (kind, segment); a context manager that closes its session."""

    def __init__(self, endpoint: str, robot: str = "demo", mode: str = "client") -> None:
        self.keys = Keys(robot)
        self.session = zenoh.open(zenoh_config(BusSettings(mode=mode, connect=(endpoint,), robot=robot)))
        self._lock = threading.Lock()
        self.data: dict[tuple[str, int | None], list[msg.Message]] = collections.defaultdict(list)
        self.invalid: list[tuple[str, str]] = []
        self.count = 0
        self.last_at = time.monotonic()
        self.status: dict[tuple[str, int | None], msg.Status] = {}
        self._subs = [self.session.declare_subscriber(k, self._on_sample)
                      for k in (f"{self.keys.root}/**", self.keys.status(), self.keys.errors())]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        kind, seg = key_kind(key)
        typ = message_type(kind)
        if typ is None or sample.kind != zenoh.SampleKind.PUT:
            return
        payload = sample.payload.to_bytes()
        try:
            m = msg.decode(typ, payload)
        except msg.MessageError as e:
            with self._lock:
                self.invalid.append((key, str(e)))
            return
        with self._lock:
            if kind == "@status":
                seg = m.segment
                self.status[(m.service, seg)] = m
            self.data[(kind, seg)].append(m)
            self.count += 1
            self.last_at = time.monotonic()

    def get(self, kind: str, segment: int | None = None) -> list[Any]:
        with self._lock:
            return list(self.data.get((kind, segment), []))

    def latest_status(self, service: str, segment: int | None = None) -> msg.Status | None:
        with self._lock:
            return self.status.get((service, segment))

    def wait_quiet(self, quiet_s: float = 0.5, timeout: float = 10.0) -> bool:
        """Wait until no message arrived for ``quiet_s`` (everything in flight is recorded)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if time.monotonic() - self.last_at >= quiet_s:
                return True
            time.sleep(0.05)
        return False

    def close(self) -> None:
        if not self.session.is_closed():
            for s in self._subs:
                s.undeclare()
            self.session.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
