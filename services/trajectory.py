"""``clarkeflow trajectory``: synchronised heptic point-to-point trajectories on the manifold.

Collects one goal per segment (``seg/<k>/goal``, a set shares its ``seq``), plans from the
current setpoints with ``common.trajectory.plan`` (mode ``[trajectory] mode``: the paper's
manifold limits by default) synchronised to the longest duration, publishes the ``plan``
(latched: late joiners get it) and the ``setpoint``s ahead of the ticks: when clock tick k arrives
and tick k + 1 has no setpoint yet, one message per segment with the setpoints of the
``[trajectory] preview_ticks`` ticks P from k + 1 (Setpoint ``preview``), so the controllers never
wait for them (the path planner -> trajectory -> controller is off the chain's critical path
sim -> encoder -> controller -> sim) and the generator sends one message per segment every P ticks.
In realtime it sleeps between windows, until half a tick before the tick that needs the next one
is due (the ticks in between queue in Zenoh), so it wakes about twice per window instead of every
tick; not while the ticks are off the sim's schedule, as when it catches up (``TickSchedule``).
The rows are a commitment: a window is planned and sampled tick by tick when it is sent, so a goal
set that is in before its window starts at its own tick, as with P = 1; one that arrives later
starts at the first tick not yet sent (up to P - 1 ticks late).

A goal set is planned at the first tick at or after its goals' ``t`` (the start time the planner
asks for). From rest it is the paper's rest-to-rest plan. A newer goal set that arrives while a
move runs replaces it at that tick (``[trajectory] on_new_goal = "replan"``, the default): every
segment is replanned from its current setpoint state with ``common.trajectory.replan``
(continuous in position, velocity, acceleration and jerk, synchronised, within the joint
limits); with ``"queue"`` it waits until the move has ended. A goal set whose goals carry
``stop = true`` brings every segment to rest as fast as the limits allow
(``common.trajectory.stop``). A restarted trajectory generator adopts the latched plan and
continues it (a replanned one too: the Plan carries the state it started from), so the setpoints
do not jump and the move still ends at its goal. Only at start-up: once it serves ticks it is the
plan's author, and a newer plan from anybody else is rejected on ``@errors``.
"""

from __future__ import annotations

import collections
import math
import time

import numpy as np

from common.wire import messages as msg
from common.runtime.node import Node
from common.runtime.scheduling import Scheduling
from common.wire.config import Config
from common.sampling import feasibility_error
from common.trajectory import Motion, PointToPoint, motion_state, plan, replan, segment_durations, stop
from common.runtime.cli import load, service_parser

MAX_GOAL_SETS_AHEAD = 1000
"""A goal set this far ahead of the last planned one is implausible (a planner counts up by one):
rejected, so one absurd seq cannot make every real goal set after it look stale."""
MAX_PENDING_GOAL_SETS = 64
"""Incomplete or future goal sets kept at most (a flood of stray seqs cannot grow memory)."""
START_TOL_S = 1e-9
"""A tick this close (s) before a goal set's start time counts as at it (float rounding of k dt)."""


def goal_error(rho: tuple[float, float], d_ref: float, phi_max: float, theta_max: float) -> str | None:
    """Why a goal lies outside the sampled workspace (|rho| <= d phi_max, |theta| <= theta_max), or None."""
    why = feasibility_error(rho, d_ref, phi_max, theta_max)
    return f"rho: {why}" if why else None


class TrajectoryCore:
    """Goal collection, planning and sampling, without Zenoh."""

    def __init__(self, config: Config) -> None:
        self.K = config.K
        self.layouts = config.layouts()
        self.v_max, self.a_max = config.limits.v_max, config.limits.a_max
        self.mode, self.t_user = config.trajectory.mode, config.trajectory.t_user
        self.on_new_goal = config.trajectory.on_new_goal
        self.phi_max, self.theta_max = config.planner.phi_max, config.planner.theta_max
        self.trajs: list[PointToPoint | Motion] = [
            PointToPoint(np.asarray(s.start), np.asarray(s.start), 0.0) for s in config.segments]
        self.goals: dict[int, dict[int, tuple[float, float]]] = {}
        self.stops: set[int] = set()  # goal sets that ask for a stop
        self.starts: dict[int, float] = {}  # goal set -> sim time (s) it asks to start at
        self.goal_seq = 0
        self.plan_seq = 0
        self.plan_msg: msg.Plan | None = None

    def add_goal(self, k: int, goal: msg.Clarke) -> str | None:
        """Store a goal of segment k; returns a reason when it is rejected."""
        if not 0 <= k < self.K:
            return f"no segment {k} in this robot (0..{self.K - 1})"
        why = goal_error(goal.rho, self.layouts[k].d_ref, self.phi_max, self.theta_max)
        if why:
            return why  # also for an old seq: a bad goal is always reported
        if goal.seq <= self.goal_seq:
            return None  # already planned (a latched replay or a duplicate)
        if goal.seq > self.goal_seq + MAX_GOAL_SETS_AHEAD:
            return (f"seq: goal set {goal.seq} is more than {MAX_GOAL_SETS_AHEAD} ahead of the last planned "
                    f"{self.goal_seq}: implausible, ignored")
        if goal.seq not in self.goals and len(self.goals) >= MAX_PENDING_GOAL_SETS:
            if goal.seq > max(self.goals):
                return f"seq: {MAX_PENDING_GOAL_SETS} goal sets are pending already; {goal.seq} dropped"
            dropped = max(self.goals)  # keep the sets that come next
            del self.goals[dropped], self.starts[dropped]
            self.stops.discard(dropped)
        self.goals.setdefault(goal.seq, {})[k] = goal.rho
        self.starts[goal.seq] = max(self.starts.get(goal.seq, goal.t), goal.t)
        if goal.stop:
            self.stops.add(goal.seq)
        return None

    def _forget_goals_up_to(self, g: int) -> None:
        self.goals = {s: v for s, v in self.goals.items() if s > g}
        self.starts = {s: v for s, v in self.starts.items() if s in self.goals}
        self.stops = {s for s in self.stops if s in self.goals}

    def adopt(self, p: msg.Plan) -> bool:
        """Continue a plan published before (restart); False if it is not newer than ours."""
        if len(p.segments) != self.K or p.goal_seq < self.goal_seq or p.seq <= self.plan_seq:
            return False
        self.trajs = [msg.trajectory_of(p, s) for s in p.segments]
        self.goal_seq, self.plan_seq, self.plan_msg = p.goal_seq, p.seq, p
        self._forget_goals_up_to(p.goal_seq)
        return True

    @property
    def t_end(self) -> float:
        """Sim time (s) at which the current move ends."""
        return max(traj.t_end for traj in self.trajs)

    def setpoints_at(self, t: float) -> list[tuple[tuple[float, float], tuple[float, float], tuple[float, float]]]:
        """Position (m), velocity (m/s), acceleration (m/s^2) of every segment at sim time t (s), as
        float pairs (what a Setpoint carries)."""
        return [traj.sample_floats(t) for traj in self.trajs]

    def states_at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Setpoint state of every segment at t: position, velocity, acceleration, jerk, (K, 2) each."""
        rows = [motion_state(traj, t) for traj in self.trajs]
        return tuple(np.array([r[i] for r in rows]) for i in range(4))

    def maybe_plan(self, t: float) -> msg.Plan | None:
        """Plan the newest complete goal set from the setpoints at ``t``; the Plan message or None.

        A goal set starts at the first tick at or after its goals' ``t`` (the planner issues them
        ahead of time; that keeps lockstep runs deterministic). While a move runs, a newer goal
        set replaces it at once (``on_new_goal = "replan"``: every segment replanned from its
        setpoint state, :func:`common.trajectory.replan`) or waits for its end (``"queue"``).
        From rest it is the paper's plan (:func:`common.trajectory.plan`).
        """
        complete = [g for g, v in self.goals.items() if len(v) == self.K and g > self.goal_seq]
        if not complete:
            return None
        g = max(complete)
        if t < self.starts[g] - START_TOL_S:
            return None
        moving = t < self.t_end - START_TOL_S
        if moving and self.on_new_goal == "queue":
            return None
        replaced = self.plan_seq if moving else 0
        if g in self.stops:
            return self._publish(g, t, self._stop(t), replaced)
        goals = np.array([self.goals[g][k] for k in range(self.K)])
        if moving:
            pos, vel, acc, jerk = self.states_at(t)
            r = replan(pos, goals, self.layouts, self.v_max, self.a_max, vel, acc, jerk, t_user=self.t_user,
                       mode=self.mode, t0=t)
            self.trajs = r.motions
            return self._publish(g, t, (r.T, r.motions, r.T_own), replaced)
        starts = np.array([pos for pos, _, _ in self.setpoints_at(t)])
        T, self.trajs = plan(starts, goals, self.layouts, self.v_max, self.a_max, t_user=self.t_user,
                             mode=self.mode, t0=t)
        own = segment_durations(starts, goals, self.layouts, self.v_max, self.a_max, t_user=self.t_user,
                                mode=self.mode)
        return self._publish(g, t, (T, self.trajs, own), 0)

    def _stop(self, t: float) -> tuple[float, list, np.ndarray]:
        pos, vel, acc, jerk = self.states_at(t)
        r = stop(pos, self.layouts, self.v_max, self.a_max, vel, acc, jerk, mode=self.mode, t0=t)
        self.trajs = r.motions
        return r.T, r.motions, r.T_own

    def _publish(self, g: int, t: float, planned: tuple, replaced: int) -> msg.Plan:
        T, trajs, own = planned
        self.goal_seq = g
        self.plan_seq += 1
        self._forget_goals_up_to(g)
        segments = []
        for traj, T_own in zip(trajs, own):
            seg = msg.PlanSegment(start=msg.vec2(traj.start), goal=msg.vec2(traj.goal), T_own=float(T_own))
            if isinstance(traj, Motion):
                seg = msg.PlanSegment(
                    start=seg.start, goal=seg.goal, T_own=seg.T_own, start_rho_dot=msg.vec2(traj.rho_dot),
                    start_rho_ddot=msg.vec2(traj.rho_ddot), start_rho_dddot=msg.vec2(traj.rho_dddot),
                    T_brake=traj.T_brake, T_ramp=traj.T_ramp)
            segments.append(seg)
        self.plan_msg = msg.Plan(seq=self.plan_seq, t=t, stamp_ns=msg.now_ns(), t0=t, T=float(T), mode=self.mode,
                                 goal_seq=g, replaces=replaced, segments=tuple(segments))
        return self.plan_msg


class ResendGate:
    """Lets the setpoints of a re-sent tick out again at most once per ``gap_s`` (s, monotonic).

    In lockstep the sim re-sends an unanswered tick every ``[sim] resend_s``; a generator that was
    frozen meanwhile (SIGSTOP, a long pause) finds those copies queued and would answer each with the
    same setpoints, a burst of identical express messages that overflows its links' transmit queues
    (Zenoh drops what waits there over 1 ms), so an observer loses samples. One answer per copy the
    sim actually re-sent in time is enough: a controller that missed one gets it from the next."""

    def __init__(self, gap_s: float) -> None:
        self.gap_s = gap_s
        self._last = (-1, -math.inf)

    def allow(self, seq: int, now: float) -> bool:
        last_seq, at = self._last
        if seq == last_seq and now - at < self.gap_s:
            return False
        self._last = (seq, now)
        return True


class SetpointWindows:
    """Which setpoints go out on each tick, without Zenoh: windows of ``preview`` ticks.

    When tick k arrives and tick k + 1 has no setpoint yet, the window of ticks k + 1 .. k + P is
    planned and sampled tick by tick (:meth:`TrajectoryCore.maybe_plan` at each tick's time, as
    with P = 1), from tick k itself at the start, after a restart or after a gap. Sim time of
    tick j is ``j dt`` (as the sim computes it), the arriving tick's own ``t`` for tick k.
    """

    def __init__(self, core: TrajectoryCore, preview: int) -> None:
        self.core, self.preview = core, preview
        self.served = -1     # newest tick seen
        self.committed = -1  # newest tick whose setpoints are out

    def advance(self, seq: int, t: float, dt: float) -> list[tuple[list[msg.Plan], list[msg.Setpoint]]]:
        """Tick ``seq`` (newer than :attr:`served`) arrived: the windows to send, each as the plans
        made in it and one Setpoint per segment (its first tick, the rest in ``preview``)."""
        self.served = seq
        out = []
        while self.committed < seq + 1:
            first = max(self.committed + 1, seq)
            own = first == seq and t < (seq + 1) * dt  # a sim whose t runs ahead: k dt (rows must increase)
            out.append(self._window(first, t if own else first * dt, dt))
            self.committed = first + self.preview - 1
        return out

    def idle_s(self, schedule: TickSchedule, dt: float, now: float) -> float:
        """Realtime: how long (s) the generator may sleep at ``now`` (``time.perf_counter()`` s)
        without missing a tick that needs a window: until half a tick before tick :attr:`committed`
        is due on the sim's ``schedule``. 0 when the next tick needs a window, and while the ticks
        are off the schedule (:meth:`TickSchedule.steady`: they may come closer than ``dt``)."""
        if self.committed - self.served < 2 or not schedule.steady(dt):
            return 0.0
        return max(0.0, schedule.due(self.committed, dt) - 0.5 * dt - now)

    def _window(self, first: int, t_first: float, dt: float) -> tuple[list[msg.Plan], list[msg.Setpoint]]:
        plans, rows = [], []
        for j in range(first, first + self.preview):
            t = t_first if j == first else j * dt
            new_plan = self.core.maybe_plan(t)
            if new_plan is not None:
                plans.append(new_plan)
            rows.append((t, self.core.setpoints_at(t)))
        stamp = msg.now_ns()
        t0, first_row = rows[0]
        setpoints = [msg.Setpoint(seq=first, t=t0, stamp_ns=stamp, rho=pos, rho_dot=vel, rho_ddot=acc,
                                  preview=tuple(msg.preview_row(t, *sps[k]) for t, sps in rows[1:]))
                     for k, (pos, vel, acc) in enumerate(first_row)]
        return plans, setpoints


class TickSchedule:
    """When the sim's ticks arrive here in realtime: tick k at about ``origin + k dt``, ``origin``
    being the earliest ``arrival - k dt`` of the last ``window`` ticks noted (local
    ``time.perf_counter()`` s). A tick taken late (queued while the loop slept) only looks later, so
    the earliest one of a few windows is the sim's schedule plus the transport's latency. A sim that
    fell behind (a stall) or is ahead of the wall clock (another framework's sim, or a warm-up not
    paced as clarkeflow's) publishes its ticks as fast as the chain answers them until it is on
    time: the newest tick is then later, or earlier, than its due time."""

    def __init__(self, window: int) -> None:
        self._offsets: collections.deque[float] = collections.deque(maxlen=window)

    def note(self, seq: int, dt: float, arrival: float) -> None:
        """Tick ``seq`` (period ``dt`` s) arrived, or was taken, at ``arrival``."""
        self._offsets.append(arrival - seq * dt)

    def due(self, seq: int, dt: float) -> float:
        """When tick ``seq`` arrives on schedule (perf_counter s)."""
        return min(self._offsets) + seq * dt

    def steady(self, dt: float) -> bool:
        """The newest tick came within half a tick of its due time by the ticks before it: not later
        (a sim that fell behind, catching up) and not earlier (a sim ahead of the wall clock sends
        ticks as fast as the chain answers them)."""
        if len(self._offsets) < 2:
            return False
        *before, newest = self._offsets
        origin = min(before)
        return origin - 0.5 * dt <= newest <= origin + 0.5 * dt


def run(node: Node, config: Config) -> None:
    """Plans from the goals and publishes the setpoints ahead of the ticks (:class:`SetpointWindows`):
    a controller finds its setpoint already there. Realtime: between windows the loop sleeps
    (:meth:`SetpointWindows.idle_s`; a stop ends the sleep)."""
    keys = node.keys
    core = TrajectoryCore(config)
    windows = SetpointWindows(core, config.trajectory.preview_ticks)
    plan_pub = node.publisher(keys.plan, msg.Plan, realtime=False, latched=True)
    setpoint_pubs = [node.publisher(keys.setpoint(k), msg.Setpoint) for k in range(core.K)]
    sent: list[tuple[int, int, list[bytes]]] = []  # first and last tick, payloads: the newest two windows
    resends = ResendGate(config.sim.resend_s / 2)

    def on_plan(p: msg.Plan, key: str) -> None:
        if sent:  # serving ticks: this generator plans itself (its own plans come back here too)
            if p.seq > core.plan_seq:
                node.reject(key, f"plan {p.seq}: not adopted, a plan is adopted only at start-up "
                                 f"(this generator's newest is {core.plan_seq})", p.seq)
            return
        if core.adopt(p):
            plan_pub.put(p)  # keep serving it to late joiners
            node.log(f"continuing plan {p.seq} (goal set {p.goal_seq}, ends at t = {p.t_end:.2f} s)")

    def on_goal(g: msg.Clarke, key: str) -> None:
        k = keys.segment_of(key)
        why = core.add_goal(-1 if k is None else k, g)
        if why:
            node.reject(key, why, g.seq)

    newest: msg.Tick | None = None  # the newest tick served
    schedule = TickSchedule(2 * windows.preview + 2)  # two windows: each has one tick taken as it arrived

    def on_tick(tick: msg.Tick, key: str) -> None:
        if tick.seq < windows.served:
            return  # older than what we serve
        if tick.seq == windows.served:  # the sim re-sent the tick: the same setpoints again (once per copy in time)
            if resends.allow(tick.seq, time.monotonic()):
                for first, last, payloads in sent:
                    if first <= tick.seq + 1 and tick.seq <= last:  # the windows of ticks k and k + 1
                        for pub, payload in zip(setpoint_pubs, payloads):
                            pub.put_raw(payload)
            return
        for plans, setpoints in windows.advance(tick.seq, tick.t, tick.dt):
            for p in plans:
                plan_pub.put(p)
                node.log(f"plan {p.seq}: goal set {p.goal_seq}, T = {p.T:.3f} s from t = {p.t0:.2f} s")
            first = setpoints[0].seq
            payloads = [pub.put(sp) for pub, sp in zip(setpoint_pubs, setpoints)]
            sent.append((first, first + windows.preview - 1, payloads))
            del sent[:-2]
        node.sim_time = tick.t
        node.rate.mark()
        node.clock_mode(tick.lockstep)
        node.detail["plan"] = core.plan_seq
        nonlocal newest
        newest = tick
        schedule.note(tick.seq, tick.dt, clock.received_at)

    # Drained in this order: plans first (a restart adopts the latched plan before serving a tick), then
    # goals, then ticks. At start-up the clock runs while the latched fetch is still out, so one batch
    # may hold early ticks together with the fetched goals: a goal set named for tick 0 must still start
    # at tick 0, or a lockstep run would depend on that race.
    node.subscribe(keys.plan, msg.Plan, on_plan, latched=True)
    node.subscribe(keys.goal("*"), msg.Clarke, on_goal, depth=4 * core.K, latched=True)
    # deep enough for the ticks that queue while the loop sleeps between windows (each is still counted)
    clock = node.subscribe(keys.clock, msg.Tick, on_tick, depth=max(8, windows.preview + 2), trigger=True)
    node.set_state(msg.State.CATCHING_UP)
    node.wait_latched()
    node.ready()
    node.set_state(msg.State.RUNNING)
    while node.running:
        node.spin()
        if newest is not None and not newest.lockstep:  # realtime: no wake-up for ticks already served
            node.stop_event.wait(windows.idle_s(schedule, newest.dt, time.perf_counter()))


def main(argv: list[str], prog: str = "clarkeflow trajectory") -> int:
    p = service_parser(prog, __doc__.splitlines()[0])
    args, config, settings = load(p, argv)
    with Node("trajectory", settings, watch_peers=("sim", "planner", "controller/*"),
              scheduling=Scheduling.from_config(config, "chain")) as node:
        run(node, config)
    return 0
