"""Who may publish on a key: the first publisher of a key owns it while it keeps publishing.

Sequence numbers are tracked per key by the services' cores (newest wins, older is stale), so a
message with an absurd ``seq`` from anybody would make every later real message look stale. The
runtime therefore tells publishers apart before a message reaches a core: every clarkeflow
:class:`~common.runtime.publisher.Publisher` stamps Zenoh *source info* (its entity id: the
session's Zenoh id and the publisher's id in it) on each sample, and every
:class:`~common.runtime.inputs.Input` admits a sample only through :class:`KeyOwners`:

- the first publisher seen on a concrete key owns it;
- a sample from another publisher while the owner is live (its last sample on the key is less
  than ``hold_s`` old, :data:`HOLD_S` by default) is rejected on ``@errors`` and counted in Status
  ``detail["foreign"]``: a second live publisher never takes a stream over silently;
- once the owner has been silent for ``hold_s`` (it crashed, was restarted, the link was cut), the
  next publisher takes the key over; the take-over is logged. A restarted service has a new Zenoh
  id, so it is a new publisher and its ``seq`` starts a new stream.
- the silence counts only while the receiver was looking: a receiver that takes its samples from a
  queue passes ``seen_until``, the last time it found the queue empty. A receiver that stalled (a
  loaded observer at low priority, a stopped process) and then takes its backlog must not read its
  own stall as the owner's silence: under a flood, the first foreign sample of the backlog took the
  key over and the owner's own samples became foreign.

Samples without source info (a raw Zenoh client of another framework) form one publisher,
``anonymous``. Keys several publishers share by design (:data:`common.wire.keys.SHARED_KINDS`:
goals, the plan, the setpoint source selection) have no owner; the cores order them by ``seq`` with
a bounded jump. This separates streams; it does not authenticate: a publisher that
copies another's source info, or a forged message valid in every respect, is stopped only by access
control (README, "Secure mode").
"""

from __future__ import annotations

import collections

import zenoh

HOLD_S = 0.5
"""How long a key's owner stays live after its last sample, s (50 ticks at 100 Hz): a restarted
publisher (new Zenoh id) takes its key over this long after the old one fell silent."""
ANONYMOUS = "anonymous"
"""The publisher of samples without source info."""
MAX_KEYS = 1024
"""Concrete keys tracked per input at most (a wildcard input flooded with stray keys forgets the
longest-silent ones first)."""

Source = tuple[zenoh.ZenohId, int] | str
"""A publisher: (Zenoh id, entity id), or :data:`ANONYMOUS`. A ``ZenohId`` compares and hashes by
value; it is formatted only when a publisher is named (:func:`describe`), not per sample."""


def source_of(sample: zenoh.Sample) -> Source:
    """The publisher of ``sample`` from its source info."""
    info = sample.source_info
    if info is None:
        return ANONYMOUS
    sid = info.source_id
    return (sid.zid, sid.eid)


def describe(source: Source) -> str:
    """``zid/eid`` (the zid shortened to 8 hex digits) or ``anonymous``."""
    return source if isinstance(source, str) else f"{str(source[0])[:8]}/{source[1]}"


class KeyOwners:
    """The owner of every concrete key an input has seen (see the module docstring)."""

    def __init__(self, hold_s: float = HOLD_S) -> None:
        self.hold_s = hold_s
        self._owners: collections.OrderedDict[str, list] = collections.OrderedDict()  # key -> [source, last_s]

    def admit(self, key: str, source: Source, now: float, seen_until: float | None = None) -> tuple[bool, str | None]:
        """Whether the sample of ``source`` on ``key``, taken at ``now`` (monotonic s), is admitted,
        and a note: why it is rejected, or that ``source`` took the key over from a silent owner.

        ``seen_until`` (same clock, <= ``now``): every sample that arrived before it has been taken
        (the receiver found its queue empty then); the owner's silence is counted up to it. None:
        up to ``now`` (a receiver that takes each sample as it arrives)."""
        entry = self._owners.get(key)
        if entry is None:
            if len(self._owners) >= MAX_KEYS:
                self._owners.popitem(last=False)
            self._owners[key] = [source, now]
            return True, None
        owner, last = entry
        if owner == source:
            entry[1] = now
            self._owners.move_to_end(key)
            return True, None
        silent = (now if seen_until is None else seen_until) - last
        if silent < self.hold_s:
            return False, (f"second publisher {describe(source)} on this key: it belongs to {describe(owner)}, "
                           f"live ({silent:.3f} s since its last message, hold {self.hold_s:g} s); ignored")
        entry[0], entry[1] = source, now
        self._owners.move_to_end(key)
        return True, f"publisher {describe(source)} took the key over from {describe(owner)} (silent {silent:.3f} s)"

    def owner(self, key: str) -> Source | None:
        entry = self._owners.get(key)
        return entry[0] if entry else None
