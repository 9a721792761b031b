"""``clarkeflow controller --segment k``: the paper's controller on the manifold, one per segment.

Per tick k it takes the measured Clarke coordinates of tick k (``measured``) and the setpoint of
the selected source, computes u = rho_d + tau_ff rho_dot_d + K_P (rho_d - rho_m) [+ K_D ...]
(``common.control.ClarkeController``), decodes u with the segment's layout and publishes
``joints/command`` and ``command``. Decoded commands lie on the manifold by construction.

Setpoint source (``source`` key, ``{"source": "trajectory"|"external"}``): ``trajectory`` uses the
setpoint of the same tick (lockstep waits for it; realtime waits ``setpoint_wait_s`` and then
extrapolates the newest one); ``external`` uses the newest external setpoint, held when the stream
is silent for ``external_timeout_s``. Switching hands over through ``common.switching.SetpointBlend``,
so joint velocity and acceleration of the setpoint stay within v_max/a_max. A setpoint older than
``stale_s`` (sim time) is held instead of extrapolated.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common import messages as msg
from common.bus import Node, clarke
from common.clarke import JointLayout
from common.config import Config
from common.control import ClarkeController
from common.switching import SetpointBlend, clarke_limits
from services.base import load, service_parser

SETPOINT_CACHE = 8


@dataclass
class Desired:
    """A setpoint in use: position (m), velocity (m/s), acceleration (m/s^2), all Clarke."""

    rho: np.ndarray
    rho_dot: np.ndarray
    rho_ddot: np.ndarray
    held: bool = False


def extrapolate(sp: msg.Setpoint, t: float, horizon_s: float) -> Desired:
    """The setpoint ``sp`` carried to sim time ``t`` (Taylor, 2nd order); held if older than the horizon."""
    rho, v, a = (np.asarray(x) for x in (sp.rho, sp.rho_dot, sp.rho_ddot))
    dt = t - sp.t
    if dt <= 0:
        return Desired(rho, v, a)
    if dt > horizon_s:
        return Desired(rho, np.zeros(2), np.zeros(2), held=True)
    return Desired(rho + v * dt + 0.5 * a * dt * dt, v + a * dt, a)


class ControllerCore:
    """Everything the controller decides, without Zenoh: setpoint selection, switching, control."""

    def __init__(self, config: Config, k: int) -> None:
        c = config.controller
        self.layout: JointLayout = config.segments[k].layout()
        self.law = ClarkeController(kp=c.kp, kd=c.kd, tau_ff=c.tau_ff, r_max=c.r_max or None)
        v_lim, a_lim = clarke_limits(self.layout, config.limits.v_max, config.limits.a_max)
        self.blend = SetpointBlend(v_lim, a_lim, config.sim.dt)
        self.stale_s = c.stale_s
        self.external_timeout_s = c.external_timeout_s
        self.source = "trajectory"
        self.setpoints: dict[int, msg.Setpoint] = {}
        self.newest: msg.Setpoint | None = None
        self.external: msg.Setpoint | None = None
        self.external_at = 0.0
        self.last: Desired = Desired(np.asarray(config.segments[k].start, dtype=float), np.zeros(2), np.zeros(2))
        self.holding = ""

    def add_setpoint(self, sp: msg.Setpoint) -> None:
        self.setpoints[sp.seq] = sp
        if len(self.setpoints) > SETPOINT_CACHE:
            del self.setpoints[min(self.setpoints)]
        if self.newest is None or sp.seq >= self.newest.seq:
            self.newest = sp

    def add_external(self, sp: msg.Setpoint, now: float) -> None:
        if self.external is None or sp.seq > self.external.seq or sp.t > self.external.t:
            self.external = sp
            self.external_at = now

    def set_source(self, source: str) -> bool:
        """Select the setpoint source; starts a rate-limited hand-over. True if it changed."""
        if source == self.source:
            return False
        self.source = source
        self.blend.start(self.last.rho, self.last.rho_dot)
        return True

    def ready(self, tick: int) -> bool:
        """True when the setpoint for ``tick`` is known (always true on the external source)."""
        return self.source == "external" or tick in self.setpoints

    def desired(self, tick: int, t: float, now: float) -> Desired:
        """The target of the selected source at tick ``tick`` / sim time ``t``."""
        if self.source == "external":
            if self.external is None:
                self.holding = "no external setpoint yet"
                return Desired(self.last.rho, np.zeros(2), np.zeros(2), held=True)
            if now - self.external_at > self.external_timeout_s:
                self.holding = f"external stream silent for {now - self.external_at:.2f} s"
                return Desired(np.asarray(self.external.rho), np.zeros(2), np.zeros(2), held=True)
            self.holding = ""
            sp = self.external
            return Desired(np.asarray(sp.rho), np.asarray(sp.rho_dot), np.asarray(sp.rho_ddot))
        sp = self.setpoints.get(tick)
        if sp is not None:
            self.holding = ""
            return Desired(np.asarray(sp.rho), np.asarray(sp.rho_dot), np.asarray(sp.rho_ddot))
        if self.newest is None:
            self.holding = "no setpoint yet"
            return Desired(self.last.rho, np.zeros(2), np.zeros(2), held=True)
        d = extrapolate(self.newest, t, self.stale_s)
        self.holding = f"setpoint stale since t = {self.newest.t:.2f} s" if d.held else ""
        return d

    def command(self, tick: int, t: float, rho_m: np.ndarray, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Clarke command u (m) and decoded joint command q (m) for tick ``tick``."""
        target = self.desired(tick, t, now)
        pos, vel, acc = self.blend.follow(target.rho, target.rho_dot)
        if self.blend.active or not np.array_equal(pos, target.rho):
            target = Desired(pos, vel, acc, target.held)
        self.last = target
        u = self.law.update(target.rho, target.rho_dot, rho_m)
        return u, self.layout.decode(u)


class ControllerService:
    """The loop: route inbox events to the core, act once per tick, publish."""

    def __init__(self, node: Node, config: Config, k: int) -> None:
        self.node, self.k = node, k
        self.core = ControllerCore(config, k)
        self.setpoint_wait_s = config.controller.setpoint_wait_s
        keys = node.keys
        self.joints_pub = node.publisher(keys.joints_command(k), msg.Joints)
        self.command_pub = node.publisher(keys.command(k), msg.Clarke)
        node.subscribe(keys.clock, "clock", depth=4)
        node.subscribe(keys.measured(k), "measured", depth=8)
        node.subscribe(keys.setpoint(k), "setpoint", depth=16)
        node.subscribe(keys.external_setpoint(k), "external", depth=4)
        node.subscribe(keys.source(k), "source", depth=4)
        self.lockstep: bool | None = None  # unknown until the first Tick
        self.pending: msg.Clarke | None = None
        self.pending_since = 0.0
        self.last_tick = -1
        self.last_payloads: tuple[bytes, bytes] | None = None

    def handle(self, ev) -> None:
        node, core = self.node, self.core
        if ev.tag == "clock":
            tick = node.decode(ev, msg.Tick)
            if tick is not None:
                self.lockstep = tick.lockstep
        elif ev.tag == "measured":
            m = node.decode(ev, msg.Clarke)
            if m is None:
                return
            if m.seq == self.last_tick and self.last_payloads:  # the sim re-sent this tick
                self.joints_pub.put_raw(self.last_payloads[0])
                self.command_pub.put_raw(self.last_payloads[1])
            elif m.seq > self.last_tick and (self.pending is None or m.seq >= self.pending.seq):
                if self.pending is not None and m.seq > self.pending.seq:
                    node.missed += 1  # a newer tick overtook one we could not serve
                self.pending, self.pending_since = m, time.monotonic()
        elif ev.tag == "setpoint":
            sp = node.decode(ev, msg.Setpoint)
            if sp is not None:
                core.add_setpoint(sp)
        elif ev.tag == "external":
            sp = node.decode(ev, msg.Setpoint)
            if sp is not None:
                core.add_external(sp, time.monotonic())
        elif ev.tag == "source":
            src = node.decode(ev, msg.Source)
            if src is not None and core.set_source(src.source):
                node.log(f"setpoint source -> {src.source}")
                node.detail["source"] = src.source

    def act(self) -> None:
        m = self.pending
        if m is None:
            return
        if self.lockstep is None:
            return  # the clock's mode decides whether to wait for the setpoint
        ready = self.core.ready(m.seq)
        waited = time.monotonic() - self.pending_since
        if not ready and (self.lockstep or waited < self.setpoint_wait_s):
            return
        u, q = self.core.command(m.seq, m.t, np.asarray(m.rho), time.monotonic())
        stamp = msg.now_ns()
        jp = self.joints_pub.put(msg.Joints(seq=m.seq, t=m.t, stamp_ns=stamp, q=tuple(q.tolist())))
        cp = self.command_pub.put(msg.Clarke(seq=m.seq, t=m.t, stamp_ns=stamp, rho=clarke(u)))
        self.last_payloads = (jp, cp)
        self.last_tick = m.seq
        self.pending = None
        self.node.sim_time = m.t
        self.node.rate.mark()
        if self.core.holding != self.node.detail.get("holding", ""):
            self.node.detail["holding"] = self.core.holding
            if self.core.holding:
                self.node.log(f"holding: {self.core.holding}")

    def run(self) -> None:
        node = self.node
        node.detail["source"] = self.core.source
        node.set_state("running")
        while node.running:
            timeout = 0.2
            if self.pending is not None and self.lockstep is False:
                timeout = max(0.0, self.setpoint_wait_s - (time.monotonic() - self.pending_since))
            for ev in node.events(timeout=timeout):
                self.handle(ev)
            self.act()


def main(argv: list[str], prog: str = "clarkeflow controller") -> int:
    p = service_parser(prog, __doc__.splitlines()[0], segment=True)
    args, config, settings = load(p, argv)
    with Node("controller", settings, segment=args.segment) as node:
        ControllerService(node, config, args.segment).run()
    return 0
