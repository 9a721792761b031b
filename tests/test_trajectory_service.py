"""Tests for the trajectory service's pure core (services.trajectory): goals, planning, sampling."""

import math
from pathlib import Path

import numpy as np
import pytest

from common.wire import messages as msg
from common.wire.config import load_config
from common.sampling import FEASIBILITY_TOL_RAD
from services.trajectory import TrajectoryCore, goal_error

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load_config(ROOT / "deploy" / "demo.toml")
D = 0.01
PHI_MAX = 2 * math.pi / 3


def goal(seq, rho):
    return msg.Clarke(seq=seq, t=0.0, rho=tuple(float(x) for x in rho))


def goal_set(core, seq, rhos):
    for k, rho in enumerate(rhos):
        assert core.add_goal(k, goal(seq, rho)) is None


GOALS = np.array([[0.01, 0.0], [0.0, -0.015], [-0.005, 0.005], [0.002, 0.001]])


# ---------------------------------------------------------------- goal_error

@pytest.mark.parametrize("rho", [(0.0, 0.0), (D * PHI_MAX, 0.0), (0.0, -D * PHI_MAX), (-D * PHI_MAX, 0.0),
                                 (D * (PHI_MAX + FEASIBILITY_TOL_RAD / 2), 0.0), (1e-4, -1e-4)])
def test_goal_error_accepts_the_workspace(rho):
    assert goal_error(rho, D, PHI_MAX, math.pi) is None


def test_goal_error_rejects_a_large_bending_angle():
    why = goal_error((D * PHI_MAX * 1.01, 0.0), D, PHI_MAX, math.pi)
    assert why and "phi = 2.1153 rad exceeds phi_max = 2.0944 rad" in why


def test_goal_error_rejects_a_bending_plane_outside_theta_max():
    assert goal_error((0.0, 0.005), D, PHI_MAX, math.pi / 4) is not None
    assert "theta = 1.5708 rad outside [-0.7854, 0.7854]" in goal_error((0.0, 0.005), D, PHI_MAX, math.pi / 4)
    assert goal_error((0.005, 0.004), D, PHI_MAX, math.pi / 4) is None
    assert goal_error((0.0, 0.0), D, PHI_MAX, 0.0) is None  # straight: any plane


def test_goal_error_uses_d_ref():
    assert goal_error((0.02 * 2.0, 0.0), 0.02, PHI_MAX, math.pi) is None
    assert goal_error((0.02 * 2.0, 0.0), 0.01, PHI_MAX, math.pi) is not None


# ---------------------------------------------------------------- goals

def test_initial_setpoints_hold_the_start():
    core = TrajectoryCore(CONFIG)
    for pos, vel, acc in core.setpoints_at(1.0):
        np.testing.assert_array_equal(pos, [0.0, 0.0])
        np.testing.assert_array_equal(vel, [0.0, 0.0])
        np.testing.assert_array_equal(acc, [0.0, 0.0])
    assert core.maybe_plan(0.0) is None


def test_incomplete_goal_set_is_not_planned():
    core = TrajectoryCore(CONFIG)
    for k in range(3):
        core.add_goal(k, goal(1, GOALS[k]))
    assert core.maybe_plan(0.0) is None
    core.add_goal(3, goal(1, GOALS[3]))
    assert core.maybe_plan(0.0) is not None


def test_bad_goals_are_rejected_with_a_reason():
    core = TrajectoryCore(CONFIG)
    assert "no segment 4" in core.add_goal(4, goal(1, (0.0, 0.0)))
    assert "no segment -1" in core.add_goal(-1, goal(1, (0.0, 0.0)))
    assert "exceeds phi_max" in core.add_goal(0, goal(1, (0.03, 0.0)))
    assert core.goals == {}


def test_an_out_of_range_goal_is_reported_even_with_an_old_seq():
    core = TrajectoryCore(CONFIG)
    goal_set(core, 1, GOALS)
    core.maybe_plan(0.0)
    assert core.add_goal(0, goal(1, GOALS[0])) is None  # a replay: silently ignored
    assert core.add_goal(0, goal(0, (0.5, 0.0))) is not None


def test_duplicate_goal_sets_are_planned_once():
    core = TrajectoryCore(CONFIG)
    goal_set(core, 1, GOALS)
    assert core.maybe_plan(0.0) is not None
    goal_set(core, 1, GOALS)  # latched replay
    assert core.maybe_plan(10.0) is None
    assert core.plan_seq == 1 and core.goal_seq == 1


# ---------------------------------------------------------------- planning

def test_plan_is_synchronised_and_respects_the_joint_limits():
    core = TrajectoryCore(CONFIG)
    goal_set(core, 1, GOALS)
    p = core.maybe_plan(0.5)
    assert p.seq == 1 and p.goal_seq == 1 and p.t0 == 0.5 and p.mode == msg.PlanMode.PAPER
    own = [s.T_own for s in p.segments]
    assert p.T == pytest.approx(max(own)) and min(own) < p.T
    for s, g in zip(p.segments, GOALS):
        assert s.start == (0.0, 0.0)
        np.testing.assert_allclose(s.goal, g)
    ts = np.arange(0.5, 0.5 + p.T + 0.02, 0.01)
    v_max, a_max = CONFIG.limits.v_max, CONFIG.limits.a_max
    for k, (traj, layout) in enumerate(zip(core.trajs, CONFIG.layouts())):
        assert traj.t0 == 0.5 and traj.T == p.T
        pos, vel, acc = traj.sample(ts)
        assert np.max(np.abs(layout.decode(vel))) <= v_max * (1 + 1e-9), k
        assert np.max(np.abs(layout.decode(acc))) <= a_max * (1 + 1e-9), k
        np.testing.assert_allclose(pos[-1], GOALS[k], atol=1e-15)
        np.testing.assert_array_equal(vel[-1], [0.0, 0.0])
    # every segment ends at the same tick: the last tick with nonzero velocity is the same
    last_moving = []
    for pos_vel_acc in zip(*[core.setpoints_at(float(t)) for t in ts]):
        moving = [i for i, (_, v, _) in enumerate(pos_vel_acc) if np.any(v != 0)]
        last_moving.append(moving[-1])
    assert len(set(last_moving)) == 1


def test_setpoint_message_fields_match_the_core():
    core = TrajectoryCore(CONFIG)
    goal_set(core, 1, GOALS)
    p = core.maybe_plan(0.0)
    back = msg.decode(msg.Plan, msg.encode(p))
    assert back == p


QUEUE = CONFIG.with_values(trajectory={"on_new_goal": "queue"})


def test_next_goal_set_waits_for_the_move_to_end_and_starts_at_rest():
    core = TrajectoryCore(QUEUE)
    goal_set(core, 1, GOALS)
    p1 = core.maybe_plan(0.0)
    goal_set(core, 2, -GOALS)
    mid = p1.T / 2
    assert core.maybe_plan(mid) is None, "a move is never replanned while it runs"
    p2 = core.maybe_plan(p1.t_end)
    assert p2 is not None and p2.seq == 2 and p2.goal_seq == 2 and p2.t0 == p1.t_end
    for s, g in zip(p2.segments, GOALS):
        np.testing.assert_allclose(s.start, g)


def test_newest_complete_goal_set_wins():
    core = TrajectoryCore(CONFIG)
    goal_set(core, 1, GOALS)
    goal_set(core, 2, GOALS / 2)
    p = core.maybe_plan(0.0)
    assert p.goal_seq == 2 and core.goals == {}
    np.testing.assert_allclose(p.segments[0].goal, GOALS[0] / 2)


def test_exact_mode_is_never_slower_than_paper_mode():
    paper = TrajectoryCore(CONFIG)
    exact = TrajectoryCore(CONFIG.with_values(trajectory={"mode": "exact"}))
    for core in (paper, exact):
        goal_set(core, 1, GOALS)
    tp, te = paper.maybe_plan(0.0).T, exact.maybe_plan(0.0).T
    assert te <= tp


def test_t_user_is_a_minimum_duration():
    core = TrajectoryCore(CONFIG.with_values(trajectory={"t_user": 30.0}))
    goal_set(core, 1, GOALS)
    assert core.maybe_plan(0.0).T == pytest.approx(30.0)


def test_zero_move_gives_a_hold():
    core = TrajectoryCore(CONFIG)
    goal_set(core, 1, np.zeros((4, 2)))
    p = core.maybe_plan(0.0)
    assert p.T == 0.0
    for pos, vel, _ in core.setpoints_at(0.0):
        np.testing.assert_array_equal(pos, [0.0, 0.0])
        np.testing.assert_array_equal(vel, [0.0, 0.0])


def test_arbitrary_layouts_plan_within_their_limits():
    raw = {k: dict(v) for k, v in CONFIG.raw.items()}
    raw["segments"] = {"1": {"psi": [0.1, 1.9, 3.0, 4.4], "d": [0.010, 0.012, 0.009, 0.011]},
                       "2": {"n": 3, "d": 0.008}}
    from common.wire.config import parse_config
    cfg = parse_config(raw)
    core = TrajectoryCore(cfg)
    goals = np.array([[0.01, 0.0], [0.0, -0.012], [-0.004, 0.008], [0.002, 0.001]])
    goal_set(core, 1, goals)
    p = core.maybe_plan(0.0)
    ts = np.linspace(0.0, p.T, 2001)
    for traj, layout in zip(core.trajs, cfg.layouts()):
        _, vel, acc = traj.sample(ts)
        assert np.max(np.abs(layout.decode(vel))) <= cfg.limits.v_max * (1 + 1e-9)
        assert np.max(np.abs(layout.decode(acc))) <= cfg.limits.a_max * (1 + 1e-9)


# ---------------------------------------------------------------- restart: adopting a plan

def test_a_restarted_core_adopts_the_plan_and_continues_it_exactly():
    first = TrajectoryCore(CONFIG)
    goal_set(first, 1, GOALS)
    p = msg.decode(msg.Plan, msg.encode(first.maybe_plan(1.0)))
    restarted = TrajectoryCore(CONFIG)
    assert restarted.adopt(p)
    for t in (1.0, 1.0 + p.T / 3, 1.0 + p.T, 99.0):
        for (a, va, aa), (b, vb, ab) in zip(first.setpoints_at(t), restarted.setpoints_at(t)):
            np.testing.assert_array_equal(a, b)
            np.testing.assert_array_equal(va, vb)
            np.testing.assert_array_equal(aa, ab)
    goal_set(restarted, 1, GOALS)  # the planner's latched goals of the same move
    assert restarted.maybe_plan(1.0 + p.T) is None, "an adopted move is not planned again"
    assert not restarted.adopt(p), "the same plan is not adopted twice"


def test_adopt_rejects_plans_for_another_robot_or_older_ones():
    core = TrajectoryCore(CONFIG)
    goal_set(core, 1, GOALS)
    core.maybe_plan(0.0)
    goal_set(core, 2, GOALS / 2)
    newest = core.maybe_plan(100.0)
    older = msg.Plan(seq=1, t=0.0, t0=0.0, T=1.0, mode=msg.PlanMode.PAPER, goal_seq=1, segments=newest.segments)
    assert not core.adopt(older)
    three = msg.Plan(seq=9, t=0.0, t0=0.0, T=1.0, mode=msg.PlanMode.PAPER, goal_seq=9, segments=newest.segments[:3])
    assert not core.adopt(three)


def test_a_goal_set_starts_at_its_start_time():
    """The planner issues goals ahead of time; the move starts at the first tick at or after goal.t."""
    core = TrajectoryCore(CONFIG)
    for k, rho in enumerate(GOALS):
        core.add_goal(k, msg.Clarke(seq=1, t=0.5, rho=tuple(rho)))
    for tick in range(50):
        assert core.maybe_plan(tick * 0.01) is None, tick
    p = core.maybe_plan(50 * 0.01)
    assert p is not None and p.t0 == 0.5


def test_a_late_goal_set_starts_at_once():
    core = TrajectoryCore(CONFIG)
    for k, rho in enumerate(GOALS):
        core.add_goal(k, msg.Clarke(seq=1, t=0.5, rho=tuple(rho)))
    assert core.maybe_plan(3.0).t0 == 3.0


def test_pending_goal_sets_are_bounded():
    from services.trajectory import MAX_PENDING_GOAL_SETS
    core = TrajectoryCore(CONFIG)
    for seq in range(100, 100 + MAX_PENDING_GOAL_SETS):
        assert core.add_goal(0, goal(seq, GOALS[0])) is None
    assert "pending already" in core.add_goal(0, goal(900, GOALS[0]))
    assert core.add_goal(0, goal(1, GOALS[0])) is None, "a set that comes next is kept, the farthest dropped"
    assert len(core.goals) == MAX_PENDING_GOAL_SETS and 1 in core.goals
    goal_set(core, 1, GOALS)
    assert core.maybe_plan(0.0).goal_seq == 1


def test_an_absurd_goal_seq_is_rejected_and_real_goal_sets_still_plan():
    """Issue 15's scenario: one well-formed goal per segment with an absurd (but < 2^53) seq."""
    core = TrajectoryCore(CONFIG)
    forged = 2**52
    for k in range(core.K):
        why = core.add_goal(k, msg.Clarke(seq=forged, t=0.0, rho=(0.0, 0.0)))
        assert why is not None and f"goal set {forged} is more than" in why
    for k in range(core.K):
        assert core.add_goal(k, msg.Clarke(seq=1, t=0.0, rho=(0.001, 0.0))) is None
    assert core.maybe_plan(0.0) is not None and core.goal_seq == 1


# ---------------------------------------------------------------- replanning from the moving state

def joint_peaks(core, traj, k, t0, t1, points=4001):
    """Largest decoded joint velocity and acceleration of segment k over [t0, t1] (m/s, m/s^2)."""
    _, vel, acc = traj.sample(np.linspace(t0, t1, points))
    lay = core.layouts[k]
    return np.abs(lay.decode(vel)).max(), np.abs(lay.decode(acc)).max()


@pytest.mark.parametrize("mode", ["paper", "exact"])
def test_a_newer_goal_set_replaces_the_move_continuously(mode):
    core = TrajectoryCore(CONFIG.with_values(trajectory={"mode": mode}))
    goal_set(core, 1, GOALS)
    p1 = core.maybe_plan(0.0)
    t_switch = round(p1.T * 0.4, 2)
    before = core.states_at(t_switch)
    goal_set(core, 2, -GOALS)
    p2 = core.maybe_plan(t_switch)
    assert p2 is not None and p2.replaces == p1.seq and p2.goal_seq == 2 and p2.t0 == t_switch
    after = core.states_at(t_switch)
    for b, a in zip(before, after):  # position, velocity, acceleration, jerk: no step
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    for s, (pos, vel, acc, jerk) in zip(p2.segments, zip(*before)):
        np.testing.assert_array_equal(s.start, pos)
        np.testing.assert_array_equal(s.start_rho_dot, vel)
        np.testing.assert_array_equal(s.start_rho_ddot, acc)
        np.testing.assert_array_equal(s.start_rho_dddot, jerk)
    for k, traj in enumerate(core.trajs):
        assert traj.t_end == p2.t_end
        v_peak, a_peak = joint_peaks(core, traj, k, t_switch, p2.t_end)
        assert v_peak <= CONFIG.limits.v_max * (1 + 1e-9) and a_peak <= CONFIG.limits.a_max * (1 + 1e-9)
    for (pos, vel, acc), g in zip(core.setpoints_at(p2.t_end), -GOALS):
        np.testing.assert_allclose(pos, g, atol=1e-15)
        assert not any(vel) and not any(acc)
    assert msg.decode(msg.Plan, msg.encode(p2)) == p2


def test_a_restarted_core_continues_a_replanned_plan_exactly():
    first = TrajectoryCore(CONFIG)
    goal_set(first, 1, GOALS)
    first.maybe_plan(0.0)
    goal_set(first, 2, -GOALS / 2)
    p = msg.decode(msg.Plan, msg.encode(first.maybe_plan(1.5)))
    restarted = TrajectoryCore(CONFIG)
    assert restarted.adopt(p)
    for t in np.linspace(1.5, p.t_end + 1.0, 97):
        for a, b in zip(first.states_at(float(t)), restarted.states_at(float(t))):
            np.testing.assert_array_equal(a, b)


def test_queue_mode_keeps_the_move_and_plans_from_rest():
    core = TrajectoryCore(QUEUE)
    goal_set(core, 1, GOALS)
    p1 = core.maybe_plan(0.0)
    goal_set(core, 2, -GOALS)
    assert core.maybe_plan(1.0) is None
    p2 = core.maybe_plan(p1.t_end)
    assert p2.replaces == 0 and all(not any(s.start_rho_dot) for s in p2.segments)


def test_a_stop_goal_set_brings_every_segment_to_rest():
    core = TrajectoryCore(CONFIG)
    goal_set(core, 1, GOALS)
    p1 = core.maybe_plan(0.0)
    t_stop = round(p1.T / 2, 2)
    _, vel, _, _ = core.states_at(t_stop)
    assert np.abs(vel).max() > 1e-3
    for k in range(CONFIG.K):
        assert core.add_goal(k, msg.Clarke(seq=2, t=0.0, rho=(0.0, 0.0), stop=True)) is None
    p2 = core.maybe_plan(t_stop)
    assert p2.replaces == 1 and p2.T < p1.t_end - t_stop, "a stop is faster than finishing the move"
    for k, (traj, s) in enumerate(zip(core.trajs, p2.segments)):
        assert s.T_brake == s.T_own <= p2.T
        v_peak, a_peak = joint_peaks(core, traj, k, t_stop, p2.t_end)
        assert v_peak <= CONFIG.limits.v_max * (1 + 1e-9) and a_peak <= CONFIG.limits.a_max * (1 + 1e-9)
        pos, vel, acc = traj.sample(t_stop + s.T_brake)
        assert not vel.any() and not acc.any()
        np.testing.assert_array_equal(pos, s.goal)


def test_a_backlog_of_one_re_sent_tick_is_answered_once_per_gap():
    from services.trajectory import ResendGate
    gate = ResendGate(0.125)
    assert gate.allow(184, 10.0)
    assert not gate.allow(184, 10.0) and not gate.allow(184, 10.1)  # queued copies drained at once
    assert gate.allow(184, 10.2)  # the sim's next re-send, a resend period later
    assert gate.allow(185, 10.21) and gate.allow(184, 10.22)  # another tick is never held back


# ---------------------------------------------------------------- setpoint windows (preview)
from services.trajectory import SetpointWindows, TickSchedule  # noqa: E402

DT = CONFIG.sim.dt


def run_windows(preview, ticks, goals_at, start_at=0):
    """Tick ``start_at`` .. ticks - 1 through SetpointWindows; ``goals_at[tick]`` = (seq, start t, rhos, stop)
    added when that tick arrives, before it is served. Returns the setpoints per tick and segment
    (expanded), the plans, and the number of Setpoint messages per segment."""
    core = TrajectoryCore(CONFIG)
    windows = SetpointWindows(core, preview)
    per_tick, plans, messages = {}, [], 0
    for tick in range(start_at, ticks):
        if tick in goals_at:
            seq, t0, rhos, stop = goals_at[tick]
            for k, rho in enumerate(rhos):
                assert core.add_goal(k, msg.Clarke(seq=seq, t=t0, rho=tuple(map(float, rho)), stop=stop)) is None
        for new_plans, setpoints in windows.advance(tick, tick * DT, DT):
            plans += new_plans
            messages += 1
            assert [sp.seq for sp in setpoints] == [setpoints[0].seq] * CONFIG.K
            assert len(setpoints[0].preview) == preview - 1
            for k, sp in enumerate(setpoints):
                decoded = msg.decode(msg.Setpoint, msg.encode(sp))  # what goes on the wire is valid
                for one in decoded.ticks():
                    per_tick[(one.seq, k)] = (one.t, one.rho, one.rho_dot, one.rho_ddot)
    return per_tick, [(p.seq, p.goal_seq, p.t0, p.T, p.replaces) for p in plans], messages


MOVES = {0: (1, 0.0, GOALS, False), 40: (2, 0.75, -GOALS / 2, False), 120: (3, 2.0, GOALS / 3, False)}


@pytest.mark.parametrize("preview", [2, 5, 7, 20])
def test_a_preview_sends_the_setpoints_and_plans_of_one_message_per_tick(preview):
    """With goal sets that are in before their windows, every tick's setpoint and every plan (its
    start tick included, mid-move replans too) equal those of one message per tick, to the bit;
    the generator sends one message per segment every ``preview`` ticks."""
    ticks = 300
    base, base_plans, base_messages = run_windows(1, ticks, MOVES)
    mine, plans, messages = run_windows(preview, ticks, MOVES)
    assert base_messages == ticks + 1  # tick 0 and 1 at the first tick, then one per tick
    assert len(base_plans) == 3 and base_plans[1][4] == 1  # the second replaces the first mid-move
    assert plans == base_plans
    assert {key: mine[key] for key in base} == base
    assert messages == -(-(ticks + 1) // preview)  # windows from tick 0: ceil((ticks + 1) / P)


def test_a_goal_set_later_than_its_window_starts_at_the_first_tick_not_sent():
    """A stop due at once (t = 0): with P = 1 it starts at the tick after it arrived. With P = 5 the
    windows are ticks 0-4, 5-9, ..., 55-59 (sent at tick 54), 60-64 (sent at tick 59): arriving at
    tick 59 it starts at tick 60 as well, arriving at tick 55 at tick 60 too (4 = P - 1 ticks late,
    the most), and the ticks in between keep the setpoints sent."""
    on_time = {0: MOVES[0], 59: (2, 0.0, GOALS, True)}
    assert run_windows(1, 200, on_time)[1][1][2] == pytest.approx(60 * DT)
    assert run_windows(5, 200, on_time)[1][1][2] == pytest.approx(60 * DT)
    late = {0: MOVES[0], 55: (2, 0.0, GOALS, True)}
    base, base_plans, _ = run_windows(1, 200, late)
    mine, plans, _ = run_windows(5, 200, late)
    assert base_plans[1][2] == pytest.approx(56 * DT)
    assert plans[1][2] == pytest.approx(60 * DT)
    assert all(mine[(tick, k)] == base[(tick, k)] for tick in range(56) for k in range(CONFIG.K))
    assert mine[(59, 0)] != base[(59, 0)]  # base brakes from 56; the window of 55-59 holds the move
    moving = run_windows(1, 200, {0: MOVES[0]})[0]
    assert all(mine[(tick, k)] == moving[(tick, k)] for tick in range(60) for k in range(CONFIG.K))


def test_windows_start_at_the_first_tick_seen_and_after_a_gap():
    core = TrajectoryCore(CONFIG)
    windows = SetpointWindows(core, 5)
    first = windows.advance(30, 30 * DT, DT)  # a restart: the current tick too
    assert [(sp[0].seq, len(sp[0].preview)) for _, sp in first] == [(30, 4)]
    assert windows.advance(31, 31 * DT, DT) == []  # inside the window: nothing to send
    assert [sp[0].seq for _, sp in windows.advance(34, 34 * DT, DT)] == [35]
    assert [sp[0].seq for _, sp in windows.advance(50, 50 * DT, DT)] == [50]  # a gap: from the tick itself
    assert windows.served == 50 and windows.committed == 54
    ahead = SetpointWindows(TrajectoryCore(CONFIG), 3).advance(7, 8.5 * DT, DT)  # a sim whose t runs ahead
    rows = ahead[0][1][0]
    assert rows.t == 7 * DT and [r[0] for r in rows.preview] == [8 * DT, 9 * DT]


def test_a_realtime_generator_sleeps_until_the_tick_that_needs_the_next_window():
    """``idle_s``: the window of ticks 35-39 went out at tick 34, which arrived on schedule at
    2.0 s; the next one is due when tick 39 arrives, 5 dt later: sleep until half a tick before it,
    and not at all when the next tick needs a window (ticks 38, then 39 wake the loop as before)."""
    windows, schedule = SetpointWindows(TrajectoryCore(CONFIG), 5), TickSchedule(12)
    at = lambda k: 2.0 + (k - 34) * DT  # noqa: E731 (tick k's time on the sim's schedule)
    for k in (30, 34):
        windows.advance(k, k * DT, DT)
        schedule.note(k, DT, at(k))
    assert schedule.due(39, DT) == pytest.approx(at(39))
    assert windows.idle_s(schedule, DT, at(34)) == pytest.approx(4.5 * DT)
    assert windows.idle_s(schedule, DT, at(34) + 0.002) == pytest.approx(4.5 * DT - 0.002)  # its own work counts
    assert windows.idle_s(schedule, DT, at(34) + 10 * DT) == 0.0  # woke late: no sleep
    for k in (35, 36, 37):
        schedule.note(k, DT, at(38.5))  # queued while it slept: taken at the wake, later than due
        windows.advance(k, k * DT, DT)
    assert schedule.due(39, DT) == pytest.approx(at(39))  # a tick taken late does not move the schedule
    windows.advance(38, 38 * DT, DT)
    schedule.note(38, DT, at(38))
    assert windows.idle_s(schedule, DT, at(38)) == 0.0  # tick 39 needs the next window
    one = SetpointWindows(TrajectoryCore(CONFIG), 1)
    one.advance(0, 0.0, DT)
    assert one.idle_s(schedule, DT, 0.0) == 0.0  # one tick per message: every tick wakes it


def test_a_realtime_generator_does_not_sleep_while_the_sim_catches_up():
    """A sim that stalled publishes the ticks it owes as fast as the chain answers them: from the
    late tick 40 (three ticks behind its schedule) the generator wakes on every tick until one is
    on time again. A schedule that moves later (the warm-up's end starts the realtime clock anew)
    reads as behind until the old one has left the window: the generator then sleeps again."""
    windows, schedule = SetpointWindows(TrajectoryCore(CONFIG), 5), TickSchedule(12)
    for k in range(35):
        schedule.note(k, DT, 1.0 + k * DT)
        windows.advance(k, k * DT, DT)
    assert windows.idle_s(schedule, DT, 1.0 + 34 * DT) > 0.0  # on schedule, windows out to tick 39
    steady = []
    for k, arrival in ((40, 1.43), (41, 1.431), (42, 1.432), (43, 1.433), (44, 1.44)):
        windows.advance(k, k * DT, DT)
        schedule.note(k, DT, arrival)
        steady.append(schedule.steady(DT))
    assert steady == [False, False, False, True, True]  # 30, 21 and 12 ms late; 3 ms is on time
    assert windows.idle_s(schedule, DT, 1.44) > 0.0
    assert schedule.due(49, DT) == pytest.approx(1.49)
    later = [schedule.note(k, DT, 1.025 + k * DT) or schedule.steady(DT) for k in range(45, 60)]
    assert later == [False] * 11 + [True] * 4  # late until tick 44's on-time arrival leaves the 12
    assert schedule.due(64, DT) == pytest.approx(1.025 + 64 * DT)


def test_a_realtime_generator_does_not_sleep_while_the_sim_runs_ahead_of_the_wall_clock():
    """A sim that runs ahead of the wall clock sends ticks as fast as the chain answers them (2 ms
    apart; clarkeflow's warm-up did after a slow start before it was paced from the handshake's
    end, another framework's sim may): each comes earlier than the ticks before it say, so the
    generator wakes on every one; and when they come every dt again, it sleeps."""
    windows, schedule = SetpointWindows(TrajectoryCore(CONFIG), 5), TickSchedule(12)
    assert not schedule.steady(DT)  # nothing known yet
    for k in range(20):
        schedule.note(k, DT, 5.0 + k * 0.002)
        windows.advance(k, k * DT, DT)
        if k:
            assert not schedule.steady(DT) and windows.idle_s(schedule, DT, 5.0 + k * 0.002) == 0.0
    for k in range(20, 35):
        schedule.note(k, DT, 5.038 + (k - 19) * DT)
        windows.advance(k, k * DT, DT)
    assert schedule.steady(DT) and windows.idle_s(schedule, DT, 5.038 + 15 * DT) > 0.0
