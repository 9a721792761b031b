"""The runtime's inputs and loop (common.runtime.node, common.runtime.inputs) on one real Zenoh
session (peer, no router, nothing leaves the process): typed handlers, subscription order, bounded
ring channels, waits that end at their deadline or on stop, rejects of invalid payloads."""

from __future__ import annotations

import threading
import time

import pytest

from common.runtime.inputs import concrete_key
from common.runtime.node import STATUS_HZ_RANGE, Node, status_rate_hz
from common.runtime.owners import ANONYMOUS, HOLD_S, MAX_KEYS, KeyOwners
from common.wire import messages as msg
from common.wire.config import BusSettings


@pytest.fixture
def node():
    with Node("test", BusSettings(mode="peer", connect=(), robot="unit"), handle_signals=False,
              watch_peers=False) as n:
        yield n


def put(node: Node, key: str, payload: bytes) -> None:
    node.session.put(key, payload)


def settle(node: Node, until, timeout: float = 5.0) -> None:
    """Spin until ``until()`` holds (local delivery is immediate, but bounded anyway)."""
    deadline = time.monotonic() + timeout
    while not until() and time.monotonic() < deadline:
        node.spin(0.05)
    assert until()


def test_handler_gets_decoded_messages_and_invalid_payloads_are_rejected(node):
    got = []
    node.subscribe("unit/a", msg.Clarke, lambda m, key: got.append((key, m)))
    put(node, "unit/a", msg.encode(msg.Clarke(seq=3, t=0.03, rho=(0.001, -0.002))))
    put(node, "unit/a", b"\x93\x01\x02")  # msgpack, but not a map
    settle(node, lambda: got and node.rejected == 1)
    assert got == [("unit/a", msg.Clarke(seq=3, t=0.03, rho=(0.001, -0.002)))]
    assert "expected a msgpack map" in node.detail.get("last_error", "") or node.rejected == 1


def test_inputs_are_drained_in_subscription_order(node):
    order = []
    node.subscribe("unit/first", msg.Tick, lambda m, key: order.append("first"))
    node.subscribe("unit/second", msg.Tick, lambda m, key: order.append("second"))
    put(node, "unit/second", msg.encode(msg.Tick(seq=1, t=0.0, dt=0.01)))
    put(node, "unit/first", msg.encode(msg.Tick(seq=1, t=0.0, dt=0.01)))
    settle(node, lambda: len(order) == 2)
    assert order == ["first", "second"]


def test_one_poll_marks_every_input_seen_until_its_start(node):
    """The owner rule counts a publisher's silence up to ``seen_until``: after a node's poll it is
    the same instant for every input, no later than any sample that poll took."""
    taken = []
    first = node.subscribe("unit/first", msg.Tick, lambda m, key: taken.append(first.received_at))
    second = node.subscribe("unit/second", msg.Tick, lambda m, key: taken.append(second.received_at))
    put(node, "unit/second", msg.encode(msg.Tick(seq=1, t=0.0, dt=0.01)))
    before = time.perf_counter()
    assert node.poll() == 1
    assert before <= first.seen_until == second.seen_until <= min(taken)


def test_an_input_keeps_only_the_newest_depth_samples(node):
    seqs = []
    node.subscribe("unit/flood", msg.Tick, lambda m, key: seqs.append(m.seq), depth=4)
    for s in range(10):
        put(node, "unit/flood", msg.encode(msg.Tick(seq=s, t=0.0, dt=0.01)))
    node.poll()
    assert seqs == [6, 7, 8, 9]


def test_spin_waits_for_its_deadline_and_stop_ends_a_wait(node):
    node.subscribe("unit/quiet", msg.Tick, lambda m, key: None)
    t0 = time.monotonic()
    assert node.spin(0.05) == 0
    assert time.monotonic() - t0 >= 0.045  # it waited (the wake came at the deadline)
    threading.Timer(0.05, node.stop).start()
    assert node.spin(None) == 0  # no deadline: only stop() ends it
    assert not node.running


def test_a_precise_wait_armed_ahead_ends_at_its_deadline():
    """The sim arms its next tick's wait in the slack of a tick (``expect_wait``), and the wait itself
    then does not wake the heartbeat thread again: it must still end at its deadline, whether that is
    earlier than the thread's own wake (here its next heartbeat, 5 s away) or later than a wake armed
    before (a wait that data ended early)."""
    with Node("test", BusSettings(mode="peer", connect=(), robot="unit"), handle_signals=False,
              watch_peers=False, status_hz=0.2) as node:
        node.subscribe("unit/quiet", msg.Tick, lambda m, key: None)
        for ahead in (0.1, 0.3):
            node.expect_wait(ahead)
            t0 = time.monotonic()
            assert node.spin(ahead, precise=True) == 0
            waited = time.monotonic() - t0
            assert ahead - 0.005 <= waited < 2.0, (ahead, waited)  # not at the heartbeat 5 s away
        put(node, "unit/quiet", msg.encode(msg.Tick(seq=1, t=0.0, dt=0.01)))
        time.sleep(0.05)  # delivered: the next wait ends at once, its armed wake is left behind
        assert node.spin(0.05, precise=True) == 1
        node.expect_wait(0.4)
        t0 = time.monotonic()
        assert node.spin(0.4, precise=True) == 0
        waited = time.monotonic() - t0
        assert 0.395 <= waited < 2.0, waited  # neither at the wake left behind nor at the heartbeat


def test_wake_samples_never_reach_a_handler_and_keys_match(node):
    got = []
    inp = node.subscribe("unit/seg/*/cmd", msg.Tick, lambda m, key: got.append(key))
    assert concrete_key("unit/seg/*/cmd") == "unit/seg/_/cmd"
    inp.wake()
    put(node, "unit/seg/2/cmd", msg.encode(msg.Tick(seq=0, t=0.0, dt=0.01)))
    settle(node, lambda: got)
    assert got == ["unit/seg/2/cmd"] and node.rejected == 0


def test_injected_payloads_come_first(node):
    got = []
    inp = node.subscribe("unit/latched", msg.Tick, lambda m, key: got.append(m.seq))
    put(node, "unit/latched", msg.encode(msg.Tick(seq=2, t=0.0, dt=0.01)))
    inp.inject("unit/latched", msg.encode(msg.Tick(seq=1, t=0.0, dt=0.01)))
    settle(node, lambda: len(got) == 2)
    assert got == [1, 2]


# ---------------------------------------------------------------- one publisher per key

def test_key_owners_first_publisher_owns_until_silent_for_the_hold():
    owners = KeyOwners(hold_s=0.5)
    a, b = ("zid-a", 1), ("zid-b", 7)
    assert owners.admit("k", a, 10.0) == (True, None)
    ok, why = owners.admit("k", b, 10.3)
    assert not ok and "second publisher zid-b/7" in why and "belongs to zid-a/1" in why
    assert owners.admit("k", a, 10.6) == (True, None)  # the owner's own samples keep it live
    assert owners.admit("other", b, 10.6) == (True, None)  # ownership is per concrete key
    ok, note = owners.admit("k", ANONYMOUS, 11.2)  # the owner silent for 0.6 s: taken over
    assert ok and "anonymous took the key over from zid-a/1" in note
    assert owners.owner("k") == ANONYMOUS and not owners.admit("k", a, 11.3)[0]


def test_key_owners_count_the_silence_only_up_to_what_the_receiver_has_seen():
    owners = KeyOwners(hold_s=0.5)
    a = ("zid-a", 1)
    assert owners.admit("k", a, 10.0, seen_until=9.9) == (True, None)
    # the receiver stalled from 10.05 to 11.0: a foreign sample at the head of its backlog is not
    # evidence that the owner fell silent (its samples of the stall may be right behind)
    assert not owners.admit("k", ANONYMOUS, 11.0, seen_until=10.05)[0]
    assert owners.admit("k", a, 11.0, seen_until=10.05) == (True, None)
    # having looked, and seen nothing of the owner, for the hold: a take-over
    ok, note = owners.admit("k", ANONYMOUS, 11.6, seen_until=11.55)
    assert ok and "took the key over" in note


def test_key_owners_forget_the_longest_silent_keys_first():
    owners = KeyOwners(hold_s=1.0)
    for i in range(MAX_KEYS + 10):
        owners.admit(f"k/{i}", ("z", 1), float(i))
    assert owners.owner("k/0") is None and owners.owner(f"k/{MAX_KEYS + 9}") == ("z", 1)


def test_a_second_live_publisher_is_rejected_and_counted_then_takes_over_once_the_owner_is_silent():
    settings = BusSettings(mode="peer", connect=(), robot="unit")
    with Node("test", settings, handle_signals=False, watch_peers=False) as node:
        got, shared = [], []
        node.subscribe("unit/stream", msg.Clarke, lambda m, key: got.append(m.seq))
        goal = node.keys.goal(0)  # a shared kind (common.wire.keys.SHARED_KINDS)
        node.subscribe(goal, msg.Clarke, lambda m, key: shared.append(m.seq))
        owner = node.publisher("unit/stream", msg.Clarke)
        owner.put(msg.Clarke(seq=1, rho=(0.0, 0.0)))
        settle(node, lambda: got == [1])
        forged = msg.encode(msg.Clarke(seq=2 ** 40, rho=(0.0, 0.0)))  # an absurd seq, anonymous
        put(node, "unit/stream", forged)
        owner.put(msg.Clarke(seq=2, rho=(0.0, 0.0)))
        settle(node, lambda: got == [1, 2] and node.rejected == 1)
        assert node.detail["foreign"] == {"unit/stream": 1}
        assert "second publisher anonymous" in node._last_error
        spin_for(node, HOLD_S + 0.1)  # the owner silent, as the node sees, for longer than the hold: the next one takes over
        put(node, "unit/stream", msg.encode(msg.Clarke(seq=0, rho=(0.0, 0.0))))
        settle(node, lambda: got == [1, 2, 0])
        owner.put(msg.Clarke(seq=3, rho=(0.0, 0.0)))  # now the first publisher is the second one
        settle(node, lambda: node.rejected == 2)
        assert got == [1, 2, 0]
        # a shared key takes every publisher
        node.publisher(goal, msg.Clarke).put(msg.Clarke(seq=1, rho=(0.0, 0.0)))
        put(node, goal, msg.encode(msg.Clarke(seq=2, rho=(0.0, 0.0))))
        settle(node, lambda: shared == [1, 2])


def test_a_stalled_node_taking_its_backlog_keeps_the_owner_of_a_key():
    """A node that did not look for longer than the hold (a stopped or starved process) and then
    takes a backlog that starts with a foreign sample: the owner keeps the key (before, the foreign
    sample took it over and every later sample of the owner was rejected as foreign)."""
    settings = BusSettings(mode="peer", connect=(), robot="unit")
    with Node("test", settings, handle_signals=False, watch_peers=False) as node:
        got = []
        node.subscribe("unit/stream", msg.Clarke, lambda m, key: got.append(m.seq))
        owner = node.publisher("unit/stream", msg.Clarke)
        owner.put(msg.Clarke(seq=1, rho=(0.0, 0.0)))
        settle(node, lambda: got == [1])
        time.sleep(HOLD_S + 0.2)  # the node stalls (it does not spin) for longer than the hold ...
        put(node, "unit/stream", msg.encode(msg.Clarke(seq=2 ** 40, rho=(0.0, 0.0))))  # ... while a foreign
        owner.put(msg.Clarke(seq=2, rho=(0.0, 0.0)))                                   # and the owner publish
        owner.put(msg.Clarke(seq=3, rho=(0.0, 0.0)))
        settle(node, lambda: got == [1, 2, 3] and node.rejected == 1)
        assert node.detail["foreign"] == {"unit/stream": 1}


def spin_for(node: Node, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        node.spin(0.02)


def test_an_input_dropped_from_its_own_handler_receives_nothing_more(node):
    got = []

    def once(m, key):
        got.append(m.seq)
        node.unsubscribe(inp)

    inp = node.subscribe("unit/once", msg.Clarke, once)
    node.subscribe("unit/trigger", msg.Clarke, lambda m, key: None, trigger=True)
    for seq in (1, 2, 3):
        put(node, "unit/once", msg.encode(msg.Clarke(seq=seq, rho=(0.0, 0.0))))
    settle(node, lambda: got == [1])
    put(node, "unit/once", msg.encode(msg.Clarke(seq=4, rho=(0.0, 0.0))))
    node.spin(0.1)
    assert got == [1] and inp.closed
    with pytest.raises(ValueError, match="trigger"):
        node.unsubscribe(node._trigger)


def start_and_stop(script: str, *args: str, ready: str = "ready", then: str | None = None,
                   timeout: float = 10.0) -> tuple[int | None, float, str]:
    """Run ``python -c script args`` in the checkout; once a line of its output contains ``ready``,
    SIGTERM it (the next line must then be ``then``, if given) and wait up to ``timeout`` s. Returns
    its exit code (None: still running, then killed), the seconds from the signal to the exit, and
    the rest of its output (stderr included)."""
    import signal
    import subprocess
    import sys
    from pathlib import Path
    p = subprocess.Popen([sys.executable, "-c", script, *args], cwd=Path(__file__).resolve().parents[1],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert ready in p.stdout.readline()
        sent = time.monotonic()
        p.send_signal(signal.SIGTERM)
        if then is not None:
            assert p.stdout.readline().strip() == then
        try:
            code = p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            code = None
        took = time.monotonic() - sent
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        rest = p.stdout.read()
        p.stdout.close()
    return code, took, rest


HANGING_STOP = """
import sys, time
from common.runtime.node import Node
from common.wire.config import BusSettings
with Node("test", BusSettings(mode="peer", connect=(), robot="unit"), watch_peers=False,
          stop_deadline_s={deadline}) as node:
    print("ready", flush=True)
    node.stop_event.wait()
    print("stopping", flush=True)
    time.sleep(60)  # a stop path that hangs (as an undeclare waiting on a Zenoh callback once did)
print("not reached", flush=True)
"""


@pytest.mark.parametrize("deadline", [0.5, None])
def test_a_stop_that_hangs_ends_in_exit_0_at_the_deadline(deadline):
    """SIGTERM, then a stop path that never returns: the process exits 0 ``stop_deadline_s`` after
    the signal (``None``: no deadline, it is still running 3 s later, when the test kills it)."""
    code, took, rest = start_and_stop(HANGING_STOP.format(deadline=deadline), then="stopping",
                                      timeout=deadline + 10.0 if deadline else 3.0)
    if deadline is None:
        assert code is None, (code, rest)
    else:
        assert code == 0 and took >= deadline, (code, took, rest)
        assert "the stop did not finish in time" in rest and "not reached" not in rest, rest


NATIVE_HANG = """
import ctypes
from common.runtime.node import Node
from common.wire.config import BusSettings
libc = ctypes.CDLL(None)  # a CDLL call releases the GIL, like a Zenoh call waiting in Rust
mutex = ctypes.create_string_buffer(64)  # zeroed: a default (non-recursive) pthread mutex
with Node("test", BusSettings(mode="peer", connect=(), robot="unit"), watch_peers=False,
          stop_deadline_s=0.5) as node:
    libc.pthread_mutex_lock(mutex)
    print("ready", flush=True)
    libc.pthread_mutex_lock(mutex)  # never returns: the node's signal handler never runs
print("not reached", flush=True)
"""


def test_a_signal_that_finds_the_main_thread_blocked_in_native_code_still_ends_in_exit_0():
    """The main thread is blocked for good inside a native call when SIGTERM comes, so no Python
    handler can run: the deadline hears the signal through the wakeup fd, exits 0 at the deadline
    and writes where each thread was (the blocked line of the script)."""
    code, took, rest = start_and_stop(NATIVE_HANG)
    assert code == 0 and 0.5 <= took < 5.0, (code, took, rest)
    assert "the stop did not finish in time" in rest and 'File "<string>", line 11 in <module>' in rest, rest


CLOSED_THEN_SIGNALLED = """
import signal, time
from common.runtime.node import Node
from common.wire.config import BusSettings
with Node("test", BusSettings(mode="peer", connect=(), robot="unit"), watch_peers=False,
          stop_deadline_s=0.3) as node:
    pass
print("wakeup fd", signal.set_wakeup_fd(-1), flush=True)
signal.signal(signal.SIGTERM, lambda *a: print("handled", flush=True))
signal.raise_signal(signal.SIGTERM)
time.sleep(1.0)
print("still running", flush=True)
"""


def test_a_node_closed_without_a_signal_leaves_no_deadline_behind():
    """After a close that no signal asked for, the wakeup fd is restored and a later SIGTERM is the
    process's own business: no deadline ends it."""
    import subprocess
    import sys
    from pathlib import Path
    out = subprocess.run([sys.executable, "-c", CLOSED_THEN_SIGNALLED], cwd=Path(__file__).resolve().parents[1],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and out.stdout.split("\n")[:3] == ["wakeup fd -1", "handled", "still running"], \
        (out.stdout, out.stderr)


CLOSED_OUT_OF_ORDER = """
import os, signal, time
from common.runtime.node import Node
from common.wire.config import BusSettings
settings = BusSettings(mode="peer", connect=(), robot="unit")
first = Node("first", settings, watch_peers=False, stop_deadline_s=0.3)
second = Node("second", settings, watch_peers=False, stop_deadline_s=0.3)
first.close()  # not the newest: the second node's deadline must still hear a signal
print("ready", flush=True)
os.kill(os.getpid(), signal.SIGTERM)
time.sleep(5.0)
print("not reached", flush=True)
"""


def test_closing_an_older_node_leaves_the_newer_nodes_deadline_listening():
    import subprocess
    import sys
    from pathlib import Path
    out = subprocess.run([sys.executable, "-c", CLOSED_OUT_OF_ORDER], cwd=Path(__file__).resolve().parents[1],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "ready" in out.stdout and "not reached" not in out.stdout, (out.stdout, out.stderr)
    assert "the stop did not finish in time" in out.stderr, out.stderr


def test_the_status_rate_is_four_heartbeats_per_timeout_within_the_contract_range():
    assert status_rate_hz(1.0) == 4.0  # the default timeout
    assert status_rate_hz(0.5) == 8.0  # a shorter timeout, more heartbeats: still four per timeout
    assert status_rate_hz(0.1) == STATUS_HZ_RANGE[1] == 10.0  # clipped to the contract's 1-10 Hz
    assert status_rate_hz(60.0) == STATUS_HZ_RANGE[0] == 1.0
