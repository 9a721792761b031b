"""``clarkeflow sim``: the hardware-abstraction layer, a simulated robot that owns the clock.

K segments x n actuators, each a first-order lag (PT1, exact zero-order hold) driven by the joint
command; the measured joint values carry additive uniform noise (seeded). The sim speaks joint
values only, like a real robot driver: a real robot replaces this process and nothing else.

Per tick k (sim time t_k = k dt) it publishes ``joints/measured`` for every segment and the
``clock`` Tick, then applies the commands of tick k and steps to k+1:

- realtime: ticks on wall time every dt. A segment whose command for tick k has not arrived by
  the next tick is a missed deadline (counted, reported on Status); the sim holds its last command.
  A command is on time iff it arrived (``Input.received_at``) by its tick's deadline, whichever batch
  it is drained in; a later one is a miss and is applied, as the newest command, from the next tick on.
- lockstep (``--lockstep``): waits until every segment's command for tick k has arrived, then steps.
  A tick left unanswered for ``[sim] resend_s`` is published again (same values), so services that
  join late catch up. Deterministic for a seed.

Before the first tick it waits until every segment's controller is alive (liveliness).

Faults (README, "Faults and recovery"):

- **Safe hold.** A segment without a fresh command keeps its last command (never extrapolated). A
  hold longer than ``[sim] command_timeout_s`` is reported once on ``@errors`` and in Status
  ``detail["holding"]``; in lockstep the sim then reports whom it waits for (``detail["waiting_for"]``).
- **Rate-limited resume.** When commands come back after a hold of ``[sim] resume_after_s`` or more
  (default 50 ms; shorter misses are scheduling jitter whose jump is no larger than the K_P x noise
  steps of normal operation), the applied
  command moves from the held one to the newest command along the straight line in joint space
  (so it stays on the manifold) with a speed profile bounded by ``[limits] v_max`` and ``a_max``
  (infinity norm over the joints), then passes commands through again.
- **Outdated commands expire.** A command for a tick ``resume_after_s`` or more behind the sim's
  tick is ignored (realtime only; in lockstep no tick passes without its commands). After a link
  cut the network delivers what it buffered in a burst: the controllers answer the backlog of
  measurements with commands for long-gone ticks, in seq order, one tick apart. Applied, they
  would replay the cut's motion within a few ticks, each a small seq gap that looks like no hold
  at all; ignored, the first fresh command ends the hold with a rate-limited resume.
- **Evidence.** Status ``detail`` carries ``max_applied_step_m`` (largest change of any applied joint
  command between ticks), ``max_state_step_m`` (same for the actuator state), ``resumes``,
  ``stale_ignored`` (commands dropped as duplicate or older than the applied one) and
  ``expired_ignored`` (commands dropped as outdated). In realtime, ``detail["steal"]``
  (:class:`~common.runtime.steal.StealWindows`) says how many missed ticks had hypervisor steal
  around them, against the share of all ticks that had: a miss the host caused is told from one
  the chain caused. ``detail["late_commands"]`` says where a late command's time went:
  ``[tick, segment, ms from the tick's publication to the command's arrival, ms of that until the
  controller stamped it (None for an unstamped command)]`` (the rest is its way back to the sim);
  the stamps are wall clocks, so the split holds where the controller runs on the sim's machine.
- **A restarted sim does not resume.** The sim *is* the robot: the actuator state died with the
  process, and starting again from the configured start pose at tick 0 would teleport the robot
  and run the clock backwards under every service's seq checks. A sim started by the launcher as
  a restart (``CLARKEFLOW_RESTART`` > 0) therefore publishes no tick: state ``halted``, the reason
  in ``last_error``; every other service holds (no clock, no measured joints). Restart the run.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence

import numpy as np

from common.wire import messages as msg
from common.actuator import FloatPT1, UniformNoise
from common.runtime.latency import LatencyHistogram
from common.runtime.node import Node, alive_services
from common.runtime.scheduling import Scheduling
from common.runtime.steal import StealClock, StealWindows, stride_for
from common.wire.config import Config
from common.runtime.cli import RESTART_ENV, load, service_parser

COMMAND_RESIDUAL_TOL_M = 1e-9
"""A joint command farther than this (m, Euclidean) from its segment's manifold is rejected."""

MISSED_AT_KEPT = 20
"""Status ``detail["missed_at"]`` lists the [tick, segment] of the first this many missed deadlines
(and ``detail["late_commands"]`` the first this many commands that came after their deadline)."""
TICK_STAMPS_KEPT = 64
"""Realtime: the publication times of this many recent ticks are kept, to time late commands."""
NOISE_BLOCK_TICKS = 64
"""The measurement noise is drawn for this many ticks at once (:meth:`UniformNoise.rows`). The
draw falls on one tick's path to its measured joints: for 20 joints it takes about 33 µs warm
(256 ticks: 130 µs), against 4.5 µs for one tick's draw; 0.6 µs per tick amortised."""


def on_time(arrival: float, deadline: float) -> bool:
    """Realtime: a command counts for its tick iff it arrived (``Input.received_at``, s) by the tick's
    ``deadline`` (same clock); an unknown arrival (0) counts as on time."""
    return not arrival or arrival <= deadline


class Plant:
    """The simulated robot: every segment's actuators as one PT1 bank over the concatenated joint
    vector (segment k at ``slices[k]``, in segment order) and its measurement noise.

    One bank instead of one per segment: the values are the same (the PT1 is element-wise; the
    noise is drawn in segment order either way). The tick's path computes on Python floats (a
    :class:`~common.actuator.FloatPT1`, the noise drawn :data:`NOISE_BLOCK_TICKS` ticks at a time
    by :meth:`~common.actuator.UniformNoise.rows`): on 20 joint values each numpy call would cost
    more than its arithmetic, and the values are bit-identical to the numpy bank's. ``command_q``
    and ``applied_q`` are the newest and the last applied command (m, concatenated lists of
    floats); ``commands``, ``applied``, ``x`` and :meth:`state` are numpy copies for inspection.
    Commands come validated (finite, on the manifold): the actuators step without checking them
    again."""

    def __init__(self, actuators: FloatPT1, noise: UniformNoise, slices: list[slice]) -> None:
        self.actuators, self.slices = actuators, slices
        self._noise = noise.rows(len(actuators.x), NOISE_BLOCK_TICKS)
        self.command_q = list(actuators.x)
        self.command_seq = [-1] * len(slices)
        self.applied_q = list(actuators.x)

    @classmethod
    def from_config(cls, config: Config) -> "Plant":
        rng = np.random.default_rng(config.sim.seed)
        starts = [seg.layout().decode(np.asarray(seg.start, dtype=float)) for seg in config.segments]
        bounds = np.cumsum([0] + [len(x) for x in starts])
        slices = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]
        return cls(FloatPT1(config.sim.tau, config.sim.dt, np.concatenate(starts)),
                   UniformNoise(config.sim.noise, rng), slices)

    @property
    def x(self) -> np.ndarray:
        """The actuator state of every joint (m, concatenated in segment order)."""
        return np.array(self.actuators.x)

    def state(self, k: int) -> np.ndarray:
        """Segment k's actuator state (m)."""
        return np.array(self.actuators.x[self.slices[k]])

    @property
    def commands(self) -> list[np.ndarray]:
        """Each segment's newest command (m)."""
        return [np.array(self.command_q[s]) for s in self.slices]

    @property
    def applied(self) -> list[np.ndarray]:
        """Each segment's last applied command (m)."""
        return [np.array(self.applied_q[s]) for s in self.slices]

    def measure(self) -> list[float]:
        """Noisy measurement of every joint (m, concatenated in segment order)."""
        return [x + e for x, e in zip(self.actuators.x, next(self._noise))]

    def command(self, k: int, q: Sequence[float], seq: int) -> None:
        """Make ``q`` (segment k's n joint values, m) its newest command, for tick ``seq``."""
        s = self.slices[k]
        if len(q) != s.stop - s.start:
            raise ValueError(f"q: expected {s.stop - s.start} joint values for segment {k}, got {len(q)}")
        self.command_q[s] = map(float, q)
        self.command_seq[k] = seq

    def step(self, applied: Sequence[float] | None = None) -> None:
        """Step every actuator with ``applied`` (concatenated; default: the newest commands)."""
        self.applied_q = list(self.command_q if applied is None else applied)
        self.actuators.advance(self.applied_q)


class ResumeLimiter:
    """Moves an applied joint command from a held value to a (moving) target within v_max/a_max.

    The step is taken along ``target - applied`` (a convex combination of two on-manifold joint
    vectors stays on the manifold); its length (infinity norm, m) follows a scalar speed profile
    with ``speed <= min(v_max, sqrt(2 a_max |e|))`` and ``|d speed| <= a_max dt``, starting at rest.
    ``active`` is False once the applied command is within ``catch_m`` of the target (default
    ``10 v_max dt`` = 1 mm for the demo): the controller's K_P = 10 turns the 0.1 mm measurement
    noise into command steps of that size in normal operation, so a noisy target is never met
    exactly and a remaining gap of that size is no larger than what the plant sees anyway.
    """

    def __init__(self, v_max: float, a_max: float, dt: float, catch_m: float | None = None) -> None:
        self.v_max, self.a_max, self.dt = v_max, a_max, dt
        self.catch_m = 10.0 * v_max * dt if catch_m is None else catch_m
        self.speed = 0.0
        self.active = False

    def start(self) -> None:
        self.speed, self.active = 0.0, True

    def follow(self, applied: Sequence[float], target: Sequence[float]) -> list[float]:
        """The next applied command (m, n floats) toward ``target`` (n floats)."""
        e = [b - a for a, b in zip(applied, target)]
        dist = max(map(abs, e))
        cap = min(self.v_max, math.sqrt(2.0 * self.a_max * dist))
        self.speed = min(cap, self.speed + self.a_max * self.dt)
        step = self.speed * self.dt
        if step >= dist or dist <= self.catch_m:
            self.active = False
            return [float(b) for b in target]
        f = step / dist
        return [a + d * f for a, d in zip(applied, e)]


class Sim:
    """The sim's loop: publish a tick, collect commands, step."""

    def __init__(self, node: Node, config: Config, lockstep: bool, max_ticks: int = 0) -> None:
        self.node, self.config, self.lockstep, self.max_ticks = node, config, lockstep, max_ticks
        self.K = config.K
        self.dt = config.sim.dt
        self.plant = Plant.from_config(config)
        self.n = [s.n for s in config.segments]
        keys = node.keys
        self.clock_pub = node.publisher(keys.clock, msg.Tick)
        self.measured_pubs = [node.publisher(keys.joints_measured(k), msg.Joints) for k in range(self.K)]
        self.commands = node.subscribe(keys.joints_command("*"), msg.Joints, self.on_command, depth=16 * self.K)
        self._segment_by_key = {keys.joints_command(k): k for k in range(self.K)}  # no key parsed per command
        self.tick = 0
        self.hold_reported = [False] * self.K
        self._outgoing: list[bytes] = []
        limits = config.limits
        self.limiters = [ResumeLimiter(limits.v_max, limits.a_max, self.dt) for _ in range(self.K)]
        self.resumes = 0
        # a miss of a tick or two is jitter (its jump is K_P x noise sized); a longer hold is a fault
        self.resume_after_ticks = max(2, round(config.sim.resume_after_s / self.dt))
        self.stale_ignored = 0
        self.expired_ignored = 0
        self.max_applied_step = 0.0  # m, over every joint and tick
        self.max_state_step = 0.0
        self.layouts = config.layouts()
        self.latencies = LatencyHistogram()  # constant memory over hours (not every sample)
        self._published_at = 0.0
        self.missed_at: list[list[int]] = []  # [tick, segment] of the first missed deadlines
        self.steal = StealWindows(MISSED_AT_KEPT, stride_for(self.dt))  # realtime: the host's steal around each tick
        self._late: list[tuple[msg.Joints, str, float]] = []  # realtime: arrived after their tick's deadline
        self._tick_stamps: dict[int, tuple[int, float]] = {}  # realtime: tick -> (stamp_ns, perf_counter s) published
        self.late_commands: list[list] = []  # the first late commands: [tick, segment, ms to arrival, ms to the stamp]
        self.deadline = math.inf  # realtime: perf_counter() by which this tick's commands count
        self._detail_due = self._latency_due = False

    # ---- publishing
    def publish_tick(self) -> None:
        """Measure and publish tick ``self.tick`` (joints/measured per segment, then the clock)."""
        t = self.tick * self.dt
        stamp = msg.now_ns()
        self.node.sim_time = t
        self._outgoing = []
        self._published_at = time.perf_counter()
        if not self.lockstep:
            self._tick_stamps[self.tick] = (stamp, self._published_at)
            self._tick_stamps.pop(self.tick - TICK_STAMPS_KEPT, None)
        q = self.plant.measure()
        for pub, sl in zip(self.measured_pubs, self.plant.slices):
            self._outgoing.append(pub.put(msg.Joints(seq=self.tick, t=t, stamp_ns=stamp, q=tuple(q[sl]))))
        self._outgoing.append(self.clock_pub.put(
            msg.Tick(seq=self.tick, t=t, stamp_ns=stamp, dt=self.dt, lockstep=self.lockstep)))

    def republish(self) -> None:
        """Publish the current tick again, unchanged (lockstep catch-up for late joiners)."""
        for pub, payload in zip(self.measured_pubs + [self.clock_pub], self._outgoing):
            pub.put_raw(payload)

    # ---- commands
    def on_command(self, joints: msg.Joints, key: str) -> None:
        """A joint command: taken now if it arrived by this tick's deadline, else from the next tick on."""
        at = self.commands.received_at
        if on_time(at, self.deadline):
            self.take_command(joints, key, at)
        else:
            self._late.append((joints, key, at))
            self.note_late(joints, key, at)

    def note_late(self, joints: msg.Joints, key: str, at: float) -> None:
        """Keep where a late command's time went (the first :data:`MISSED_AT_KEPT`)."""
        published = self._tick_stamps.get(joints.seq)
        k = self.segment_of(key)
        if published is None or k is None or len(self.late_commands) >= MISSED_AT_KEPT:
            return
        stamp_ns, published_at = published
        stamped = round((joints.stamp_ns - stamp_ns) / 1e6, 3) if joints.stamp_ns > 0 else None  # 0: unstamped
        self.late_commands.append([joints.seq, k, round(1e3 * (at - published_at), 3), stamped])

    def segment_of(self, key: str) -> int | None:
        """The segment of a ``joints/command`` key (any ``seg/<k>`` for a key outside this robot)."""
        k = self._segment_by_key.get(key)
        return self.node.keys.segment_of(key) if k is None else k

    def take_command(self, joints: msg.Joints, key: str, at: float) -> None:
        """Validate a joint command and make it the newest command of its segment."""
        node = self.node
        k = self.segment_of(key)
        if k is None or not 0 <= k < self.K:
            node.reject(key, f"no segment {k} in this robot (0..{self.K - 1})", joints.seq)
            return
        if len(joints.q) != self.n[k]:
            node.reject(key, f"q: expected {self.n[k]} joint values, got {len(joints.q)}", joints.seq)
            return
        q = joints.q
        off = self.layouts[k].residual_one(q)
        if not off <= COMMAND_RESIDUAL_TOL_M:  # NaN included (no decoded message has one)
            node.reject(key, f"q: off the manifold by {off:.3e} m, tolerance {COMMAND_RESIDUAL_TOL_M:.1e} m",
                        joints.seq)
            return
        if joints.seq > self.tick:
            node.reject(key, f"seq: command for future tick {joints.seq} (now {self.tick})", joints.seq)
            return
        if joints.seq <= self.plant.command_seq[k]:
            self.stale_ignored += 1
            return  # duplicate or stale: never applied twice or out of order
        if self.tick - joints.seq >= self.resume_after_ticks:
            self.expired_ignored += 1
            return  # computed for a tick a hold ago (a backlog replayed after a link cut): outdated
        gap = joints.seq - self.plant.command_seq[k]
        if gap >= self.resume_after_ticks and self.plant.command_seq[k] >= 0:  # resume after a hold
            self.limiters[k].start()
            self.resumes += 1
        self.plant.command(k, q, joints.seq)
        if joints.seq == self.tick and at and self.commands_complete():
            self.latencies.add(at - self._published_at)  # joints/measured out -> all commands in
        if self.hold_reported[k]:
            node.log(f"segment {k}: commands resumed at tick {joints.seq} (rate-limited)")
            self.hold_reported[k] = False
            self._publish_holding()

    def commands_complete(self) -> bool:
        return min(self.plant.command_seq) == self.tick  # a command's seq is never ahead of the tick

    def applied_commands(self) -> list[float]:
        """The joint commands to apply this tick (concatenated, m): newest, or rate-limited while resuming."""
        plant = self.plant
        if not any(lim.active for lim in self.limiters):
            return plant.command_q
        out = list(plant.command_q)
        for lim, sl in zip(self.limiters, plant.slices):
            if lim.active:
                out[sl] = lim.follow(plant.applied_q[sl], plant.command_q[sl])
        return out

    def step(self) -> None:
        plant = self.plant
        before, prev = plant.actuators.x, plant.applied_q
        plant.step(self.applied_commands())
        self.max_applied_step = max(self.max_applied_step, max(abs(a - b) for a, b in zip(plant.applied_q, prev)))
        self.max_state_step = max(self.max_state_step, max(abs(a - b) for a, b in zip(plant.actuators.x, before)))
        self.tick += 1
        self.node.rate.mark()
        if self.tick % 10 == 0:
            self._detail_due = True
        if self.tick % 100 == 0:
            self._latency_due = True
        if self.lockstep:
            self.housekeeping()

    def housekeeping(self) -> None:
        """Refresh the Status figures when due (every 10 ticks, latency every 100): in realtime in
        the slack of a tick whose commands are all in, so it never delays a deadline."""
        if self._detail_due:
            self._detail_due = False
            self.update_detail()
        if self._latency_due:
            self._latency_due = False
            self.latency_detail()

    def latency_detail(self) -> None:
        """Status ``detail["latency_ms"]``: joints/measured published -> every command of the tick in."""
        if self.latencies.n:
            self.node.detail["latency_ms"] = self.latencies.summary_ms()

    def update_detail(self) -> None:
        d = self.node.detail
        d["ticks"] = self.tick
        d["max_applied_step_m"] = self.max_applied_step
        d["max_state_step_m"] = self.max_state_step
        d["resumes"] = self.resumes
        d["stale_ignored"] = self.stale_ignored
        d["expired_ignored"] = self.expired_ignored
        d["resuming"] = [k for k, lim in enumerate(self.limiters) if lim.active]
        if self.missed_at:
            d["missed_at"] = self.missed_at
        if self.late_commands:
            d["late_commands"] = self.late_commands
        if self.steal.windows:
            d["steal"] = self.steal.figures()

    def _publish_holding(self) -> None:
        self.node.detail["holding"] = [k for k in range(self.K) if self.hold_reported[k]]
        self.update_detail()
        self.node.publish_status()

    # ---- loops
    def wait_for_controllers(self) -> bool:
        wanted = {f"controller/{k}" for k in range(self.K)}
        self.node.set_state(msg.State.WAITING)
        while self.node.running:
            if wanted <= alive_services(self.node.session, self.node.keys, timeout=0.5):
                return True
            self.node.stop_event.wait(0.1)
        return False

    def run_lockstep(self) -> None:
        self.publish_tick()
        sent = since = time.monotonic()
        while self.node.running and not self.done():
            self.node.spin(self.config.sim.resend_s / 5)
            if self.commands_complete():
                if self.node.detail.get("waiting_for"):
                    self.node.log(f"tick {self.tick}: every command in, stepping again")
                    self.node.detail["waiting_for"] = []
                    self.node.publish_status()
                self.step()
                self.publish_tick()
                sent = since = time.monotonic()
                continue
            now = time.monotonic()
            if now - since > self.config.sim.command_timeout_s and not self.node.detail.get("waiting_for"):
                waiting = [k for k, s in enumerate(self.plant.command_seq) if s != self.tick]
                self.node.detail["waiting_for"] = waiting
                for k in waiting:
                    self.node.reject(self.node.keys.joints_command(k),
                                     f"lockstep tick {self.tick}: no command for {now - since:.3f} s: "
                                     "waiting, holding the last command")
                self.node.publish_status()
            if now - sent > self.config.sim.resend_s:
                self.republish()
                sent = now

    def handshake(self) -> bool:
        """Publish tick 0 (again every ``resend_s``) until every segment has answered it, then run
        ``[sim] warmup_ticks`` ticks at the real rate but stepping only once every command is in
        (as in lockstep; not deadlines yet), so the chain's code paths, caches and links are warm
        when the wall clock starts.

        A warm-up tick is stepped ``dt`` after the previous one, or when its commands are in if
        that is later: the schedule starts when tick 0 is answered and restarts after a slow tick,
        so neither a slow handshake nor a slow tick is followed by a burst of ticks closer than
        ``dt`` (which the chain would take as a sim catching up)."""
        self.publish_tick()
        sent = time.monotonic()
        warm_until = self.config.sim.warmup_ticks
        due: float | None = None  # perf_counter s at which the current tick is stepped
        while self.node.running:
            self.node.spin(self.config.sim.resend_s / 5)
            if self.commands_complete():
                if self.tick >= warm_until:
                    return True
                now = time.perf_counter()
                due = now + self.dt if due is None else max(due + self.dt, now)
                time.sleep(max(0.0, due - time.perf_counter()))
                self.step()
                self.publish_tick()
                sent = time.monotonic()
            elif time.monotonic() - sent > self.config.sim.resend_s:
                self.republish()
                sent = time.monotonic()
        return False

    def run_realtime(self) -> None:
        """Tick on wall time, starting once the whole chain has answered tick 0 and the warm-up
        ticks (:meth:`handshake`).

        Deadlines are on ``time.perf_counter()``, the clock of ``Input.received_at``. Once every
        command of the tick is in, the loop arms the wake of the next tick's wait
        (:meth:`Node.expect_wait`) and sleeps until the deadline (no further wake-up)."""
        if not self.handshake():
            return
        node = self.node
        start = time.perf_counter() - self.tick * self.dt  # the clock of tick k is start + k dt
        steal_clock = StealClock()
        try:
            while node.running and not self.done():
                self.deadline = start + (self.tick + 1) * self.dt
                late, self._late = self._late, []
                for joints, key, at in late:  # arrived after the previous deadline: newest for this tick
                    self.take_command(joints, key, at)
                while node.running:
                    remaining = self.deadline - time.perf_counter()
                    if remaining <= 0:
                        break
                    if self.commands_complete():
                        self.housekeeping()
                        node.expect_wait(self.deadline + self.dt - time.perf_counter())  # the next tick's
                        time.sleep(max(0.0, self.deadline - time.perf_counter()))
                        break
                    node.spin(remaining, precise=True)
                if not node.running:
                    break  # stopped mid-tick: the tick is not over, so nothing in it was missed
                node.poll()  # queued while the loop was busy
                self.account_misses()
                self.step()
                self.publish_tick()
                if self.steal.due(self.tick):  # after the tick is out: off its path
                    self.steal.boundary(self.tick, steal_clock.seconds())
        finally:
            steal_clock.close()
        self.deadline = math.inf

    def account_misses(self) -> None:
        """At the deadline of tick k: segments without a command for k hold their last command."""
        for k, seq in enumerate(self.plant.command_seq):
            if seq != self.tick:
                self.node.missed += 1
                self.steal.mark(self.tick)
                if len(self.missed_at) < MISSED_AT_KEPT:
                    self.missed_at.append([self.tick, k])
                stale_s = (self.tick - seq) * self.dt
                if stale_s >= self.config.sim.command_timeout_s and not self.hold_reported[k]:
                    self.hold_reported[k] = True
                    self.node.reject(self.node.keys.joints_command(k),
                                     f"no command for {stale_s:.3f} s: holding the last command")
                    self._publish_holding()

    def done(self) -> bool:
        return self.max_ticks > 0 and self.tick >= self.max_ticks

    def run(self) -> None:
        restart = os.environ.get(RESTART_ENV, "0")
        if restart not in ("", "0"):
            why = (f"restarted ({RESTART_ENV}={restart}): the plant state of the previous sim is lost; "
                   "not resuming, restart the run")
            self.node.set_last_error(why)
            self.node.log(why)
            self.node.set_state(msg.State.HALTED)
            self.node.stop_event.wait()
            return
        if not self.wait_for_controllers():
            return
        self.node.clock_mode(self.lockstep)
        self.node.ready()
        self.node.set_state(msg.State.RUNNING)
        (self.run_lockstep if self.lockstep else self.run_realtime)()
        self.update_detail()
        self.latency_detail()
        self.node.log(f"stopped at tick {self.tick} (t = {self.tick * self.dt:.2f} s), "
                      f"{self.node.missed} missed deadlines")


def main(argv: list[str], prog: str = "clarkeflow sim") -> int:
    p = service_parser(prog, __doc__.splitlines()[0])
    p.add_argument("--lockstep", action="store_true", help="step only when every command of the tick is in")
    p.add_argument("--max-ticks", type=int, default=0, help="stop ticking after this many ticks and keep reporting Status "
                        "until stopped (0 = tick until stopped)")
    args, config, settings = load(p, argv)
    with Node("sim", settings, watch_peers=("controller/*", "encoder/*"),
              scheduling=Scheduling.from_config(config, "chain")) as node:
        node.detail["mode"] = msg.ClockMode.LOCKSTEP if args.lockstep else msg.ClockMode.REALTIME
        Sim(node, config, args.lockstep, args.max_ticks).run()
        while node.running and args.max_ticks:
            node.stop_event.wait(0.1)  # keep serving status until stopped
    return 0
