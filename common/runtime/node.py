"""The service runtime: one Zenoh session per service, its inputs, liveliness, Status and Errors.

A service is a :class:`Node`: one Zenoh session, a liveliness token on ``@alive``, a Status
heartbeat on ``@status``, Error reports on ``@errors``, and typed inputs
(:class:`~common.runtime.inputs.Input`: a key, a message type, a handler) that the service's single
main loop drains with :meth:`Node.spin`. Samples wait in Zenoh's ring channels until then: no
Python callback runs per sample, a flood on one key neither blocks Zenoh's threads nor grows
memory (the oldest samples are dropped), and the loop wakes only for its *trigger* input.
``Node`` is a context manager; its session is always closed, also on SIGINT/SIGTERM
(zenoh-python hangs at exit otherwise).

Before the session opens, the node applies the process's scheduling
(:mod:`common.runtime.scheduling`): the control chain real-time where the OS permits, observers
at a lower priority; Zenoh's threads inherit it. After start-up (:meth:`Node.ready`) the garbage
collector's start-up objects are frozen so that a collection never walks them mid-tick.
"""

from __future__ import annotations

import collections
import gc
import os
import signal
import sys
import threading
import time
from typing import Any, Callable, Sequence

import msgpack
import zenoh

from common.runtime.health import HealthEvent, PeerHealth
from common.runtime.inputs import Handler, Input, new_token
from common.runtime.owners import KeyOwners
from common.runtime.publisher import Latch, Publisher
from common.runtime.scheduling import Scheduling, apply_scheduling, renice
from common.runtime.session import open_session
from common.runtime.stop_deadline import STOP_DEADLINE_S, STOP_SIGNALS, StopDeadline, dump_stacks_on_signal
from common.wire import messages as msg
from common.wire.config import BusSettings
from common.wire.keys import Keys, is_shared, service_id
from common.wire.outcome import Outcome

HEARTBEATS_PER_TIMEOUT = 4
"""Status heartbeats per heartbeat timeout: a peer is frozen after four missed ones."""
STATUS_HZ_RANGE = (1.0, 10.0)
"""The contract's Status rates, Hz (ARCHITECTURE.md: 1-10 Hz)."""
ERRORS_PER_S = 20.0
INPUT_DEPTH = 64
"""Samples an input holds by default before the oldest is dropped."""
IDLE_S = 0.2
"""How long :meth:`Node.spin` waits for its trigger by default, s."""
PRECISE_SLACK_S = 1e-4
"""A precise wait re-arms the heartbeat thread's wake only if it must end more than this earlier
than the wake armed (s): the sim's waits within a tick end at the same deadline, computed again at
each call (microseconds apart), and each re-arm would wake that thread once more for nothing. A
deadline may so be met up to this late."""
FOREIGN_KEYS_KEPT = 32
"""Keys listed at most in Status ``detail["foreign"]`` (counts of second publishers' samples)."""
LATCH_QUERY_TIMEOUT_S = 2.0
STOPPED_GRACE_S = 0.05
"""Pause between the final Status and the token's removal, so watchers see a clean stop, s."""
LATCH_RETRY_S = 0.3
"""A latched query without replies is asked once more after this, s (late route discovery)."""
GC_THRESHOLDS = (20_000, 50, 100)
"""Generation thresholds after :meth:`Node.ready` (Python's default 700 collects gen 0 every few
ticks; the loop allocates few cycles, so rarer collections of a frozen heap cost less)."""


def status_rate_hz(heartbeat_timeout_s: float) -> float:
    """The Status heartbeat rate (Hz) for a heartbeat timeout (s): :data:`HEARTBEATS_PER_TIMEOUT`
    per timeout, within :data:`STATUS_HZ_RANGE` (the default 1 s: 4 Hz). Every Status reaches
    each watching peer and observer, so its rate is what health watching costs: with no tick
    running, the chain's heartbeats took 10.5-14.5 % of one core at 10 Hz, 6-9 % at 4 Hz
    (``docs/realtime-chain.md``, 2026-12-22)."""
    low, high = STATUS_HZ_RANGE
    return min(high, max(low, HEARTBEATS_PER_TIMEOUT / heartbeat_timeout_s))


class RateMeter:
    """Loop rate (Hz) over about the last ``window_s`` of wall time.

    :meth:`mark` only counts (it runs once per tick); :attr:`hz`, read at every Status, divides
    the marks since a reading about ``window_s`` ago by the time since then."""

    def __init__(self, window_s: float = 1.0) -> None:
        self.count = 0
        self._readings: collections.deque[tuple[float, int]] = collections.deque()  # (monotonic s, count)
        self._window = window_s

    def mark(self) -> None:
        self.count += 1

    @property
    def hz(self) -> float:
        now, count = time.monotonic(), self.count
        readings = self._readings
        readings.append((now, count))
        while len(readings) > 2 and now - readings[1][0] >= self._window:
            readings.popleft()
        t0, c0 = readings[0]
        return (count - c0) / (now - t0) if now > t0 else 0.0


class Node:
    """Runtime of one service instance (see the module docstring).

    Parameters
    ----------
    service : the service name (``sim``, ``controller``, ...).
    settings : where to connect; ``settings.robot`` names the key tree.
    segment : the segment index for per-segment services, else None.
    status_hz : the Status heartbeat rate, Hz; None: :func:`status_rate_hz` of the settings'
        heartbeat timeout.
    watch_peers : the peers to watch with a :class:`common.runtime.health.PeerHealth` (instance names or
        patterns such as ``"controller/*"``; services pass the peers they depend on), ``True`` for
        every service, ``False`` for none. Dead and frozen peers appear in this node's Status
        ``detail["peers"]`` (published at once on every change).
    scheduling : the process's CPU scheduling (``Scheduling.from_config(config, "chain")`` for the
        control chain, ``"observer"`` for observers; None leaves the process as it is). An observer's
        is applied before the session opens; a real-time one once :meth:`clock_mode` says realtime.
        The outcome is in Status ``detail["scheduling"]``.
    transport : Zenoh transport settings beside the defaults
        (:data:`common.runtime.session.OBSERVER_TRANSPORT` for observers that subscribe to everything).
    stop_deadline_s : after SIGINT/SIGTERM the process exits with status 0 this many seconds later
        at the latest, whatever its stop path is doing (a Zenoh undeclare waiting on a callback, a
        sink's flush, a main thread that never returns from a native call), and writes its threads'
        stacks first (:mod:`common.runtime.stop_deadline`); None: no deadline. Only a node made in
        the main thread with ``handle_signals`` has one. SIGUSR1 writes the stacks at any time.
    """

    def __init__(self, service: str, settings: BusSettings, segment: int | None = None,
                 status_hz: float | None = None, handle_signals: bool = True,
                 watch_peers: bool | Sequence[str] = True, scheduling: Scheduling | None = None,
                 transport: dict[str, str] | None = None, stop_deadline_s: float | None = STOP_DEADLINE_S) -> None:
        self.service = service
        self.segment = segment
        self.name = service_id(service, segment)
        self.keys = Keys(settings.robot)
        self.stop_event = threading.Event()
        self.running = True
        """False once :meth:`stop` was called (a plain attribute: the loops read it several times a tick)."""
        self.rate = RateMeter()
        self.sim_time = 0.0
        self.missed = 0
        self.detail: dict[str, Any] = {}
        self.detail_hook: Callable[[], dict[str, Any]] | None = None
        """Called at every Status for figures to merge into ``detail`` (a service's per-tick state,
        read when a Status goes out instead of copied into ``detail`` every tick)."""
        self._state = msg.State.STARTING
        self._last_error = ""
        self._errors_seq = 0
        self._status_seq = 0
        self._error_budget = ERRORS_PER_S
        self._error_budget_at = time.monotonic()
        self.errors_suppressed = 0
        self._lock = threading.Lock()
        self._inputs: list[Input] = []
        self._trigger: Input | None = None
        self._blocked: Input | None = None    # the input whose recv() the loop is in
        self._wake_at: float | None = None    # monotonic deadline of the current wait
        self._waker_lock = threading.RLock()
        self._waker = threading.Condition(self._waker_lock)  # the loop takes the lock itself (no Python frame)
        self._waker_until = 0.0  # monotonic time the heartbeat thread sleeps until (0: awake)
        self._token = new_token()
        self._pubs: list[Publisher] = []
        self._latches: list[Latch] = []
        self._threads: list[threading.Thread] = []
        self._fetch_threads: list[threading.Thread] = []
        self._fetches: list[threading.Event] = []
        self._status_now = threading.Event()  # before the handlers: a signal during zenoh.open calls stop()
        self._deadline: StopDeadline | None = None
        if handle_signals and threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                signal.signal(sig, self._on_signal)
            if stop_deadline_s:
                self._deadline = StopDeadline(stop_deadline_s, self.name)
            dump_stacks_on_signal()
        self._scheduling = scheduling
        self._mode_known = False
        if scheduling is not None and not scheduling.realtime_only:
            self._apply(scheduling)
        self.session = open_session(settings, transport)
        self._status_pub = Publisher(self, self.keys.status(service, segment), msg.Status,
                                     realtime=False, latched=False)
        self._error_pub = Publisher(self, self.keys.errors(service, segment), msg.Error,
                                    realtime=False, latched=False)
        self._alive = self.session.liveliness().declare_token(self.keys.alive(service, segment))
        if status_hz is None:
            status_hz = status_rate_hz(settings.heartbeat_timeout_s)
        self._heartbeat_period = 1.0 / status_hz
        self.rejected = 0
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
        self.stop()  # the stop deadline heard the signal already (it does not wait for this handler)

    def stop(self) -> None:
        """Ask the loop to end (also from a signal handler): :attr:`running` turns False, a blocked
        :meth:`spin` returns at once."""
        self.running = False
        self.stop_event.set()
        self._status_now.set()
        blocked = self._blocked
        if blocked is not None:
            blocked.wake()
        with self._waker_lock:
            self._waker.notify()

    def _apply(self, scheduling: Scheduling) -> None:
        outcome = apply_scheduling(scheduling)
        self.detail["scheduling"] = outcome.summary
        if outcome.warning:
            self.log(outcome.warning)

    def clock_mode(self, lockstep: bool) -> None:
        """The clock's mode is known (the sim's ``--lockstep``, or a Tick's ``lockstep``): in
        realtime, apply the real-time scheduling asked for at construction (once; see
        :mod:`common.runtime.scheduling`); in lockstep keep the default one."""
        if self._mode_known:
            return
        self._mode_known = True
        if not lockstep and self._scheduling is not None and self._scheduling.realtime_only:
            self._apply(self._scheduling)

    def default_priority(self) -> None:
        """A niced observer's stop (a logger's final flush and file footer) runs at the default
        priority where the OS permits (nice 0 needs root or ``CAP_SYS_NICE``): still niced, a loaded
        machine starves it past its stop deadline and the rows not yet written stay in the journal
        (measured: with five busy loops the logger's stop took 3.2-3.7 s of its 4)."""
        s = self._scheduling
        if s is None or not s.nice:
            return
        why = renice(0)
        self.detail.setdefault("scheduling", {})["nice"] = s.nice if why else 0
        if why:
            self.log(f"stopping at nice {s.nice}: back to nice 0 not permitted ({why})")

    def ready(self) -> None:
        """Start-up is over: freeze what start-up allocated out of the garbage collector's reach
        (imports, config, session objects) and collect more rarely, so no collection walks them
        mid-tick. Services call it once, right before their loop."""
        gc.collect()
        gc.freeze()
        gc.set_threshold(*GC_THRESHOLDS)

    def close(self) -> None:
        """Publish a final Status, undeclare everything and close the session (idempotent).

        A latched fetch still waiting for replies is not waited for: closing the session ends its
        query at once (a stop never waits out the query timeout). A stop by SIGINT/SIGTERM that
        hangs anyway, here or before, ends the process with status 0 at ``stop_deadline_s``."""
        if self.session.is_closed():
            return
        self.stop()
        for t in self._threads:
            if t not in self._fetch_threads:
                t.join(timeout=2.0)
        if self.health is not None:
            self.health.close()
        try:
            if self._state != msg.State.FAILED:
                self._state = msg.State.STOPPED
            self.publish_status()
            time.sleep(STOPPED_GRACE_S)  # let the final "stopped" Status overtake the token's DELETE
            self._alive.undeclare()
            for inp in self._inputs:
                inp.undeclare()
            for latch in self._latches:
                latch.undeclare()
            for p in self._pubs + [self._status_pub, self._error_pub]:
                p.undeclare()
        except zenoh.ZError:
            pass
        finally:
            self.session.close()
            for t in self._fetch_threads:
                t.join(timeout=1.0)
            if self._deadline is not None:
                self._deadline.cancel()  # closed: a stop signal from here on is the process's own business

    def _start_thread(self, target: Callable[[], None], name: str) -> threading.Thread:
        t = threading.Thread(target=target, name=f"{self.name}:{name}", daemon=True)
        self._threads.append(t)
        t.start()
        return t

    # ---- logging, status, errors
    def log(self, text: str) -> None:
        print(f"[{self.name}] {text}", file=sys.stderr, flush=True)

    @property
    def state(self) -> msg.State:
        return self._state

    def set_state(self, state: msg.State) -> None:
        """Change the lifecycle state and publish a Status at once (a state's string is accepted too)."""
        state = msg.State(state)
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
            if self.detail_hook is not None:
                self.detail.update(self.detail_hook())
            detail = dict(self.detail)
            if self.errors_suppressed:
                detail["errors_suppressed"] = self.errors_suppressed
            if self.rejected:
                detail["rejected"] = self.rejected
                detail["errors_published"] = self._errors_seq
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
        with self._waker_lock:
            self._waker.notify()

    def _heartbeat(self) -> None:
        """Status every heartbeat period (and at once when asked); also the waker of :meth:`spin`:
        at the deadline of a wait it wakes the blocked input."""
        next_at = time.monotonic() + self._heartbeat_period
        while self.running:
            with self._waker_lock:
                now = time.monotonic()
                until = next_at if self._wake_at is None else min(next_at, self._wake_at)
                if until > now and not self._status_now.is_set():
                    self._waker_until = until
                    self._waker.wait(until - now)
                    self._waker_until = 0.0
                wake_at, blocked = self._wake_at, self._blocked
                if wake_at is not None and time.monotonic() >= wake_at:
                    self._wake_at = None
                    if blocked is not None:
                        blocked.wake()
            if not self.running:
                break
            if time.monotonic() < next_at and not self._status_now.is_set():
                continue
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

    def latch(self, key: str, msg_type: type[msg.Message]) -> Latch:
        """Serve late joiners' queries on ``key`` with a message held by :meth:`Latch.hold`
        (without publishing it: e.g. the planner keeps the newest plan available)."""
        latch = Latch(self.session, key, msg_type)
        self._latches.append(latch)
        return latch

    def subscribe(self, key: str, msg_type: type[msg.T], handler: Handler, *, depth: int = INPUT_DEPTH,
                  latched: bool = False, trigger: bool = False) -> Input:
        """Hand every valid ``msg_type`` message on ``key`` (may be a wildcard) to ``handler(message, key)``.

        Each concrete key has one publisher (:mod:`common.runtime.owners`): a second live one is
        rejected on ``@errors`` and counted in Status ``detail["foreign"]``; the keys of
        :data:`~common.wire.keys.SHARED_KINDS` (goals, plan, source selection) take every publisher.

        Invalid payloads are rejected on ``@errors``. Inputs are drained in the order they were
        subscribed (a service subscribes what must be known first, first). ``trigger`` makes this
        input the one :meth:`spin` waits on (the first one subscribed if none is marked). With
        ``latched``, the latched publishers of ``key`` are also asked for their last message, so a
        late joiner catches up (replies and live samples may overlap: dedupe by ``seq``).
        """
        owners = None if is_shared(key) else KeyOwners()
        inp = Input(self.session, key, msg_type, handler, self.reject_payload, depth, self._token,
                    owners=owners, on_foreign=self._on_foreign, on_takeover=self._on_takeover)
        self._inputs.append(inp)
        if trigger or self._trigger is None:
            self._trigger = inp
        if latched:
            done = threading.Event()
            self._fetches.append(done)
            self._fetch_threads.append(self._start_thread(lambda: self._fetch_latched(inp, done), f"fetch:{key}"))
        return inp

    def unsubscribe(self, inp: Input) -> None:
        """Drop an input that is no longer needed (safe from its own handler); not the trigger."""
        if inp is self._trigger:
            raise ValueError(f"{inp.key}: the trigger input cannot be dropped")
        self._inputs = [i for i in self._inputs if i is not inp]
        inp.undeclare()

    def apply(self, outcome: Outcome, key: str, outputs: dict[str, Publisher]) -> None:
        """Carry out a core's :class:`~common.wire.outcome.Outcome` for an input on ``key``: publish
        on ``outputs[name]``, report the rejects on ``@errors``, log the notes."""
        for name, message, extra in outcome.publish:
            outputs[name].put(message, extra)
        for reason, seq in outcome.rejects:
            self.reject(key, reason, seq)
        for text in outcome.notes:
            self.log(text)

    def _on_foreign(self, key: str, reason: str, seq: int) -> None:
        """A sample of a second live publisher: rejected, and counted per key in Status ``detail["foreign"]``."""
        foreign = self.detail.setdefault("foreign", {})
        if key in foreign or len(foreign) < FOREIGN_KEYS_KEPT:
            foreign[key] = foreign.get(key, 0) + 1
        self.reject(key, reason, seq)

    def _on_takeover(self, key: str, note: str) -> None:
        self.log(f"{key}: {note}")

    def reject_payload(self, key: str, reason: str, payload: bytes) -> None:
        """Report a payload that is no valid message (its ``seq`` if one can be read) on ``@errors``."""
        self.reject(key, reason, _peek_seq(payload))

    def spin(self, timeout: float | None = IDLE_S, wait_on: Input | None = None, precise: bool = False) -> int:
        """Handle what every input holds; if nothing, wait up to ``timeout`` s for the trigger (or
        for ``wait_on``) and handle what arrived. Returns the number of valid messages handled.

        ``timeout=0`` only polls; None waits until a message or :meth:`stop`. The heartbeat thread
        ends a wait at its deadline: with ``precise`` at once (it is woken to do so: one more thread
        wake-up, for real-time deadlines), else at its next heartbeat (up to one heartbeat period later;
        idle waits and coarse timeouts cost nothing). A wait may end early (a stale wake): callers
        loop on their own clock.
        """
        n = self.poll()
        target = wait_on or self._trigger
        if n or timeout == 0 or target is None or not self.running:
            return n
        with self._waker_lock:
            self._blocked = target
            self._wake_at = None if timeout is None else time.monotonic() + timeout
            if precise and self._wake_at is not None and self._wake_at < self._waker_until - PRECISE_SLACK_S:
                self._waker.notify()
        try:
            if self.running:
                n = target.wait()
        except zenoh.ZError:
            return 0  # the session is closing
        finally:
            self._blocked = None
        return n + self.poll()

    def expect_wait(self, timeout: float) -> None:
        """The next precise :meth:`spin` ends ``timeout`` s from now: arm the heartbeat thread's wake
        for it at once. A loop that knows its next deadline (the sim, in the slack of a tick) calls
        this so that the thread wakes once per tick, here, off the loop's path: neither when that
        wait starts nor at the deadline just passed, when no wait is blocked."""
        with self._waker_lock:
            self._wake_at = time.monotonic() + timeout
            if self._waker_until and abs(self._wake_at - self._waker_until) > PRECISE_SLACK_S:
                self._waker.notify()

    def poll(self) -> int:
        """Handle everything the inputs hold now, input by input in subscription order (one clock
        reading for all: what had arrived when this poll started is taken)."""
        n = 0
        start = time.perf_counter()
        for inp in self._inputs:
            n += inp.poll(start)
        return n

    def _fetch_latched(self, inp: Input, done: threading.Event) -> None:
        """Query the latched publishers of ``key``. A query sent before this fresh session has
        learnt the remote queryables gets no reply (a restarted service then found no Plan), so
        wait until the session is linked, and ask again once if nobody answered."""
        try:
            wait_for(lambda: bool(list(self.session.info.routers_zid()) or list(self.session.info.peers_zid())),
                     LATCH_QUERY_TIMEOUT_S)
            for attempt in range(2):
                got = 0
                for reply in self.session.get(inp.key, timeout=LATCH_QUERY_TIMEOUT_S):
                    if reply.ok is not None:
                        got += 1
                        inp.inject(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
                if got or self.stop_event.wait(LATCH_RETRY_S):
                    break
        except zenoh.ZError:
            pass  # session closed while querying
        finally:
            done.set()

    def wait_latched(self, timeout: float = 3 * LATCH_QUERY_TIMEOUT_S + LATCH_RETRY_S + 1.0) -> bool:
        """Wait until every latched subscription has fetched what its publishers hold.

        The default covers a whole fetch (link wait, query, retry, query): a service that went on
        before its fetch ended would act without the state it is meant to catch up on. Returns
        (False) as soon as the node is stopped, so SIGINT/SIGTERM never waits for a query."""
        wait_for(lambda: not self.running or all(e.is_set() for e in self._fetches), timeout)
        return all(e.is_set() for e in self._fetches)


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
