"""``clarkeflow sim``: the hardware-abstraction layer, a simulated robot that owns the clock.

K segments x n actuators, each a first-order lag (PT1, exact zero-order hold) driven by the joint
command; the measured joint values carry additive uniform noise (seeded). The sim speaks joint
values only, like a real robot driver: a real robot replaces this process and nothing else.

Per tick k (sim time t_k = k dt) it publishes ``joints/measured`` for every segment and the
``clock`` Tick, then applies the commands of tick k and steps to k+1:

- realtime: ticks on wall time every dt. A segment whose command for tick k has not arrived by
  the next tick is a missed deadline (counted, reported on Status); the sim holds its last command.
- lockstep (``--lockstep``): waits until every segment's command for tick k has arrived, then steps.
  A tick left unanswered for ``[sim] resend_s`` is published again (same values), so services that
  join late catch up. Deterministic for a seed.

Before the first tick it waits until every segment's controller is alive (liveliness).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from common import messages as msg
from common.actuator import PT1, UniformNoise
from common.bus import Node, alive_services
from common.config import Config
from services.base import load, service_parser


@dataclass
class Plant:
    """The simulated robot: one PT1 bank and its measurement noise per segment."""

    actuators: list[PT1]
    noise: UniformNoise
    commands: list[np.ndarray]
    command_seq: list[int] = field(default_factory=list)

    @classmethod
    def from_config(cls, config: Config) -> "Plant":
        rng = np.random.default_rng(config.sim.seed)
        actuators, commands = [], []
        for seg in config.segments:
            x0 = seg.layout().decode(np.asarray(seg.start, dtype=float))
            actuators.append(PT1(config.sim.tau, config.sim.dt, x0))
            commands.append(x0.copy())
        return cls(actuators=actuators, noise=UniformNoise(config.sim.noise, rng), commands=commands,
                   command_seq=[-1] * len(actuators))

    def measure(self) -> list[np.ndarray]:
        """Noisy measurement of every segment's joints (draws noise in segment order)."""
        return [a.x + self.noise.sample(a.x.shape) for a in self.actuators]

    def command(self, k: int, q: np.ndarray, seq: int) -> None:
        self.commands[k] = q
        self.command_seq[k] = seq

    def step(self) -> None:
        for a, u in zip(self.actuators, self.commands):
            a.step(u)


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
        node.subscribe(keys.joints_command("*"), "command", depth=16 * self.K)
        self.tick = 0
        self.hold_reported = [False] * self.K
        self._outgoing: list[bytes] = []

    # ---- publishing
    def publish_tick(self) -> None:
        """Measure and publish tick ``self.tick`` (joints/measured per segment, then the clock)."""
        t = self.tick * self.dt
        stamp = msg.now_ns()
        self.node.sim_time = t
        self._outgoing = []
        for k, q in enumerate(self.plant.measure()):
            payload = self.measured_pubs[k].put(msg.Joints(seq=self.tick, t=t, stamp_ns=stamp, q=tuple(q.tolist())))
            self._outgoing.append(payload)
        self._outgoing.append(self.clock_pub.put(
            msg.Tick(seq=self.tick, t=t, stamp_ns=stamp, dt=self.dt, lockstep=self.lockstep)))

    def republish(self) -> None:
        """Publish the current tick again, unchanged (lockstep catch-up for late joiners)."""
        for pub, payload in zip(self.measured_pubs + [self.clock_pub], self._outgoing):
            pub.put_raw(payload)

    # ---- commands
    def take_commands(self, events: list) -> None:
        for ev in events:
            k = self.node.keys.segment_of(ev.key)
            if k is None or not 0 <= k < self.K:
                self.node.reject(ev.key, f"no segment {k} in this robot (0..{self.K - 1})")
                continue
            joints = self.node.decode(ev, msg.Joints)
            if joints is None:
                continue
            if len(joints.q) != self.n[k]:
                self.node.reject(ev.key, f"q: expected {self.n[k]} joint values, got {len(joints.q)}", joints.seq)
                continue
            if joints.seq > self.tick:
                self.node.reject(ev.key, f"seq: command for future tick {joints.seq} (now {self.tick})", joints.seq)
                continue
            if joints.seq <= self.plant.command_seq[k]:
                continue  # duplicate or stale: never applied twice or out of order
            self.plant.command(k, np.asarray(joints.q), joints.seq)
            if self.hold_reported[k]:
                self.node.log(f"segment {k}: commands resumed at tick {joints.seq}")
                self.hold_reported[k] = False

    def commands_complete(self) -> bool:
        return all(s == self.tick for s in self.plant.command_seq)

    def step(self) -> None:
        self.plant.step()
        self.tick += 1
        self.node.rate.mark()

    # ---- loops
    def wait_for_controllers(self) -> bool:
        wanted = {f"controller/{k}" for k in range(self.K)}
        self.node.set_state("waiting")
        while self.node.running:
            if wanted <= alive_services(self.node.session, self.node.keys, timeout=0.5):
                return True
            self.node.stop_event.wait(0.1)
        return False

    def run_lockstep(self) -> None:
        self.publish_tick()
        sent = time.monotonic()
        while self.node.running and not self.done():
            self.take_commands(self.node.events(timeout=self.config.sim.resend_s / 5))
            if self.commands_complete():
                self.step()
                self.publish_tick()
                sent = time.monotonic()
            elif time.monotonic() - sent > self.config.sim.resend_s:
                self.republish()
                sent = time.monotonic()

    def handshake(self) -> bool:
        """Publish tick 0 (again every ``resend_s``) until every segment has answered it."""
        self.publish_tick()
        sent = time.monotonic()
        while self.node.running:
            self.take_commands(self.node.events(timeout=self.config.sim.resend_s / 5))
            if self.commands_complete():
                return True
            if time.monotonic() - sent > self.config.sim.resend_s:
                self.republish()
                sent = time.monotonic()
        return False

    def run_realtime(self) -> None:
        """Tick on wall time, starting once the whole chain has answered tick 0."""
        if not self.handshake():
            return
        start = time.monotonic()
        while self.node.running and not self.done():
            deadline = start + (self.tick + 1) * self.dt
            while self.node.running:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self.take_commands(self.node.events(timeout=remaining))
            self.account_misses()
            self.step()
            self.publish_tick()

    def account_misses(self) -> None:
        """At the deadline of tick k: segments without a command for k hold their last command."""
        for k, seq in enumerate(self.plant.command_seq):
            if seq != self.tick:
                self.node.missed += 1
                stale_s = (self.tick - seq) * self.dt
                if stale_s >= self.config.sim.command_timeout_s and not self.hold_reported[k]:
                    self.hold_reported[k] = True
                    self.node.reject(self.node.keys.joints_command(k),
                                     f"no command for {stale_s:.3f} s: holding the last command")
        self.node.detail["ticks"] = self.tick

    def done(self) -> bool:
        return self.max_ticks > 0 and self.tick >= self.max_ticks

    def run(self) -> None:
        if not self.wait_for_controllers():
            return
        self.node.set_state("running")
        (self.run_lockstep if self.lockstep else self.run_realtime)()
        self.node.detail["ticks"] = self.tick
        self.node.log(f"stopped at tick {self.tick} (t = {self.tick * self.dt:.2f} s), "
                      f"{self.node.missed} missed deadlines")


def main(argv: list[str], prog: str = "clarkeflow sim") -> int:
    p = service_parser(prog, __doc__.splitlines()[0])
    p.add_argument("--lockstep", action="store_true", help="step only when every command of the tick is in")
    p.add_argument("--max-ticks", type=int, default=0, help="stop after this many ticks (0 = run until stopped)")
    args, config, settings = load(p, argv)
    with Node("sim", settings) as node:
        node.detail["mode"] = "lockstep" if args.lockstep else "realtime"
        Sim(node, config, args.lockstep, args.max_ticks).run()
        while node.running and args.max_ticks:
            node.stop_event.wait(0.1)  # keep serving status until stopped
    return 0
