"""``clarkeflow trajectory``: synchronised heptic point-to-point trajectories on the manifold.

Collects one goal per segment (``seg/<k>/goal``, a set shares its ``seq``), plans from the
current setpoints with ``common.trajectory.plan`` (mode ``[trajectory] mode``: the paper's
manifold limits by default) synchronised to the longest duration, publishes the ``plan``
(latched: late joiners get it) and, on every clock tick k, one ``setpoint`` per segment for tick
k + 1: one tick ahead, so the controllers never wait for it (the path planner -> trajectory ->
controller is off the chain's critical path sim -> encoder -> controller -> sim).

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


def run(node: Node, config: Config) -> None:
    """Plans from the goals and, when tick k arrives, publishes the setpoints of tick k + 1 (and of
    tick k itself for the first tick it sees): a controller finds its setpoint already there."""
    keys = node.keys
    core = TrajectoryCore(config)
    plan_pub = node.publisher(keys.plan, msg.Plan, realtime=False, latched=True)
    setpoint_pubs = [node.publisher(keys.setpoint(k), msg.Setpoint) for k in range(core.K)]
    sent: dict[int, list[bytes]] = {}  # tick -> setpoint payloads published for it (the newest two)
    resends = ResendGate(config.sim.resend_s / 2)

    def publish_setpoints(seq: int, t: float) -> None:
        new_plan = core.maybe_plan(t)
        if new_plan is not None:
            plan_pub.put(new_plan)
            node.log(f"plan {new_plan.seq}: goal set {new_plan.goal_seq}, T = {new_plan.T:.3f} s "
                     f"from t = {new_plan.t0:.2f} s")
        stamp = msg.now_ns()
        sent[seq] = [pub.put(msg.Setpoint(seq=seq, t=t, stamp_ns=stamp, rho=pos, rho_dot=vel, rho_ddot=acc))
                     for pub, (pos, vel, acc) in zip(setpoint_pubs, core.setpoints_at(t))]
        for old in [s for s in sent if s < seq - 1]:
            del sent[old]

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

    def on_tick(tick: msg.Tick, key: str) -> None:
        newest = max(sent, default=-1)
        if tick.seq < newest - 1:
            return  # older than what we serve
        if tick.seq + 1 <= newest:  # the sim re-sent the tick: the same setpoints again (once per copy in time)
            if not resends.allow(tick.seq, time.monotonic()):
                return
            for seq in (tick.seq, tick.seq + 1):
                for pub, payload in zip(setpoint_pubs, sent.get(seq, ())):
                    pub.put_raw(payload)
            return
        if tick.seq not in sent:  # the first tick seen (start, restart, or after a gap)
            publish_setpoints(tick.seq, tick.t)
        publish_setpoints(tick.seq + 1, (tick.seq + 1) * tick.dt)  # k dt, as the sim computes t
        node.sim_time = tick.t
        node.rate.mark()
        node.clock_mode(tick.lockstep)
        node.detail["plan"] = core.plan_seq

    # Drained in this order: plans first (a restart adopts the latched plan before serving a tick), then
    # goals, then ticks. At start-up the clock runs while the latched fetch is still out, so one batch
    # may hold early ticks together with the fetched goals: a goal set named for tick 0 must still start
    # at tick 0, or a lockstep run would depend on that race.
    node.subscribe(keys.plan, msg.Plan, on_plan, latched=True)
    node.subscribe(keys.goal("*"), msg.Clarke, on_goal, depth=4 * core.K, latched=True)
    node.subscribe(keys.clock, msg.Tick, on_tick, depth=8, trigger=True)
    node.set_state(msg.State.CATCHING_UP)
    node.wait_latched()
    node.ready()
    node.set_state(msg.State.RUNNING)
    while node.running:
        node.spin()


def main(argv: list[str], prog: str = "clarkeflow trajectory") -> int:
    p = service_parser(prog, __doc__.splitlines()[0])
    args, config, settings = load(p, argv)
    with Node("trajectory", settings, watch_peers=("sim", "planner", "controller/*"),
              scheduling=Scheduling.from_config(config, "chain")) as node:
        run(node, config)
    return 0
