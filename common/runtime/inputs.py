"""A service's inputs: subscriptions whose samples wait in Zenoh until the service's loop takes them.

Every subscription of a :class:`~common.runtime.node.Node` is an :class:`Input`: a Zenoh
``RingChannel`` of raw samples (filled by Zenoh's own threads without taking the GIL or waking a
Python thread; full, it drops the oldest sample, so a flood on one key neither blocks Zenoh nor
grows memory), decoded as one message type and handed to one handler by the service's single
main loop (:meth:`Node.spin <common.runtime.node.Node.spin>`).

The loop blocks in ``recv()`` of one input at a time, its *trigger* (for the controller: the measured
Clarke coordinates; for the sim: the joint commands). The other inputs are read whenever the loop
wakes. A blocked ``recv()`` cannot time out, so a wait with a deadline, a stop and a latched fetch
wake it with a **session-local** sample on the input's own key (``allowed_destination =
SESSION_LOCAL``: it never leaves the process) whose payload is a random per-process token, so
nothing from the network can pass for it. Measured costs: `docs/realtime-chain.md`.
"""

from __future__ import annotations

import collections
import os
import time
from typing import Any, Callable, Generic

import zenoh

from common.runtime.owners import KeyOwners, source_of
from common.wire import messages as msg

_PUT = zenoh.SampleKind.PUT

Handler = Callable[[Any, str], None]
"""``handler(message, key)``: called by the loop for every valid message of an input."""


def concrete_key(key_expr: str) -> str:
    """A key that ``key_expr`` matches (each ``*`` or ``**`` chunk becomes ``_``), for wake samples."""
    return "/".join("_" if chunk in ("*", "**") else chunk for chunk in key_expr.split("/"))


class Input(Generic[msg.T]):
    """One subscription: samples of ``key`` decoded as ``msg_type``, each passed to ``handler``.

    ``received`` counts the valid messages handed over, ``rejected`` the invalid ones (reported by
    the node on ``@errors``). With ``owners`` (:class:`~common.runtime.owners.KeyOwners`) a valid
    message from a second live publisher of its key is not handed over: ``on_foreign`` reports it
    and ``foreign`` counts it (an invalid one is rejected as invalid, whoever sent it); a take-over
    from a silent owner is passed to ``on_takeover``. ``injected`` holds payloads that reached the input another way (the
    replies of a latched fetch); they are taken before the channel's samples.
    """

    def __init__(self, session: zenoh.Session, key: str, msg_type: type[msg.T], handler: Handler,
                 on_invalid: Callable[[str, str, bytes], None], depth: int, token: bytes,
                 owners: KeyOwners | None = None,
                 on_foreign: Callable[[str, str, int], None] | None = None,
                 on_takeover: Callable[[str, str], None] | None = None) -> None:
        self.key, self.msg_type, self.handler = key, msg_type, handler
        self._concrete = "*" not in key  # a sample's key is this one: no conversion per sample
        self._on_invalid = on_invalid
        self.owners = owners
        self._on_foreign = on_foreign or (lambda key, reason, seq: None)
        self._on_takeover = on_takeover
        self.foreign = 0
        self.closed = False
        self._token = token
        self._sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(depth))
        self._wake = session.declare_publisher(concrete_key(key),
                                               allowed_destination=zenoh.Locality.SESSION_LOCAL)
        self.injected: collections.deque[tuple[str, bytes]] = collections.deque(maxlen=depth)
        self.received = 0
        self.rejected = 0
        self.received_at = 0.0
        """``time.perf_counter()`` (s) when the message being handled was taken from Zenoh."""
        self.seen_until = time.perf_counter()
        """``time.perf_counter()`` (s) before which every sample that arrived has been taken: the
        start of the last :meth:`poll` that emptied the channel (the owner rule's ``seen_until``)."""

    def wake(self) -> None:
        """Make a blocked :meth:`wait` return (from any thread or a signal handler)."""
        try:
            self._wake.put(self._token)
        except zenoh.ZError:
            pass  # closing

    def inject(self, key: str, payload: bytes) -> None:
        """Queue a payload that did not come through the subscription (a latched reply) and wake."""
        self.injected.append((key, payload))
        self.wake()

    def _take(self, sample: zenoh.Sample) -> int:
        payload = sample.payload.to_bytes()
        if not payload and sample.kind != _PUT:
            return 0  # a DELETE (it has no payload; the kind is read only then: it costs a conversion)
        if payload == self._token:
            return 0
        return self._handle(self.key if self._concrete else str(sample.key_expr), payload, sample)

    def _handle(self, key: str, payload: bytes, sample: zenoh.Sample | None = None) -> int:
        """Decode one payload and hand it over if its publisher owns ``key`` (``sample``: where it
        came from; None for a latched reply, which answers this node's own query: no owner rule)."""
        try:
            m = msg.decode(self.msg_type, payload)
        except msg.MessageError as e:
            self.rejected += 1
            self._on_invalid(key, str(e), payload)
            return 0
        owners = self.owners
        if owners is not None and sample is not None:  # a valid message: is it the owner's?
            admitted, note = owners.admit(key, source_of(sample), self.received_at, self.seen_until)
            if not admitted:
                self.foreign += 1
                self._on_foreign(key, note, m.seq)  # decoded already: no second parse of the payload
                return 0
            if note and self._on_takeover is not None:
                self._on_takeover(key, note)
        self.received += 1
        self.handler(m, key)
        return 1

    def poll(self, start: float) -> int:
        """Handle everything queued now (without blocking); the number of valid messages.
        ``start``: ``time.perf_counter()`` (s) at or before this call (the node's poll reads the
        clock once for all its inputs); it becomes :attr:`seen_until`."""
        n = 0
        while self.injected and not self.closed:
            self.received_at = time.perf_counter()
            n += self._handle(*self.injected.popleft())
        while not self.closed and (sample := self._sub.try_recv()) is not None:
            self.received_at = time.perf_counter()
            n += self._take(sample)
        self.seen_until = start  # everything that had arrived when this poll started is taken
        return n

    def wait(self) -> int:
        """Block until a sample or a wake arrives, handle it; the number of valid messages (0 or 1).

        Raises ``zenoh.ZError`` when the session closes.
        """
        sample = self._sub.recv()
        self.received_at = time.perf_counter()
        return self._take(sample)

    def undeclare(self) -> None:
        """Stop receiving (also from its own handler: the poll in progress ends)."""
        self.closed = True
        for entity in (self._sub, self._wake):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass


def new_token() -> bytes:
    """The random payload that marks this process's wake samples."""
    return b"\xc1wake" + os.urandom(8)  # 0xc1 is never the first byte of valid msgpack
