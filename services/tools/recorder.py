"""Every message of a robot, decoded, for the demo's summary and tests: a passive observer, or the logger's message log.

:class:`MessageStore` keeps each valid message by kind and segment. Payloads that do not decode are
kept too (``invalid``): what the services published must always decode. It is filled either live,
by a :class:`Recorder` (its own Zenoh session, client of a router or a peer, subscribed to
``clarke/<robot>/**`` and the ``@status``/``@errors`` spaces), or after a run from the message log
the logger wrote (``clarkeflow logger --messages PATH``, :mod:`services.logger.message_log`;
:meth:`MessageStore.from_log`): the same samples, the same arrival times, the same rules, without
a second subscriber to every stream.

Traffic injected on a key can neither fail nor pass a check of the demo's summary: a sample from a
second live publisher of a one-publisher key (:mod:`common.runtime.owners`, the rule every service
applies to its inputs) is *foreign*: counted per key kind in :attr:`MessageStore.foreign`, not
recorded. Every clarkeflow publisher stamps Zenoh source info; a payload without it that does not
decode (on a shared key such as a goal, or from an external client) is listed in
:attr:`MessageStore.invalid_foreign`, not in :attr:`MessageStore.invalid`.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from common.wire import messages as msg
from common.runtime.owners import ANONYMOUS, KeyOwners, Source, source_of
from common.runtime.session import OBSERVER_TRANSPORT, zenoh_config
from common.wire.config import BusSettings
from common.wire.keys import Keys, is_shared, key_kind, message_type
from services.logger.message_log import read_message_log


CHANNEL_DEPTH = 1 << 19
"""Samples a subscription holds before Zenoh's receive thread waits for the drainer (and the
publishers, which drop rather than block, drop what waits for it). A lockstep demo of three moves
sends the recorder about 6 x 10^4 samples and saturates both cores, so the drainer at nice 10 may
barely run until the end; with a flood of 10^5 foreign messages on top (tests/integration/
test_fuzz_scale.py) that is more than 2^17. A queued sample costs about 700 bytes (measured with
120-byte payloads), so this bound is about 370 MB, taken only while the drainer is starved."""
DRAIN_S = 0.02
"""The drainer takes what arrived every this often, s (in batches: one wake-up per batch)."""
DRAINER_NICE = 10
"""The drainer thread's nice value: the recorder watches the chain, it must not compete with it."""


def _per_tick(m: msg.Message) -> list[msg.Message]:
    """A message as the store files it: a Setpoint with a preview as one Setpoint per tick."""
    return m.ticks() if isinstance(m, msg.Setpoint) else [m]


class MessageStore:
    """Messages per (kind, segment), filed by :meth:`add` and decoded on first access.

    Only the raw payload is stored at :meth:`add` (Status is decoded at once, for
    :meth:`latest_status`); everything else is classified and decoded when it is read. A Setpoint
    with a ``preview`` is read as one Setpoint per tick (:meth:`common.wire.messages.Setpoint.ticks`).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._arrived: list[tuple[str, bytes, bool]] = []  # (key, payload, anonymous), not yet sorted
        self._raw: dict[tuple[str, int | None], list[tuple[str, bytes, bool]]] = collections.defaultdict(list)
        self._decoded: dict[tuple[str, int | None], list[msg.Message]] = collections.defaultdict(list)
        self._decoded_services: dict[tuple[str, int | None], list[msg.Message]] = collections.defaultdict(list)
        self._done: dict[tuple[str, int | None], int] = collections.defaultdict(int)
        self._invalid: list[tuple[str, str]] = []
        self._invalid_foreign: list[tuple[str, str]] = []
        self.count = 0
        self.foreign: collections.Counter[str] = collections.Counter()
        """Foreign samples (not published by the services) per key kind, not recorded."""
        self._owners = KeyOwners()
        self.last_at = time.monotonic()
        self.status: dict[tuple[str, int | None], msg.Status] = {}

    @classmethod
    def from_log(cls, path: str | Path) -> "MessageStore":
        """The store of every sample in the logger's message log at ``path``, filed as a live
        :class:`Recorder` would have filed them (same arrival times for the owner rule)."""
        store = cls()
        for now, seen_until, key, source, payload in read_message_log(path):
            store.add(key, payload, source, now, seen_until)
        return store

    def add(self, key: str, payload: bytes, source: Source, now: float, seen_until: float) -> None:
        """File one PUT sample of ``source`` that arrived at ``now`` (monotonic s); ``seen_until``:
        every sample that arrived before it had been taken (:meth:`KeyOwners.admit`)."""
        if not is_shared(key) and not self._owners.admit(key, source, now, seen_until)[0]:
            with self._lock:
                self.foreign[key_kind(key)[0]] += 1
            return
        status = None
        if "/@status/" in key:
            try:
                status = msg.decode(msg.Status, payload)
            except msg.MessageError:
                pass
        with self._lock:
            if status is not None:
                self.status[(status.service, status.segment)] = status
            self._arrived.append((key, payload, source == ANONYMOUS))
            self.count += 1
            self.last_at = now

    def _sort_arrived(self) -> None:
        """File what arrived under its (kind, segment) (caller holds the lock)."""
        for item in self._arrived:
            kind, seg = key_kind(item[0])
            if message_type(kind) is not None:
                self._raw[(kind, seg)].append(item)
        self._arrived.clear()

    def _decode_pending(self, where: tuple[str, int | None]) -> None:
        """Decode what arrived for ``where`` since the last access (caller holds the lock)."""
        self._sort_arrived()
        raw, start = self._raw.get(where, ()), self._done[where]
        if start == len(raw):
            return
        typ = message_type(where[0])
        out, services = self._decoded[where], self._decoded_services[where]
        for key, payload, anonymous in raw[start:]:
            try:
                ms = _per_tick(msg.decode(typ, payload))
                out.extend(ms)
                if not anonymous:
                    services.extend(ms)
            except msg.MessageError as e:
                (self._invalid_foreign if anonymous else self._invalid).append((key, str(e)))
        self._done[where] = len(raw)

    def get(self, kind: str, segment: int | None = None, services_only: bool = False) -> list[Any]:
        """Every valid message recorded on ``kind`` (see :func:`common.wire.keys.key_kind`) of
        ``segment``; with ``services_only`` only those with source info (a clarkeflow publisher's)."""
        self._read_sync()
        with self._lock:
            self._decode_pending((kind, segment))
            return list((self._decoded_services if services_only else self._decoded).get((kind, segment), []))

    def latest(self, kind: str, segment: int | None = None) -> Any | None:
        """The newest valid message on ``kind`` of ``segment`` (decodes only what it must), or None."""
        self._read_sync()
        with self._lock:
            self._sort_arrived()
            for key, payload, _ in reversed(self._raw.get((kind, segment), [])):
                try:
                    return _per_tick(msg.decode(message_type(kind), payload))[-1]
                except msg.MessageError:
                    continue
        return None

    @property
    def invalid(self) -> list[tuple[str, str]]:
        """(key, reason) of every payload a clarkeflow publisher (source info stamped) published
        that does not decode."""
        self._decode_all()
        with self._lock:
            return list(self._invalid)

    @property
    def invalid_foreign(self) -> list[tuple[str, str]]:
        """(key, reason) of every payload without source info (not from a service) that does not decode."""
        self._decode_all()
        with self._lock:
            return list(self._invalid_foreign)

    def _decode_all(self) -> None:
        self._read_sync()
        with self._lock:
            self._sort_arrived()
            for where in list(self._raw):
                self._decode_pending(where)

    @property
    def data(self) -> dict[tuple[str, int | None], list[msg.Message]]:
        """Every valid message, by (kind, segment)."""
        self._read_sync()
        with self._lock:
            self._sort_arrived()
            for where in list(self._raw):
                self._decode_pending(where)
            return {k: list(v) for k, v in self._decoded.items()}

    def latest_status(self, service: str, segment: int | None = None) -> msg.Status | None:
        self._read_sync()
        with self._lock:
            return self.status.get((service, segment))

    def _read_sync(self) -> None:
        """Before a read: take what has arrived (a live store; this one is complete as it is)."""


class Recorder(MessageStore):
    """A :class:`MessageStore` filled live from its own Zenoh session; a context manager that closes it.

    A drainer thread (at nice :data:`DRAINER_NICE`) takes samples from FIFO channels every
    :data:`DRAIN_S` and files them (:meth:`MessageStore.add`). This keeps the recorder's share of
    the CPU small, and the FIFO channels hold every sample meanwhile, so a busy lockstep run (about
    10^4 messages/s) is recorded whole. ``streams=False`` subscribes to the ``@status`` and
    ``@errors`` spaces and the plan only (a few samples per 0.1 s: what ``clarkeflow demo`` follows
    while the logger keeps the streams). With ``secure_dir`` it connects over mutual TLS as
    ``identity`` (default ``observer``: read only).
    """

    def __init__(self, endpoint: str, robot: str = "demo", mode: str = "client", secure_dir: str | None = None,
                 identity: str = "observer", streams: bool = True) -> None:
        super().__init__()
        self.keys = Keys(robot)
        self.session = zenoh.open(zenoh_config(BusSettings(mode=mode, connect=(endpoint,), robot=robot,
                                                           secure_dir=secure_dir, identity=identity),
                                               OBSERVER_TRANSPORT))
        self._seen_until = time.monotonic()  # the owner rule's seen_until: the start of the last whole drain
        # FIFO channels drained by one thread (as the logger does): Zenoh's receive path only
        # enqueues, so a busy Python side does not make the transport drop samples.
        data = f"{self.keys.root}/**" if streams else self.keys.plan
        self._subs = [self.session.declare_subscriber(k, zenoh.handlers.FifoChannel(CHANNEL_DEPTH))
                      for k in (data, self.keys.status(), self.keys.errors())]
        self._stop = threading.Event()
        self._drain_lock = threading.Lock()
        self._drainer = threading.Thread(target=self._drain, name="recorder", daemon=True)
        self._drainer.start()

    def _drain(self) -> None:
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), DRAINER_NICE)
        except (AttributeError, OSError):
            pass  # not Linux: the thread keeps the process's priority
        while not self._stop.is_set():
            try:
                self.sync()
            except zenoh.ZError:
                return  # session closed
            self._stop.wait(DRAIN_S)

    def sync(self) -> None:
        """Take everything the channels hold now (the drainer does it every DRAIN_S; every read
        does it first, so what a caller reads is complete up to the moment it asks)."""
        with self._drain_lock:  # one taker at a time keeps the arrival order
            start = time.monotonic()
            for sub in self._subs:
                while (sample := sub.try_recv()) is not None:
                    if sample.kind == zenoh.SampleKind.PUT:
                        self.add(str(sample.key_expr), sample.payload.to_bytes(), source_of(sample),
                                 time.monotonic(), self._seen_until)
            self._seen_until = start  # what had arrived when this pass started is taken

    def _read_sync(self) -> None:
        try:
            self.sync()
        except zenoh.ZError:
            pass  # closed: what was taken is all there is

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
            self._stop.set()
            self._drainer.join(timeout=2.0)
            for s in self._subs:
                s.undeclare()
            self.session.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
