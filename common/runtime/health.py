"""Peer health: which services are dead (liveliness) and which are frozen (no Status heartbeat).

A liveliness token proves that a *session* is up, not that its control loop runs: a process killed
with SIGKILL loses its token within milliseconds, but a frozen one (SIGSTOP, a deadlock holding the
GIL) keeps it until the link lease expires (10 s by default, middleware.md §1.6). So
:class:`PeerHealth` pairs the two signals:

- **dead**: the peer's token on ``clarke/<robot>/@alive/<service>[/<k>]`` went away (DELETE);
- **frozen**: its token is up but no Status arrived on ``@status/<service>[/<k>]`` for
  ``timeout_s`` (default :data:`HEARTBEAT_TIMEOUT_S`, 1 s = four missed 4 Hz heartbeats);
- a peer whose token comes back is **restarted**, one whose heartbeat comes back **resumed**.

Zenoh callbacks only stamp arrival times (O(µs), no decoding); one checker thread turns silence into
"frozen", waking at the earliest deadline of a watched peer (about once per timeout, not polling).
Every change calls ``on_change(event)`` and is kept in :attr:`PeerHealth.events` (bounded). The
watcher needs nothing but a session, so a :class:`Node`, the launcher and the logger can all use it.
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import msgpack
import zenoh

from common.wire.config import HEARTBEAT_TIMEOUT_S
from common.wire.messages import State

EVENT_HISTORY = 256
"""Events kept in :attr:`PeerHealth.events`."""
CHECK_SLACK_S = 0.002
"""The checker wakes this long after a peer's deadline (a heartbeat due right then still counts)."""

__all__ = ["HEARTBEAT_TIMEOUT_S", "HealthEvent", "PeerHealth"]


@dataclass(frozen=True, slots=True)
class HealthEvent:
    """One change of a peer's health.

    Attributes
    ----------
    kind : ``"dead"`` (token lost without a clean stop), ``"stopped"`` (token gone after a final
        Status with state ``stopped``), ``"frozen"``, ``"restarted"``, ``"resumed"`` or ``"joined"``.
    peer : instance name, ``controller/2`` or ``sim``.
    at : time.monotonic() of the detection, s.
    silent_s : for ``frozen``, how long the peer had been silent when it was declared frozen, s
        (its detection latency measured from its last heartbeat); else 0.
    """

    kind: str
    peer: str
    at: float
    silent_s: float = 0.0
    stamp_ns: int = 0

    def as_detail(self) -> dict[str, Any]:
        return {"kind": self.kind, "peer": self.peer, "silent_s": round(self.silent_s, 3),
                "stamp_ns": self.stamp_ns}


@dataclass(slots=True)
class _Peer:
    alive: bool = False
    alive_at: float = 0.0
    heard_at: float = 0.0
    frozen: bool = False
    ever_dead: bool = False
    state: str = ""


class PeerHealth:
    """Watches every service of one robot; see the module docstring.

    Parameters
    ----------
    session : an open Zenoh session.
    root : the robot's key root, ``clarke/<robot>``.
    self_name : this process's own instance name (ignored as a peer), or None.
    timeout_s : heartbeat timeout, s (> 0).
    on_change : called with each :class:`HealthEvent` (from a Zenoh or the checker thread).
    peers : instance names or key patterns to watch (``"sim"``, ``"encoder/2"``, ``"controller/*"``);
        None watches every service. A service watches the peers it depends on, so the heartbeat
        traffic each process receives grows with its inputs, not with the square of the process count.
    """

    def __init__(self, session: zenoh.Session, root: str, self_name: str | None = None,
                 timeout_s: float = HEARTBEAT_TIMEOUT_S,
                 on_change: Callable[[HealthEvent], None] | None = None,
                 peers: Sequence[str] | None = None) -> None:
        if not timeout_s > 0:
            raise ValueError(f"timeout_s: must be > 0, got {timeout_s}")
        self.timeout_s = float(timeout_s)
        self.self_name = self_name
        self.on_change = on_change
        self.events: collections.deque[HealthEvent] = collections.deque(maxlen=EVENT_HISTORY)
        self._peers: dict[str, _Peer] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._alive_prefix = f"{root}/@alive/"
        self._status_prefix = f"{root}/@status/"
        patterns = ["**"] if peers is None else list(peers)
        self._subs = [session.declare_subscriber(f"{root}/@status/{p}", self._on_status) for p in patterns]
        self._subs += [session.liveliness().declare_subscriber(f"{root}/@alive/{p}", self._on_alive, history=True)
                       for p in patterns]
        self._thread = threading.Thread(target=self._check_loop, name="peer-health", daemon=True)
        self._thread.start()

    # ---- callbacks (Zenoh threads): stamp and classify, nothing else
    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr)[len(self._alive_prefix):]
        if name == self.self_name:
            return
        now = time.monotonic()
        with self._lock:
            p = self._peers.setdefault(name, _Peer())
            if sample.kind == zenoh.SampleKind.PUT:
                if p.alive:
                    return
                p.alive, p.alive_at, p.frozen, p.state = True, now, False, ""
                event = HealthEvent("restarted" if p.ever_dead else "joined", name, now, 0.0, time.time_ns())
            else:
                if not p.alive:
                    return
                p.alive, p.frozen, p.ever_dead = False, False, True
                kind = "stopped" if p.state == State.STOPPED else "dead"
                event = HealthEvent(kind, name, now, 0.0, time.time_ns())
        self._emit(event)

    def _on_status(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr)[len(self._status_prefix):]
        if name == self.self_name:
            return
        now = time.monotonic()
        state = _peek_state(sample.payload.to_bytes())
        event = None
        with self._lock:
            p = self._peers.setdefault(name, _Peer())
            p.heard_at, p.state = now, state
            if p.frozen:
                p.frozen = False
                event = HealthEvent("resumed", name, now, 0.0, time.time_ns())
        if event is not None:
            self._emit(event)

    # ---- checker thread
    def _check_loop(self) -> None:
        """Sleep until the earliest moment a watched peer could turn frozen, then check: a wake-up
        per heartbeat timeout or so, not a polling period (idle CPU), and a freeze is declared
        within :data:`CHECK_SLACK_S` of its deadline."""
        while not self._stop.wait(max(0.0, self.next_deadline() - time.monotonic()) + CHECK_SLACK_S):
            self.check()

    def next_deadline(self, now: float | None = None) -> float:
        """The earliest time.monotonic() at which a live, not yet frozen peer exceeds the timeout
        unless it is heard from; ``now + timeout_s`` at the latest (a peer that joins meanwhile
        cannot be due earlier)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            due = [max(p.heard_at, p.alive_at) + self.timeout_s for p in self._peers.values()
                   if p.alive and not p.frozen]
        return min(due + [now + self.timeout_s])

    def check(self, now: float | None = None) -> list[HealthEvent]:
        """Declare peers frozen whose token is up but whose heartbeat is older than the timeout."""
        now = time.monotonic() if now is None else now
        found = []
        with self._lock:
            for name, p in self._peers.items():
                if not p.alive or p.frozen:
                    continue
                silent = now - max(p.heard_at, p.alive_at)
                if silent > self.timeout_s:
                    p.frozen = True
                    found.append(HealthEvent("frozen", name, now, silent, time.time_ns()))
        for e in found:
            self._emit(e)
        return found

    def _emit(self, event: HealthEvent) -> None:
        self.events.append(event)
        if self.on_change is not None:
            self.on_change(event)

    # ---- queries
    def dead(self) -> list[str]:
        """Peers whose token went away without a clean stop and has not come back (sorted)."""
        with self._lock:
            return sorted(n for n, p in self._peers.items()
                          if not p.alive and p.ever_dead and p.state != State.STOPPED)

    def frozen(self) -> list[str]:
        """Peers alive by liveliness but silent for longer than the timeout (sorted)."""
        with self._lock:
            return sorted(n for n, p in self._peers.items() if p.alive and p.frozen)

    def alive(self) -> list[str]:
        with self._lock:
            return sorted(n for n, p in self._peers.items() if p.alive)

    def silent_s(self, name: str, now: float | None = None) -> float | None:
        """How long ``name`` has sent no Status heartbeat, s: counted from its newest Status, or from
        the moment its token appeared if none came since; None while its token is not up (dead,
        stopped, not started yet) or the peer is not watched. ``now`` is a time.monotonic() value.

        This is what a supervisor's watchdog acts on (:class:`services.tools.launcher.Supervisor`):
        unlike :meth:`frozen`, it lets every caller apply its own timeout."""
        now = time.monotonic() if now is None else now
        with self._lock:
            p = self._peers.get(name)
            if p is None or not p.alive:
                return None
            return max(0.0, now - max(p.heard_at, p.alive_at))

    def detail(self, recent: int = 8) -> dict[str, Any]:
        """What a Status ``detail["peers"]`` carries: dead, frozen and the newest events."""
        return {"dead": self.dead(), "frozen": self.frozen(), "timeout_s": self.timeout_s,
                "events": [e.as_detail() for e in list(self.events)[-recent:]]}

    def close(self) -> None:
        """Stop the checker and undeclare the subscribers (idempotent)."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=1.0)
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError:
                pass


def _peek_state(payload: bytes) -> str:
    """The ``state`` field of a Status payload, or "" (the heartbeat counts either way)."""
    try:
        m = msgpack.unpackb(payload, raw=False)
    except Exception:  # noqa: BLE001 - any garbage on @status still counts as a heartbeat
        return ""
    state = m.get("state", "") if isinstance(m, dict) else ""
    return state if isinstance(state, str) else ""
