"""Tests for the sim's and the encoder's pure parts: Plant, the sim's command intake, MeasuredEncoder.

The sim's intake is driven through a stand-in for ``common.runtime.node.Node`` that records publications and
rejections, so no Zenoh session is needed.
"""

import collections
import math
import time
from pathlib import Path

import numpy as np
import pytest

from common.wire import messages as msg
from common.actuator import PT1
from common.wire.keys import Keys
from common.clarke import JointLayout, residual
from common.wire.config import load_config, parse_config
from services.encoder import RESIDUAL_TOL_M, MeasuredEncoder
from services.sim import Plant, Sim, on_time

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load_config(ROOT / "deploy" / "demo.toml")
LAYOUT = JointLayout.symmetric(5, 0.01)


# ---------------------------------------------------------------- Plant

def test_plant_starts_at_the_configured_start_on_the_manifold():
    raw = {k: dict(v) for k, v in CONFIG.raw.items()}
    raw["segments"] = {"1": {"start": [2e-3, -1e-3]}}
    cfg = parse_config(raw)
    plant = Plant.from_config(cfg)
    assert len(plant.slices) == 4 and plant.command_seq == [-1] * 4 and plant.x.shape == (20,)
    np.testing.assert_allclose(plant.state(0), np.zeros(5))
    np.testing.assert_allclose(plant.state(1), cfg.segments[1].layout().decode([2e-3, -1e-3]))
    np.testing.assert_allclose(plant.commands[1], plant.state(1))


def test_plant_steps_every_segment_as_a_pt1():
    plant = Plant.from_config(CONFIG)
    q = LAYOUT.decode([5e-3, 2e-3])
    ref = PT1(CONFIG.sim.tau, CONFIG.sim.dt, np.zeros(5))
    plant.command(2, q, 0)
    for _ in range(30):
        plant.step()
        ref.step(q)
    np.testing.assert_allclose(plant.state(2), ref.x, rtol=0, atol=1e-18)
    np.testing.assert_array_equal(plant.state(0), np.zeros(5))
    assert plant.command_seq[2] == 0


def test_measurement_noise_is_bounded_seeded_and_zero_mean():
    a, b = Plant.from_config(CONFIG), Plant.from_config(CONFIG)
    other = Plant.from_config(CONFIG.with_values(sim={"seed": 8}))
    samples = np.array([a.measure() for _ in range(2000)])  # (2000, K n): true state is 0
    np.testing.assert_array_equal(samples[0], np.array(b.measure()))
    assert not np.array_equal(samples[0], np.array(other.measure()))
    amp = CONFIG.sim.noise
    assert np.all(np.abs(samples) <= amp)
    assert np.abs(samples.mean()) < amp / 20
    assert samples.std() == pytest.approx(amp / np.sqrt(3), rel=0.05)


def test_noise_free_plant_measures_exactly():
    plant = Plant.from_config(CONFIG.with_values(sim={"noise": 0.0}))
    plant.command(0, LAYOUT.decode([1e-3, 0.0]), 0)
    plant.step()
    np.testing.assert_array_equal(plant.measure(), plant.x)


def test_measurement_noise_is_drawn_in_segment_order_as_one_bank_per_segment_would():
    """The concatenated bank measures what one noise draw per segment, in segment order, gives."""
    plant = Plant.from_config(CONFIG)
    rng = np.random.default_rng(CONFIG.sim.seed)
    per_segment = np.concatenate([plant.state(k) + rng.uniform(-1.0, 1.0, 5) * CONFIG.sim.noise for k in range(4)])
    np.testing.assert_array_equal(plant.measure(), per_segment)


# ---------------------------------------------------------------- the sim's command intake

class FakeNode:
    """Just enough of common.runtime.node.Node for Sim's intake and stepping."""

    def __init__(self):
        self.keys = Keys("demo")
        self.rejected: list[tuple[str, str]] = []
        self.published: dict[str, list[bytes]] = {}
        self.detail: dict = {}
        self.sim_time = 0.0
        self.missed = 0
        self.running = True

        class Rate:
            def mark(self):
                pass
        self.rate = Rate()

    def publisher(self, key, msg_type, **kw):
        node = self

        class Pub:
            def put(self, m):
                payload = msg.encode(m)
                node.published.setdefault(key, []).append(payload)
                return payload

            def put_raw(self, payload):
                node.published.setdefault(key, []).append(payload)
        return Pub()

    def subscribe(self, *a, **kw):
        class Inp:
            received_at = 0.0
        return Inp()

    def spin(self, timeout=None, wait_on=None, precise=False):
        return 0

    def expect_wait(self, timeout):
        pass

    def poll(self):
        return 0

    def ready(self):
        pass

    def reject(self, key, reason, input_seq=-1):
        self.rejected.append((key, reason))


    def log(self, text):
        pass

    def publish_status(self):
        pass


Event = collections.namedtuple("Event", "order tag key payload at")
"""A command as it reaches the sim's input: key, raw payload, arrival time (perf_counter, s)."""


def command_event(k, seq, q, order=0, at=1.0):
    payload = q if isinstance(q, bytes) else msg.encode(msg.Joints(seq=seq, t=seq * 0.01, q=tuple(q)))
    return Event(order, "command", Keys("demo").joints_command(k), payload, at)


def take_commands(sim, events, deadline=math.inf):
    """What the sim's input does with arriving commands: decode (invalid ones rejected) and hand
    each, with its arrival time, to ``Sim.on_command`` against ``deadline``."""
    sim.deadline = deadline
    for ev in events:
        try:
            joints = msg.decode(msg.Joints, ev.payload)
        except msg.MessageError as e:
            sim.node.reject(ev.key, str(e))
            continue
        sim.commands.received_at = ev.at
        sim.on_command(joints, ev.key)
    sim.deadline = math.inf


@pytest.fixture
def sim():
    return Sim(FakeNode(), CONFIG, lockstep=True)


def test_publish_tick_publishes_measured_joints_then_the_clock(sim):
    sim.publish_tick()
    pub = sim.node.published
    keys = sim.node.keys
    for k in range(4):
        (payload,) = pub[keys.joints_measured(k)]
        j = msg.decode(msg.Joints, payload)
        assert j.seq == 0 and j.t == 0.0 and len(j.q) == 5
    (tick,) = pub[keys.clock]
    tick = msg.decode(msg.Tick, tick)
    assert tick.seq == 0 and tick.dt == 0.01 and tick.lockstep is True


def test_a_complete_tick_of_valid_commands_steps(sim):
    sim.publish_tick()
    q = LAYOUT.decode([1e-3, -2e-3])
    take_commands(sim, [command_event(k, 0, q, order=k) for k in range(4)])
    assert sim.commands_complete() and sim.node.rejected == []
    sim.step()
    assert sim.tick == 1
    np.testing.assert_allclose(sim.plant.state(3), q * (1 - np.exp(-0.01 / 0.2)))


@pytest.mark.parametrize("make,expected", [
    (lambda: command_event(0, 0, b"\x00garbage"), "not msgpack"),
    (lambda: command_event(0, 0, msgpack_with(v=2)), "version"),
    (lambda: command_event(0, 0, [0.0, float("nan"), 0.0, 0.0, 0.0]), "finite"),
    (lambda: command_event(0, 0, [0.0, 0.0, 0.0, 0.0]), "expected 5 joint values, got 4"),
    (lambda: command_event(0, 0, [1e-3, 1e-3, 1e-3, 1e-3, 1e-3]), "off the manifold"),
    (lambda: command_event(0, 5, LAYOUT.decode([1e-3, 0.0])), "future tick 5"),
    (lambda: Event(0, "command", "clarke/demo/seg/9/joints/command",
                   msg.encode(msg.Joints(seq=0, t=0.0, q=(0.0,) * 5)), 1.0), "no segment 9"),
])
def test_bad_commands_are_rejected_and_not_applied(sim, make, expected):
    sim.publish_tick()
    before = [c.copy() for c in sim.plant.commands]
    take_commands(sim, [make()])
    assert len(sim.node.rejected) == 1 and expected in sim.node.rejected[0][1], sim.node.rejected
    for b, c in zip(before, sim.plant.commands):
        np.testing.assert_array_equal(b, c)
    assert sim.plant.command_seq == [-1] * 4 and not sim.commands_complete()


def msgpack_with(**fields):
    import msgpack
    w = msg.Joints(seq=0, t=0.0, q=(0.0,) * 5).to_wire()
    return msgpack.packb({**w, **fields})


def test_duplicate_and_stale_commands_are_ignored_silently(sim):
    sim.publish_tick()
    q1, q2 = LAYOUT.decode([1e-3, 0.0]), LAYOUT.decode([2e-3, 0.0])
    take_commands(sim, [command_event(k, 0, q1) for k in range(4)])
    sim.step()
    sim.publish_tick()
    take_commands(sim, [command_event(0, 1, q2), command_event(0, 0, q1), command_event(0, 1, q1)])
    np.testing.assert_array_equal(sim.plant.commands[0], q2)
    assert sim.node.rejected == []


def test_lockstep_latency_is_recorded_per_complete_tick(sim):
    sim.publish_tick()
    q = LAYOUT.decode([1e-3, 0.0])
    t0 = sim._published_at
    take_commands(sim, [command_event(k, 0, q, at=t0 + 0.001 * (k + 1)) for k in range(4)])
    assert sim.latencies.n == 1 and sim.latencies.max_s == pytest.approx(0.004)
    sim.latency_detail()
    assert sim.node.detail["latency_ms"]["p50"] == pytest.approx(4.0) and sim.node.detail["latency_ms"]["n"] == 1


def test_realtime_deadline_misses_are_counted_per_segment():
    s = Sim(FakeNode(), CONFIG, lockstep=False)
    s.publish_tick()
    q = LAYOUT.decode([1e-3, 0.0])
    take_commands(s, [command_event(k, 0, q) for k in (0, 1, 2)])
    s.account_misses()
    assert s.node.missed == 1
    s.step()
    s.account_misses()
    assert s.node.missed == 5


@pytest.mark.parametrize("arrival,deadline,expected", [
    (9.99, 10.0, True), (10.0, 10.0, True), (10.0 + 1e-6, 10.0, False), (0.0, 10.0, True),
])
def test_on_time_is_decided_by_arrival_not_by_drain(arrival, deadline, expected):
    assert on_time(arrival, deadline) is expected


def test_realtime_a_late_command_in_an_on_time_batch_is_a_miss_applied_next_tick():
    s = Sim(FakeNode(), CONFIG, lockstep=False)
    s.publish_tick()
    held = s.plant.commands[3].copy()
    q = LAYOUT.decode([1e-3, 0.0])
    deadline = 10.0
    take_commands(s, [command_event(k, 0, q, at=deadline - 1e-3) for k in range(3)]
                  + [command_event(3, 0, q, at=deadline + 1e-4)], deadline)  # one batch
    s.account_misses()
    assert s.node.missed == 1 and s.plant.command_seq == [0, 0, 0, -1]
    s.step()
    np.testing.assert_array_equal(s.plant.applied[3], held)  # tick 0 applied the held command
    # tick 1: the late command is the newest one for segment 3, which still misses tick 1
    late, s._late = s._late, []
    for joints_, key, at in late:
        s.take_command(joints_, key, at)
    deadline += s.dt
    take_commands(s, [command_event(k, 1, q, at=deadline - 1e-3) for k in range(3)], deadline)
    s.account_misses()
    assert s.node.missed == 2 and s.plant.command_seq == [1, 1, 1, 0]
    s.step()
    np.testing.assert_array_equal(s.plant.applied[3], q)
    assert s.resumes == 0 and s.node.rejected == []


def test_run_realtime_counts_late_arrivals_as_missed():
    """The real loop (wall time, 3 ticks of 0.25 s, long enough that a loaded machine does not
    make it skip one) with a scripted input: on tick 1 segment 3's command is in the batch but
    stamped after the deadline."""
    node = FakeNode()
    s = Sim(node, CONFIG.with_values(sim={"dt": 0.25, "warmup_ticks": 0}), lockstep=False, max_ticks=3)
    q = LAYOUT.decode([1e-3, 0.0])
    served, applied_seq = set(), []

    def spin(timeout=0.1, wait_on=None, precise=False):
        if s.tick in served:
            time.sleep(timeout or 0.0)
            return 0
        served.add(s.tick)
        now = time.perf_counter()
        deadline = s.deadline
        take_commands(s, [command_event(k, s.tick, q, order=k, at=now + (1.0 if (s.tick, k) == (1, 3) else 0.0))
                          for k in range(4)], deadline)
        s.deadline = deadline
        return 4
    node.spin = spin
    node.poll = lambda: spin(0.0)  # what arrived while the loop was late is taken at once
    step = s.step
    s.step = lambda: (step(), applied_seq.append(s.plant.command_seq[3]))
    s.run_realtime()
    assert s.tick == 3 and node.missed == 1, (s.tick, node.missed)
    # segment 3 applied tick 0's command at tick 0, still tick 0's at tick 1 (the late one not yet
    # in), then tick 2's (the late tick-1 command was superseded within tick 2's batch)
    assert applied_seq == [0, 0, 2]


def test_warm_up_ticks_are_never_closer_than_dt_after_a_slow_handshake_or_a_slow_tick(monkeypatch):
    """The handshake's warm-up steps a tick dt after the previous one at the earliest: tick 0
    answered 0.3 s after it went out (a slow start) and tick 3 answered 3 dt late must not be
    followed by ticks in a burst, which the trajectory generator would read as a sim catching up.
    Checked on the times the sim sleeps until (its schedule), with room for a loaded machine."""
    dt = 0.05
    node = FakeNode()
    s = Sim(node, CONFIG.with_values(sim={"dt": dt, "warmup_ticks": 6}), lockstep=False)
    q = LAYOUT.decode([1e-3, 0.0])
    real_sleep, steps_due = time.sleep, []
    monkeypatch.setattr(time, "sleep", lambda sec: (steps_due.append(time.perf_counter() + sec), real_sleep(sec)))
    answer_at = {0: time.perf_counter() + 0.3, 3: None}

    def spin(timeout=0.1, wait_on=None, precise=False):
        tick, now = s.tick, time.perf_counter()
        if tick == 3 and answer_at[3] is None:
            answer_at[3] = now + 3 * dt
        if now < answer_at.get(tick, now):
            real_sleep(min(timeout, answer_at[tick] - now))
            return 0
        take_commands(s, [command_event(k, tick, q, at=now) for k in range(4)])
        return 4
    node.spin = spin
    assert s.handshake() and s.tick == 6 and len(steps_due) == 6
    gaps = [b - a for a, b in zip(steps_due, steps_due[1:])]
    assert min(gaps) >= 0.5 * dt, gaps  # the code before stepped ticks 1-5 0.3 ms apart
    assert steps_due[0] >= answer_at[0] + dt and gaps[2] >= 3 * dt, gaps  # the slow answers themselves


def test_realtime_a_backlog_replayed_after_a_hold_expires_and_the_resume_is_rate_limited():
    """A link cut, healed: the held segments' controllers answer the buffered measurements with
    commands for the 100 ticks of the cut, delivered in seq order, 50 per tick (consecutive seqs,
    so no seq gap shows a hold), then fresh ones. Applied, the backlog would replay 8 mm of motion
    in two ticks. It is outdated and ignored; the first fresh command ends the hold with the rate
    limiter, so no applied step exceeds the limiter's hand-over (``catch_m``)."""
    s = Sim(FakeNode(), CONFIG, lockstep=False)

    def q(seq):  # 0.08 mm/tick along the manifold up to tick 111, then at rest
        return LAYOUT.decode([8e-5 * min(seq, 111), 0.0])

    def tick(seqs):
        s.publish_tick()
        take_commands(s, [command_event(k, seq, q(seq)) for seq in seqs for k in range(4)])
        s.account_misses()
        s.step()

    for j in range(10):
        tick([j])
    for _ in range(100):
        tick([])  # ticks 10..109, the cut: the sim holds tick 9's command
    tick(range(10, 60))  # tick 110, healed: the backlog ...
    tick([*range(60, 110), 111])  # tick 111: ... and the first fresh command
    while s.tick < 400:
        tick([s.tick])
    assert s.expired_ignored >= 4 * 90 and s.resumes == 4, (s.expired_ignored, s.resumes)
    assert s.max_applied_step <= s.limiters[0].catch_m + 1e-12, s.max_applied_step
    np.testing.assert_allclose(s.plant.applied[0], q(111), atol=1e-15)

# ---------------------------------------------------------------- MeasuredEncoder

def joints(seq, q):
    return msg.Joints(seq=seq, t=seq * 0.01, stamp_ns=123, q=tuple(float(x) for x in q))


def encoded(out):
    """The ``measured`` message an encoder Outcome publishes, or its one reject reason (a str)."""
    if out.rejects:
        assert not out.publish and len(out.rejects) == 1
        return out.rejects[0][0]
    ((name, m, extra),) = out.publish
    assert name == "measured" and extra is None
    return m


def test_encoder_encodes_and_keeps_the_header():
    enc = MeasuredEncoder(LAYOUT)
    out = encoded(enc.step(joints(3, LAYOUT.decode([1e-3, -2e-3]))))
    assert isinstance(out, msg.Clarke)
    assert (out.seq, out.t, out.stamp_ns) == (3, 0.03, 123)
    np.testing.assert_allclose(out.rho, [1e-3, -2e-3], atol=1e-18)


def test_encoder_projects_measurement_noise():
    rng = np.random.default_rng(11)
    enc = MeasuredEncoder(LAYOUT)
    rho = np.array([4e-3, 1e-3])
    errs = []
    for seq in range(500):
        q = LAYOUT.decode(rho) + rng.uniform(-1e-4, 1e-4, 5)
        errs.append(np.asarray(encoded(enc.step(joints(seq, q))).rho) - rho)
    errs = np.array(errs)
    # per Clarke coordinate: amplitude * sqrt(2/(3n)) (UniformNoise docstring)
    assert errs.std(axis=0) == pytest.approx([1e-4 * np.sqrt(2 / 15)] * 2, rel=0.1)


@pytest.mark.parametrize("q,expected", [
    ([0.0] * 4, "expected 5 joint values, got 4"),
    ([2e-3] * 5, "off the manifold"),
    ([float("nan")] + [0.0] * 4, "off the manifold"),  # never decoded from the wire; rejected anyway
])
def test_encoder_rejects_wrong_length_and_off_manifold(q, expected):
    enc = MeasuredEncoder(LAYOUT)
    out = encoded(enc.step(joints(1, q)))
    assert isinstance(out, str) and expected in out


def test_encoder_tolerates_noise_but_not_ten_times_more():
    enc = MeasuredEncoder(LAYOUT)
    noisy = np.array([1e-4, -1e-4, 1e-4, -1e-4, 1e-4])  # worst-case Table I noise
    assert float(residual(noisy, LAYOUT)) < RESIDUAL_TOL_M
    assert isinstance(encoded(enc.step(joints(1, noisy))), msg.Clarke)
    assert isinstance(encoded(enc.step(joints(2, 20 * noisy))), str)


def test_encoder_rejects_older_seq_but_reencodes_a_resent_tick():
    enc = MeasuredEncoder(LAYOUT)
    q = LAYOUT.decode([1e-3, 0.0])
    assert isinstance(encoded(enc.step(joints(5, q))), msg.Clarke)
    assert isinstance(encoded(enc.step(joints(5, q))), msg.Clarke), "a lockstep re-send is encoded again"
    assert "older" in encoded(enc.step(joints(4, q)))


def test_encoder_with_an_arbitrary_layout():
    layout = JointLayout([0.1, 1.9, 3.0, 4.4], [0.010, 0.012, 0.009, 0.011])
    enc = MeasuredEncoder(layout)
    out = encoded(enc.step(joints(0, layout.decode([2e-3, 3e-3]))))
    np.testing.assert_allclose(out.rho, [2e-3, 3e-3], atol=1e-17)


def test_realtime_a_late_command_is_timed_from_its_ticks_publication():
    """A command after its deadline is kept in ``late_commands``: its tick, segment, the ms from the
    tick's publication to its arrival and the ms of that until the controller stamped it."""
    s = Sim(FakeNode(), CONFIG, lockstep=False)
    s.publish_tick()
    stamp_ns, published_at = s._tick_stamps[0]
    q = LAYOUT.decode([1e-3, 0.0])
    late = msg.encode(msg.Joints(seq=0, t=0.0, stamp_ns=stamp_ns + 4_000_000, q=tuple(q)))
    deadline = published_at + s.dt
    take_commands(s, [command_event(k, 0, q, at=deadline - 1e-3) for k in range(3)]
                  + [Event(0, "command", Keys("demo").joints_command(3), late, published_at + 0.015)], deadline)
    assert len(s.late_commands) == 1
    tick, k, arrival_ms, stamped_ms = s.late_commands[0]
    assert (tick, k) == (0, 3)
    assert arrival_ms == pytest.approx(15.0, abs=1e-3) and stamped_ms == pytest.approx(4.0, abs=1e-3)
    s.update_detail()
    assert s.node.detail["late_commands"] == s.late_commands


def test_lockstep_keeps_no_tick_stamps():
    s = Sim(FakeNode(), CONFIG, lockstep=True)
    for _ in range(3):
        s.publish_tick()
    assert s._tick_stamps == {} and s.late_commands == []


def test_realtime_an_unstamped_late_command_has_no_split():
    s = Sim(FakeNode(), CONFIG, lockstep=False)
    s.publish_tick()
    _, published_at = s._tick_stamps[0]
    q = LAYOUT.decode([1e-3, 0.0])
    take_commands(s, [command_event(0, 0, q, at=published_at + 0.02)], published_at + s.dt)
    assert s.late_commands == [[0, 0, 20.0, None]]
