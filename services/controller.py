"""``clarkeflow controller --segment k``: the paper's controller on the manifold, one per segment.

Per tick k it takes the measured Clarke coordinates of tick k (``measured``) and the setpoint of
the selected source, computes u = rho_d + tau_ff rho_dot_d + K_P (rho_d - rho_m) [+ K_D ...]
(``common.control.ClarkeController``), decodes u with the segment's layout and publishes
``joints/command`` and ``command``. Decoded commands lie on the manifold by construction.

Setpoint source (``source`` key, ``{"source": "trajectory"|"external"}``):

* ``trajectory`` uses the setpoint of the same tick, from its own message or from the ``preview`` of
  an earlier one (lockstep waits for it; realtime waits
  ``[controller] setpoint_wait_s`` and then extrapolates the newest one, for at most ``stale_s``
  of sim time; beyond that the source is held).
* ``external`` uses the newest ``external/setpoint`` extrapolated by its wall-clock age since
  arrival (dead reckoning over jitter) for at most ``[controller] external_extrapolate_s``. A
  later stream is braked to a stop; silent for ``external_timeout_s`` it is *holding*, reported
  on Status (``detail.holding``) and logged once.

Every desired setpoint goes through ``common.switching.SetpointLimiter``: a switch in either
direction, the start or end of a hold, or a source that jumps or is faster than the robot is
rate-limited so the decoded desired joint velocity and acceleration stay within ``[limits]
v_max/a_max`` (joint-exact); a source that is a feasible continuation passes unchanged. A hold
brings the setpoint to rest at its stopping point (never backwards) and keeps it there.

Start and restart: until the first setpoint arrives the controller holds where the robot is
measured at its first tick, and it adopts the first trajectory setpoint unchanged (no limiting), so a
controller restarted mid-move joins the planned motion without a jump, as the stateless law did.
The source is not persisted: a (re)started controller begins on ``trajectory`` (a client that
must survive controller restarts re-sends its selection, as the README client does).

Besides the contract fields, every ``command`` message carries what the controller tracked:
``desired: {rho, rho_dot, rho_ddot}`` (Clarke, after the limiter), ``source``, ``locked`` (the
limiter passes the source through) and ``held`` (the source is held).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from common.wire import messages as msg
from common.runtime.node import IDLE_S, Node
from common.runtime.scheduling import Scheduling
from common.clarke import JointLayout
from common.wire.config import Config
from common.control import ClarkeController
from common.switching import SetpointLimiter
from common.runtime.cli import load, service_parser

SETPOINT_CACHE = 8 + msg.MAX_PREVIEW
"""Trajectory setpoints kept (ticks), the newest ones: a whole preview and a few ticks before it."""
LATE_SETPOINT_AT_KEPT = 20
"""Ticks kept of those commanded before their setpoint arrived (the first ones, Status detail)."""
_ZERO = (0.0, 0.0)


@dataclass
class Desired:
    """A setpoint: position (m), velocity (m/s), acceleration (m/s^2), all Clarke 2-vectors (arrays,
    or a message's float pairs as decoded); ``held`` flag."""

    rho: np.ndarray | tuple[float, float]
    rho_dot: np.ndarray | tuple[float, float]
    rho_ddot: np.ndarray | tuple[float, float]
    held: bool = False


def extrapolate(sp: msg.Setpoint, t: float) -> Desired:
    """The setpoint ``sp`` carried to sim time ``t`` (Taylor, 2nd order; ``t <= sp.t``: as is)."""
    rho, v, a = (np.asarray(x, dtype=float) for x in (sp.rho, sp.rho_dot, sp.rho_ddot))
    dt = t - sp.t
    if dt <= 0:
        return Desired(rho, v, a)
    return Desired(rho + v * dt + 0.5 * a * dt * dt, v + a * dt, a)


class ControllerCore:
    """Everything the controller decides, without Zenoh: source selection, holds, limiting, control.

    Time inputs: ``t`` is sim time (s) of the tick, ``now`` a monotonic wall clock (s) used only for
    the age of external setpoints (external streams are wall-clock streams).
    """

    def __init__(self, config: Config, k: int) -> None:
        c = config.controller
        self.layout: JointLayout = config.segments[k].layout()
        self.law = ClarkeController(kp=c.kp, kd=c.kd, tau_ff=c.tau_ff, r_max=c.r_max or None)
        start = np.asarray(config.segments[k].start, dtype=float)
        self.limiter = SetpointLimiter(self.layout.decoder, config.limits.v_max, config.limits.a_max,
                                       config.sim.dt, start)
        self.switch_time_s = config.external.switch_time_s
        self.stale_s = c.stale_s
        self.external_timeout_s = c.external_timeout_s
        self.external_extrapolate_s = c.external_extrapolate_s
        self.source = msg.SetpointSource.TRAJECTORY
        self.setpoints: dict[int, msg.Setpoint] = {}
        self.newest: msg.Setpoint | None = None
        self.external: msg.Setpoint | None = None
        self.external_at = 0.0
        self.last = Desired(tuple(start.tolist()), _ZERO, _ZERO)
        self.last_measured: tuple[float, float] | None = None  # rho_m of the last command (m)
        self.hold_at: tuple[float, float] | None = None
        self.holding = ""
        self.limited_ticks = 0
        self.late_setpoint_ticks = 0  # ticks commanded from the newest setpoint, theirs not yet in
        self.late_setpoint_at: list[int] = []  # the first of them
        self._first_tick = True   # the limiter starts where the robot is measured
        self._adopt = True        # the first live trajectory setpoint is taken as is (restart: no jump)

    # ---- inputs
    def add_setpoint(self, sp: msg.Setpoint) -> None:
        """Store a trajectory setpoint, and each tick of its preview as the setpoint of that tick."""
        for tick in sp.ticks():
            self.setpoints[tick.seq] = tick
            if len(self.setpoints) > SETPOINT_CACHE:
                del self.setpoints[min(self.setpoints)]
            if self.newest is None or tick.seq >= self.newest.seq:
                self.newest = tick

    def add_external(self, sp: msg.Setpoint, now: float) -> None:
        """The newest external setpoint (arrival order: one encoder, Zenoh keeps its order)."""
        self.external = sp
        self.external_at = now

    def set_source(self, source: msg.SetpointSource) -> bool:
        """Select the setpoint source; starts a rate-limited hand-over. True if it changed."""
        if source == self.source:
            return False
        self.source = source
        self.hold_at = None
        self._adopt = False
        self.limiter.start(self.switch_time_s)
        return True

    def ready(self, tick: int) -> bool:
        """True when the setpoint for ``tick`` is known (always true on the external source)."""
        return self.source == msg.SetpointSource.EXTERNAL or tick in self.setpoints

    # ---- selection
    def _hold(self, reason: str) -> Desired:
        """Hold: the setpoint comes to rest at its stopping point (fixed when the hold begins)."""
        if self.hold_at is None:
            self.hold_at = self.limiter.stopping_point()
        self.holding = reason
        return Desired(self.hold_at, _ZERO, _ZERO, held=True)

    def _live(self, d: Desired) -> Desired:
        self.hold_at = None
        self.holding = ""
        return d

    def desired(self, tick: int, t: float, now: float) -> Desired:
        """The target of the selected source at tick ``tick`` / sim time ``t`` / wall ``now``."""
        if self.source == msg.SetpointSource.EXTERNAL:
            sp = self.external
            if sp is None:
                return self._hold("no external setpoint yet")
            age = max(0.0, now - self.external_at)
            if age > self.external_timeout_s:
                return self._hold(f"external stream silent for {age:.2f} s "
                                  f"(timeout {self.external_timeout_s:g} s)")
            if age > self.external_extrapolate_s:
                return self._hold("")  # late: brake, but do not report a hold before the timeout
            rho, v, a = (np.asarray(x, dtype=float) for x in (sp.rho, sp.rho_dot, sp.rho_ddot))
            return self._live(Desired(rho + v * age + 0.5 * a * age * age, v + a * age, a))
        sp = self.setpoints.get(tick)
        if sp is not None:
            return self._live(Desired(sp.rho, sp.rho_dot, sp.rho_ddot))  # the limiter takes float pairs as they are
        if self.newest is None:
            return self._hold("no setpoint yet")
        if t - self.newest.t > self.stale_s:
            return self._hold(f"setpoint stale since t = {self.newest.t:.2f} s")
        self.late_setpoint_ticks += 1
        if len(self.late_setpoint_at) < LATE_SETPOINT_AT_KEPT:
            self.late_setpoint_at.append(tick)
        return self._live(extrapolate(self.newest, t))

    def command(self, tick: int, t: float, rho_m: tuple[float, float],
                now: float) -> tuple[tuple[float, float], tuple[float, ...]]:
        """Clarke command u (m) and decoded joint command q (m), as Python floats, for tick ``tick``
        and the measured Clarke coordinates ``rho_m`` (m, a float pair).

        ``self.last`` is the desired setpoint actually used (after the limiter).
        """
        if self._first_tick:  # before any setpoint, hold where the robot is (not at the configured start)
            self.limiter.reset(rho_m)
            self._first_tick = False
            if not self._adopt:  # the source was switched before the first tick: hand over from here
                self.limiter.start(self.switch_time_s)
        target = self.desired(tick, t, now)
        if not target.held and self._adopt:
            if self.source == msg.SetpointSource.TRAJECTORY:  # a (re)started controller joins the planned motion unchanged
                self.limiter.reset(target.rho, target.rho_dot)
            self._adopt = False
        pos, vel, acc = self.limiter.step(target.rho, target.rho_dot, target.rho_ddot)
        self.limited_ticks += self.limiter.limited
        self.last = Desired(pos, vel, acc, target.held)
        self.last_measured = rho_m
        u = self.law.update_one(pos, vel, rho_m)
        return u, self.layout.decode_one(u)

    def command_extras(self) -> dict:
        """The extra fields of the ``command`` message (what the controller tracked)."""
        d = self.last
        return {"desired": {"rho": d.rho, "rho_dot": d.rho_dot, "rho_ddot": d.rho_ddot},
                "source": self.source, "locked": bool(self.limiter.locked), "held": bool(d.held)}

    def status_detail(self, now: float) -> dict:
        """Status detail: source, hold reason ("" = not holding), limiter state, the ticks commanded
        from the newest trajectory setpoint extrapolated because the tick's own was not in yet
        (realtime, after ``setpoint_wait_s``; the first :data:`LATE_SETPOINT_AT_KEPT` of them in
        ``late_setpoint_at``), external age (s), and the last command's tracking
        error |rho_d - rho_m| (m; None before the first)."""
        age = round(now - self.external_at, 3) if self.external is not None else None
        error = None
        if self.last_measured is not None:
            error = math.hypot(self.last.rho[0] - self.last_measured[0], self.last.rho[1] - self.last_measured[1])
        return {"source": self.source, "holding": self.holding, "locked": bool(self.limiter.locked),
                "limited_ticks": self.limited_ticks, "late_setpoint_ticks": self.late_setpoint_ticks,
                "late_setpoint_at": list(self.late_setpoint_at),
                "external_age_s": age, "error_m": error}


class ControllerService:
    """The loop: inputs to the core, one command per tick, published joint command first."""

    def __init__(self, node: Node, config: Config, k: int) -> None:
        self.node, self.k = node, k
        self.core = ControllerCore(config, k)
        self.setpoint_wait_s = config.controller.setpoint_wait_s
        keys = node.keys
        self.outputs = {"joints/command": node.publisher(keys.joints_command(k), msg.Joints),
                        "command": node.publisher(keys.command(k), msg.Clarke)}
        # drained in this order: what a tick needs (source, setpoints, the clock's mode) before the tick;
        # the clock is read for its mode only and dropped after the first Tick (no per-tick delivery):
        # a measurement's seq is guarded by the one-publisher rule (common.runtime.owners)
        node.subscribe(keys.source(k), msg.Source, self.on_source)
        node.subscribe(keys.external_setpoint(k), msg.Setpoint, self.on_external)
        self.setpoints = node.subscribe(keys.setpoint(k), msg.Setpoint, self.on_setpoint, depth=16)
        self.clock = node.subscribe(keys.clock, msg.Tick, self.on_clock)
        node.subscribe(keys.measured(k), msg.Clarke, self.on_measured, depth=8, trigger=True)
        self.lockstep: bool | None = None  # unknown until the first Tick
        self.pending: msg.Clarke | None = None
        self.pending_since = 0.0
        self.last_tick = -1
        self.last_payloads: tuple[bytes, bytes] | None = None
        self.holding_logged = ""
        node.detail_hook = lambda: self.core.status_detail(time.monotonic())  # read at each Status

    # ---- inputs
    def on_clock(self, tick: msg.Tick, key: str) -> None:
        self.lockstep = tick.lockstep
        self.node.clock_mode(tick.lockstep)
        self.node.unsubscribe(self.clock)

    def on_setpoint(self, sp: msg.Setpoint, key: str) -> None:
        self.core.add_setpoint(sp)

    def on_external(self, sp: msg.Setpoint, key: str) -> None:
        self.core.add_external(sp, time.monotonic())

    def on_source(self, src: msg.Source, key: str) -> None:
        if self.core.set_source(src.source):
            self.node.log(f"setpoint source -> {src.source}")
            self.node.publish_status()

    def on_measured(self, m: msg.Clarke, key: str) -> None:
        node = self.node
        if m.seq == self.last_tick and self.last_payloads:  # the sim re-sent this tick
            for pub, payload in zip(self.outputs.values(), self.last_payloads):
                pub.put_raw(payload)
        elif m.seq > self.last_tick and (self.pending is None or m.seq >= self.pending.seq):
            if self.pending is not None and m.seq > self.pending.seq:
                node.missed += 1  # a newer tick overtook one we could not serve
            self.pending, self.pending_since = m, time.monotonic()

    # ---- the tick
    def act(self) -> None:
        m = self.pending
        if m is None or self.lockstep is None:
            return  # the clock's mode decides whether to wait for the setpoint
        ready = self.core.ready(m.seq)
        waited = time.monotonic() - self.pending_since
        if not ready and (self.lockstep or waited < self.setpoint_wait_s):
            return
        u, q = self.core.command(m.seq, m.t, m.rho, time.monotonic())
        stamp = msg.now_ns()
        joints, command = self.outputs.values()
        jp = joints.put(msg.Joints(seq=m.seq, t=m.t, stamp_ns=stamp, q=q))
        cp = command.put(msg.Clarke(seq=m.seq, t=m.t, stamp_ns=stamp, rho=u), self.core.command_extras())
        self.last_payloads = (jp, cp)
        self.last_tick = m.seq
        self.pending = None
        self.node.sim_time = m.t
        self.node.rate.mark()
        if self.core.holding != self.holding_logged:
            self.holding_logged = self.core.holding
            self.node.log(f"holding: {self.core.holding}" if self.core.holding else "hold ended")

    def run(self) -> None:
        """Wake on each measurement; a tick still missing its setpoint (lockstep, or realtime up to
        ``setpoint_wait_s``) waits on the setpoint input alone, or on the clock before its mode is known."""
        node = self.node
        node.ready()
        node.set_state(msg.State.RUNNING)
        while node.running:
            wait_on, timeout = None, IDLE_S
            if self.pending is not None:
                if self.lockstep is None:
                    wait_on = self.clock
                else:
                    wait_on = self.setpoints
                    if not self.lockstep:
                        timeout = max(0.0, self.setpoint_wait_s - (time.monotonic() - self.pending_since))
            node.spin(timeout, wait_on=wait_on, precise=timeout < IDLE_S)
            self.act()


def main(argv: list[str], prog: str = "clarkeflow controller") -> int:
    p = service_parser(prog, __doc__.splitlines()[0], segment=True)
    args, config, settings = load(p, argv)
    with Node("controller", settings, segment=args.segment,
              watch_peers=("sim", f"encoder/{args.segment}", "trajectory", f"external/{args.segment}"),
              scheduling=Scheduling.from_config(config, "chain")) as node:
        ControllerService(node, config, args.segment).run()
    return 0
