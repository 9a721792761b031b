"""The service runtime: one Zenoh session per service, its liveliness, Status, Errors and inbox.

A service is a :class:`Node`: one Zenoh session, a liveliness token on ``@alive``, a Status
heartbeat on ``@status``, Error reports on ``@errors``, and an :class:`Inbox` that collects raw
samples from every subscription for the service's single-threaded main loop. Zenoh callbacks only
append to the inbox (bounded per input, oldest dropped and counted), so a flood on one key can
neither block Zenoh's threads nor grow memory without bound. ``Node`` is a context manager; its
session is always closed, also on SIGINT/SIGTERM (zenoh-python hangs at exit otherwise).
"""

from __future__ import annotations

import collections
import itertools
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import msgpack
import zenoh

from common.runtime.health import HealthEvent, PeerHealth
from common.runtime.publisher import Publisher
from common.runtime.session import zenoh_config
from common.wire import messages as msg
from common.wire.config import BusSettings
from common.wire.keys import Keys, service_id

STATUS_HZ = 10.0
ERRORS_PER_S = 20.0
INBOX_DEPTH = 64
LATCH_QUERY_TIMEOUT_S = 2.0
STOPPED_GRACE_S = 0.05
"""Pause between the final Status and the token's removal, so watchers see a clean stop, s."""
LATCH_RETRY_S = 0.3
"""A latched query without replies is asked once more after this, s (late route discovery)."""


@dataclass(frozen=True, slots=True)
class Event:
    """One received sample: the subscription ``tag``, its key, raw payload and arrival order.

    ``at`` is the arrival time (``time.perf_counter()``, s), for latency figures.
    """

    order: int
    tag: str
    key: str
    payload: bytes
    at: float = 0.0


class Inbox:
    """Bounded, per-input queues filled by Zenoh callbacks, drained by the main loop.

    Each tag keeps at most ``depth`` events (oldest dropped first, counted in ``dropped``).
    """

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._queues: dict[str, collections.deque[Event]] = {}
        self._order = itertools.count()
        self.dropped = 0

    def add_input(self, tag: str, depth: int = INBOX_DEPTH) -> None:
        with self._cv:
            self._queues.setdefault(tag, collections.deque(maxlen=depth))

    def put(self, tag: str, key: str, payload: bytes) -> None:
        with self._cv:
            q = self._queues[tag]
            if len(q) == q.maxlen:
                self.dropped += 1
            q.append(Event(next(self._order), tag, key, payload, time.perf_counter()))
            self._cv.notify()

    def wake(self) -> None:
        """Wake a waiting :meth:`drain` (e.g. on shutdown)."""
        with self._cv:
            self._cv.notify_all()

    def drain(self, timeout: float | None) -> list[Event]:
        """Every queued event in arrival order; waits up to ``timeout`` s for the first one."""
        with self._cv:
            if not any(self._queues.values()):
                self._cv.wait(timeout)
            events = [e for q in self._queues.values() for e in q]
            for q in self._queues.values():
                q.clear()
        events.sort(key=lambda e: e.order)
        return events


# --------------------------------------------------------------------------- node

class RateMeter:
    """Loop rate over a sliding window of wall time (Hz)."""

    def __init__(self, window_s: float = 1.0) -> None:
        self._stamps: collections.deque[float] = collections.deque()
        self._window = window_s

    def mark(self) -> None:
        now = time.monotonic()
        self._stamps.append(now)
        while self._stamps and now - self._stamps[0] > self._window:
            self._stamps.popleft()

    @property
    def hz(self) -> float:
        if len(self._stamps) < 2:
            return 0.0
        span = time.monotonic() - self._stamps[0]
        return (len(self._stamps) - 1) / span if span > 0 else 0.0


class Node:
    """Runtime of one service instance (see the module docstring).

    Parameters
    ----------
    service : the service name (``sim``, ``controller``, ...).
    settings : where to connect; ``settings.robot`` names the key tree.
    segment : the segment index for per-segment services, else None.
    watch_peers : the peers to watch with a :class:`common.runtime.health.PeerHealth` (instance names or
        patterns such as ``"controller/*"``; services pass the peers they depend on), ``True`` for
        every service, ``False`` for none. Dead and frozen peers appear in this node's Status
        ``detail["peers"]`` (published at once on every change).
    """

    def __init__(self, service: str, settings: BusSettings, segment: int | None = None,
                 status_hz: float = STATUS_HZ, handle_signals: bool = True,
                 watch_peers: bool | Sequence[str] = True) -> None:
        self.service = service
        self.segment = segment
        self.name = service_id(service, segment)
        self.keys = Keys(settings.robot)
        self.inbox = Inbox()
        self.stop_event = threading.Event()
        self.rate = RateMeter()
        self.sim_time = 0.0
        self.missed = 0
        self.detail: dict[str, Any] = {}
        self._state = "starting"
        self._last_error = ""
        self._errors_seq = 0
        self._status_seq = 0
        self._error_budget = ERRORS_PER_S
        self._error_budget_at = time.monotonic()
        self.errors_suppressed = 0
        self._lock = threading.Lock()
        self._subs: list[Any] = []
        self._pubs: list[Publisher] = []
        self._threads: list[threading.Thread] = []
        self._fetches: list[threading.Event] = []
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._on_signal)
        self.session = zenoh.open(zenoh_config(settings))
        self._status_pub = Publisher(self, self.keys.status(service, segment), msg.Status,
                                     realtime=False, latched=False)
        self._error_pub = Publisher(self, self.keys.errors(service, segment), msg.Error,
                                    realtime=False, latched=False)
        self._token = self.session.liveliness().declare_token(self.keys.alive(service, segment))
        self._heartbeat_period = 1.0 / status_hz
        self.rejected = 0
        self._status_now = threading.Event()
        self.health: PeerHealth | None = None
        if watch_peers is not False:
            self.health = PeerHealth(self.session, self.keys.root, self.name,
                                     settings.heartbeat_timeout_s, self._on_peer_change,
                                     peers=None if watch_peers is True else tuple(watch_peers))
        self._start_thread(self._heartbeat, "heartbeat")

    # ---- lifecycle
    def __enter__(self) -> "Node":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.stop()

    def stop(self) -> None:
        self.stop_event.set()
        self._status_now.set()
        self.inbox.wake()

    @property
    def running(self) -> bool:
        return not self.stop_event.is_set()

    def close(self) -> None:
        """Publish a final Status, undeclare everything and close the session (idempotent)."""
        if self.session.is_closed():
            return
        self.stop()
        for t in self._threads:
            t.join(timeout=2.0)
        if self.health is not None:
            self.health.close()
        try:
            if self._state not in ("failed",):
                self._state = "stopped"
            self.publish_status()
            time.sleep(STOPPED_GRACE_S)  # let the final "stopped" Status overtake the token's DELETE
            self._token.undeclare()
            for p in self._pubs + [self._status_pub, self._error_pub]:
                p.undeclare()
        except zenoh.ZError:
            pass
        finally:
            self.session.close()

    def _start_thread(self, target: Callable[[], None], name: str) -> None:
        t = threading.Thread(target=target, name=f"{self.name}:{name}", daemon=True)
        self._threads.append(t)
        t.start()

    # ---- logging, status, errors
    def log(self, text: str) -> None:
        print(f"[{self.name}] {text}", file=sys.stderr, flush=True)

    @property
    def state(self) -> str:
        return self._state

    def set_state(self, state: str) -> None:
        """Change the lifecycle state and publish a Status at once."""
        if state != self._state:
            self._state = state
            self.publish_status()

    def set_last_error(self, text: str) -> None:
        """Set the ``last_error`` of the next Status (e.g. why the service halted)."""
        with self._lock:
            self._last_error = text

    def publish_status(self) -> None:
        with self._lock:
            self._status_seq += 1
            detail = dict(self.detail)
            if self.inbox.dropped:
                detail["inbox_dropped"] = self.inbox.dropped
            if self.errors_suppressed:
                detail["errors_suppressed"] = self.errors_suppressed
            if self.rejected:
                detail["rejected"] = self.rejected
            status = msg.Status(seq=self._status_seq, t=self.sim_time, stamp_ns=msg.now_ns(),
                                service=self.service, segment=self.segment, state=self._state,
                                rate_hz=round(self.rate.hz, 3), missed=self.missed,
                                last_error=self._last_error[:200], detail=detail)
            try:
                self._status_pub.put(status)
            except zenoh.ZError:
                pass

    def _on_peer_change(self, event: HealthEvent) -> None:
        """A peer died, froze, came back: say so in the log and in a Status published at once."""
        if event.kind != "joined":
            silent = f" (silent for {event.silent_s:.3f} s)" if event.kind == "frozen" else ""
            self.log(f"peer {event.peer} {event.kind}{silent}")
        self._status_now.set()  # the heartbeat thread publishes it: no Zenoh put from a Zenoh callback

    def _heartbeat(self) -> None:
        next_at = time.monotonic() + self._heartbeat_period
        while self.running:
            self._status_now.wait(max(0.0, next_at - time.monotonic()))
            if not self.running:
                break
            if self._status_now.is_set():
                self._status_now.clear()
                if self.health is not None:
                    self.detail["peers"] = self.health.detail()
            else:
                next_at += self._heartbeat_period
                if next_at < time.monotonic():
                    next_at = time.monotonic() + self._heartbeat_period
            self.publish_status()

    def reject(self, key: str, reason: str, input_seq: int = -1) -> None:
        """Report one rejected input on ``@errors`` (rate-limited) and log it."""
        now = time.monotonic()
        with self._lock:
            self._error_budget = min(ERRORS_PER_S, self._error_budget + (now - self._error_budget_at) * ERRORS_PER_S)
            self._error_budget_at = now
            self._last_error = f"{key}: {reason}"
            self.rejected += 1
            if self._error_budget < 1.0:
                self.errors_suppressed += 1
                return
            self._error_budget -= 1.0
            self._errors_seq += 1
            seq = self._errors_seq
        self.log(f"rejected {key}: {reason}")
        self._error_pub.put(msg.Error(seq=seq, t=self.sim_time, stamp_ns=msg.now_ns(), key=str(key),
                                      reason=reason, input_seq=input_seq))

    # ---- pub/sub
    def publisher(self, key: str, msg_type: type[msg.Message], *, realtime: bool = True,
                  latched: bool = False) -> Publisher:
        """Declare a publisher; ``latched`` keeps the last message for late joiners' queries."""
        pub = Publisher(self, key, msg_type, realtime=realtime, latched=latched)
        self._pubs.append(pub)
        return pub

    def subscribe(self, key: str, tag: str, *, depth: int = INBOX_DEPTH, latched: bool = False) -> None:
        """Route samples of ``key`` (may be a wildcard) into the inbox under ``tag``.

        With ``latched``, also ask the latched publishers for their last message, so a late
        joiner catches up (replies and live samples may overlap: dedupe by ``seq``).
        """
        self.inbox.add_input(tag, depth)
        inbox = self.inbox

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                inbox.put(tag, str(sample.key_expr), sample.payload.to_bytes())

        self._subs.append(self.session.declare_subscriber(key, on_sample))
        if latched:
            done = threading.Event()
            self._fetches.append(done)
            self._start_thread(lambda: self._fetch_latched(key, tag, done), f"fetch:{tag}")

    def _fetch_latched(self, key: str, tag: str, done: threading.Event) -> None:
        """Query the latched publishers of ``key``. A query sent before this fresh session has
        learnt the remote queryables gets no reply (a restarted service then found no Plan), so
        wait until the session is linked, and ask again once if nobody answered."""
        try:
            wait_for(lambda: bool(list(self.session.info.routers_zid()) or list(self.session.info.peers_zid())),
                     LATCH_QUERY_TIMEOUT_S)
            for attempt in range(2):
                got = 0
                for reply in self.session.get(key, timeout=LATCH_QUERY_TIMEOUT_S):
                    if reply.ok is not None:
                        got += 1
                        self.inbox.put(tag, str(reply.ok.key_expr), reply.ok.payload.to_bytes())
                if got or self.stop_event.wait(LATCH_RETRY_S):
                    break
        except zenoh.ZError:
            pass  # session closed while querying
        finally:
            done.set()

    def wait_latched(self, timeout: float = 3 * LATCH_QUERY_TIMEOUT_S + LATCH_RETRY_S + 1.0) -> bool:
        """Wait until every latched subscription has fetched what its publishers hold.

        The default covers a whole fetch (link wait, query, retry, query): a service that went on
        before its fetch ended would act without the state it is meant to catch up on."""
        deadline = time.monotonic() + timeout
        return all(e.wait(max(0.0, deadline - time.monotonic())) for e in self._fetches)

    def events(self, timeout: float | None = 0.1) -> list[Event]:
        """Drain the inbox (waits up to ``timeout`` s for the first event)."""
        if not self.running:
            return []
        return self.inbox.drain(timeout)

    def decode(self, event: Event, msg_type: type[msg.T]) -> msg.T | None:
        """Decode an event, or report it on ``@errors`` and return None."""
        try:
            return msg.decode(msg_type, event.payload)
        except msg.MessageError as e:
            self.reject(event.key, str(e), _peek_seq(event.payload))
            return None


def _peek_seq(payload: bytes) -> int:
    try:
        m = msgpack.unpackb(payload, raw=False)
        seq = m.get("seq", -1) if isinstance(m, dict) else -1
        return seq if isinstance(seq, int) and not isinstance(seq, bool) and seq >= -1 else -1
    except Exception:
        return -1


def alive_services(session: zenoh.Session, keys: Keys, timeout: float = 1.0) -> set[str]:
    """Instance names (``controller/2``) of every service whose liveliness token is up."""
    prefix = f"{keys.root}/@alive/"
    names = set()
    for reply in session.liveliness().get(keys.alive(), timeout=timeout):
        if reply.ok is not None:
            names.add(str(reply.ok.key_expr)[len(prefix):])
    return names


def wait_for(predicate: Callable[[], bool], timeout: float, poll: float = 0.02) -> bool:
    """Poll ``predicate`` until true or ``timeout`` s pass; returns its last value."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll)
