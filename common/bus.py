"""Zenoh plumbing shared by every service: configuration, contract keys and the service runtime.

A service is a :class:`Node`: one Zenoh session, a liveliness token on ``@alive``, a Status
heartbeat on ``@status``, Error reports on ``@errors``, and an :class:`Inbox` that collects raw
samples from every subscription for the service's single-threaded main loop. Zenoh callbacks only
append to the inbox (bounded per input, oldest dropped and counted), so a flood on one key can
neither block Zenoh's threads nor grow memory without bound. ``Node`` is a context manager; its
session is always closed, also on SIGINT/SIGTERM (zenoh-python hangs at exit otherwise).
"""

from __future__ import annotations

import argparse
import collections
import itertools
import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Sequence

import msgpack
import zenoh

from common import messages as msg
from common.health import HEARTBEAT_TIMEOUT_S, HealthEvent, PeerHealth

ENCODING = "application/msgpack"
DEFAULT_ROBOT = "demo"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
STATUS_HZ = 10.0
ERRORS_PER_S = 20.0
INBOX_DEPTH = 64
LATCH_QUERY_TIMEOUT_S = 2.0
STOPPED_GRACE_S = 0.05
"""Pause between the final Status and the token's removal, so watchers see a clean stop, s."""
LATCH_RETRY_S = 0.3
"""A latched query without replies is asked once more after this, s (late route discovery)."""
TRANSPORT_DEFAULTS = {
    # Zenoh's default tx queue holds 2 batches per priority and drops a message after waiting 1 ms
    # for room (CongestionControl.DROP). Express real-time messages are one batch each, so on two
    # loaded cores a lockstep burst lost ticks on the way to the logger. 16 batches (Zenoh's maximum)
    # absorb the bursts; the 1 ms bound on how long a publisher may block stays.
    "transport/link/tx/queue/size": json.dumps({p: 16 for p in (
        "control", "real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low",
        "background")}),
    # Reconnect quickly after the router restarts (peers and clients retry their connect endpoints).
    "connect/retry": json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}),
}
"""Transport settings applied unless a Zenoh config file sets them (README, "Faults and recovery")."""


# --------------------------------------------------------------------------- configuration

@dataclass(frozen=True)
class BusSettings:
    """Where a session goes: Zenoh mode, endpoints to connect to and listen on, robot name."""

    mode: str = "peer"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    robot: str = DEFAULT_ROBOT
    config_file: str | None = None
    heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S
    explicit: frozenset[str] = frozenset()
    """Which of ``mode``, ``connect``, ``listen`` were given on the command line: only those
    override a Zenoh config file; the others just fill in what the file leaves unset."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the bus options every service takes (``--connect`` is repeatable)."""
    g = parser.add_argument_group("bus")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help=f"Zenoh endpoint to connect to (repeatable; default from the config, "
                        f"else {DEFAULT_ENDPOINT})")
    g.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable)")
    g.add_argument("--mode", choices=("peer", "client", "router"), help="Zenoh session mode")
    g.add_argument("--robot", help=f"robot name, the <robot> of every key (default {DEFAULT_ROBOT})")
    g.add_argument("--zenoh-config", metavar="JSON5",
                   help="Zenoh config file (default: $ZENOH_CONFIG if set); flags override it")


def bus_settings_from_args(args: argparse.Namespace, defaults: BusSettings | None = None) -> BusSettings:
    """Combine CLI flags over ``defaults`` (usually from the TOML config)."""
    d = defaults or BusSettings()
    return BusSettings(
        mode=args.mode or d.mode,
        connect=tuple(args.connect) if args.connect else d.connect,
        listen=tuple(args.listen) if args.listen else d.listen,
        robot=args.robot or d.robot,
        config_file=args.zenoh_config or d.config_file or os.environ.get("ZENOH_CONFIG"),
        heartbeat_timeout_s=d.heartbeat_timeout_s,
        explicit=frozenset(name for name in ("mode", "connect", "listen") if getattr(args, name))
        | d.explicit,
    )


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    """Build the Zenoh config; multicast scouting is off unless a config file turns it on.

    Precedence for mode and endpoints: command-line flags (``settings.explicit``), then the Zenoh
    config file (``--zenoh-config`` or ``$ZENOH_CONFIG``), then the TOML values in ``settings``.
    """
    file = settings.config_file
    conf = zenoh.Config.from_file(file) if file else zenoh.Config()
    if not file or conf.get_json("scouting/multicast/enabled") in ("null", None):
        conf.insert_json5("scouting/multicast/enabled", "false")
    unset = zenoh.Config()

    def ours(name: str, key: str) -> bool:
        return not file or name in settings.explicit or conf.get_json(key) == unset.get_json(key)

    if ours("mode", "mode"):
        conf.insert_json5("mode", json.dumps(settings.mode))
    if settings.connect and ours("connect", "connect/endpoints"):
        conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.listen and ours("listen", "listen/endpoints"):
        conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    elif settings.mode == "peer" and not settings.config_file:
        # rmw_zenoh layout: peers listen on an ephemeral loopback port and, told of each other by the
        # router's gossip, link directly; the router then only brokers discovery.
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    for key, value in TRANSPORT_DEFAULTS.items():
        if not file or conf.get_json(key) == unset.get_json(key):
            conf.insert_json5(key, value)
    return conf


# --------------------------------------------------------------------------- keys

@dataclass(frozen=True)
class Keys:
    """Builders for the contract keys of one robot (ARCHITECTURE.md, "Keys")."""

    robot: str = DEFAULT_ROBOT

    @property
    def root(self) -> str:
        return f"clarke/{self.robot}"

    @property
    def clock(self) -> str:
        return f"{self.root}/clock"

    @property
    def plan(self) -> str:
        return f"{self.root}/plan"

    def seg(self, k: int | str, leaf: str) -> str:
        return f"{self.root}/seg/{k}/{leaf}"

    def goal(self, k: int | str) -> str:
        return self.seg(k, "goal")

    def setpoint(self, k: int | str) -> str:
        return self.seg(k, "setpoint")

    def external_setpoint(self, k: int | str) -> str:
        return self.seg(k, "external/setpoint")

    def source(self, k: int | str) -> str:
        return self.seg(k, "source")

    def measured(self, k: int | str) -> str:
        return self.seg(k, "measured")

    def command(self, k: int | str) -> str:
        return self.seg(k, "command")

    def joints_command(self, k: int | str) -> str:
        return self.seg(k, "joints/command")

    def joints_measured(self, k: int | str) -> str:
        return self.seg(k, "joints/measured")

    def joints_external(self, k: int | str) -> str:
        return self.seg(k, "joints/external")

    def _admin(self, space: str, service: str, segment: int | None) -> str:
        base = f"{self.root}/{space}/{service}"
        return base if segment is None else f"{base}/{segment}"

    def alive(self, service: str = "**", segment: int | None = None) -> str:
        return self._admin("@alive", service, segment)

    def status(self, service: str = "**", segment: int | None = None) -> str:
        return self._admin("@status", service, segment)

    def errors(self, service: str = "**", segment: int | None = None) -> str:
        return self._admin("@errors", service, segment)

    @staticmethod
    def segment_of(key: str) -> int | None:
        """Segment index ``k`` of a ``.../seg/<k>/...`` key, else None."""
        parts = str(key).split("/")
        try:
            return int(parts[parts.index("seg") + 1])
        except (ValueError, IndexError):
            return None


def service_id(service: str, segment: int | None) -> str:
    """Human name of a service instance: ``controller/2`` or ``sim``."""
    return service if segment is None else f"{service}/{segment}"


# --------------------------------------------------------------------------- inbox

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


class Publisher:
    """A declared Zenoh publisher that encodes messages; ``latched`` answers late joiners' queries."""

    def __init__(self, node: "Node", key: str, msg_type: type[msg.Message], *, realtime: bool,
                 latched: bool) -> None:
        self.key = key
        self._type = msg_type
        encoding = zenoh.Encoding(ENCODING).with_schema(f"clarkeflow/{msg_type.TYPE}/v{msg.SCHEMA_VERSION}")
        self._encoding = encoding
        self._pub = node.session.declare_publisher(
            key, encoding=encoding,
            priority=zenoh.Priority.REAL_TIME if realtime else zenoh.Priority.DATA,
            express=realtime, congestion_control=zenoh.CongestionControl.DROP)
        self._last: bytes | None = None
        self._queryable = None
        if latched:
            self._queryable = node.session.declare_queryable(key, self._on_query)

    def put(self, message: msg.Message) -> bytes:
        payload = msg.encode(message)
        self.put_raw(payload)
        return payload

    def put_raw(self, payload: bytes) -> None:
        self._last = payload
        self._pub.put(payload)

    def _on_query(self, query: zenoh.Query) -> None:
        with query:
            last = self._last
            if last is not None:
                query.reply(self.key, last, encoding=self._encoding)

    def undeclare(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
        self._pub.undeclare()


class Node:
    """Runtime of one service instance (see the module docstring).

    Parameters
    ----------
    service : the service name (``sim``, ``controller``, ...).
    settings : where to connect; ``settings.robot`` names the key tree.
    segment : the segment index for per-segment services, else None.
    watch_peers : the peers to watch with a :class:`common.health.PeerHealth` (instance names or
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


def clarke(rho: Sequence[float] | Iterable[float]) -> tuple[float, float]:
    """A Clarke 2-vector as the plain float tuple messages carry."""
    re, im = rho
    return (float(re), float(im))


_LEAF_TYPES: dict[str, type[msg.Message]] = {
    "clock": msg.Tick, "plan": msg.Plan, "goal": msg.Clarke, "setpoint": msg.Setpoint,
    "external/setpoint": msg.Setpoint, "source": msg.Source, "measured": msg.Clarke,
    "command": msg.Clarke, "joints/command": msg.Joints, "joints/measured": msg.Joints,
    "joints/external": msg.Joints,
}


def key_kind(key: str) -> tuple[str, int | None]:
    """Split a contract key into its kind and segment.

    ``clarke/demo/seg/2/joints/command`` -> ``("joints/command", 2)``; ``clarke/demo/clock`` ->
    ``("clock", None)``; ``clarke/demo/@status/controller/1`` -> ``("@status", 1)``.
    """
    parts = str(key).split("/")[2:]
    if parts and parts[0] == "seg" and len(parts) >= 3:
        try:
            return "/".join(parts[2:]), int(parts[1])
        except ValueError:
            return "/".join(parts[2:]), None
    if parts and parts[0].startswith("@"):
        seg = parts[-1] if len(parts) >= 3 else None
        return parts[0], int(seg) if seg is not None and seg.isdigit() else None
    return "/".join(parts), None


def message_type(kind: str) -> type[msg.Message] | None:
    """The message type a key kind carries (see :func:`key_kind`), or None if unknown."""
    if kind == "@status":
        return msg.Status
    if kind == "@errors":
        return msg.Error
    return _LEAF_TYPES.get(kind)
