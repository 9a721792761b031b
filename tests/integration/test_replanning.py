"""Issue 13: synchronised online replanning from the moving state, with the real processes (lockstep).

Three goal sets, the second and third starting mid-move (``clarkeflow planner --retarget-every``):
every switch continues the previous plan's state exactly (position, velocity, acceleration, jerk),
the setpoints never jump tick to tick, the decoded joint velocity and acceleration stay within the
limits on every tick, every segment ends at the last goal at the same tick, the robot gets there,
and the system checks of the demo hold (``check_run``); every process exits 0.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.trajectory import motion_state
from common.wire.messages import trajectory_of
from tests.integration.system import (CONFIG, DT, K, RUN_TIMEOUT_S, check_run, planner_done,
                                      start_planner_first, wait_until)

pytestmark = pytest.mark.integration
RETARGET_S = 1.5
"""Sim time between goal sets: well inside the demo's moves (several seconds each)."""
POSITION_STEP_TOL_M = 1e-7
"""|p(k+1) - p(k) - dt (v(k) + v(k+1))/2| on every tick: the trapezoid rule's own error is
dt^3 max|jerk| / 12 (< 1e-8 m here); a jump of the setpoint would be of the order of mm."""
VELOCITY_STEP_TOL = 1e-6
"""The same for the velocity from the acceleration (m/s); a jump would be of the order of v_max."""


def test_three_goal_sets_two_of_them_mid_move(services, recorder):
    start_planner_first(services, recorder, ("--moves", "3", "--retarget-every", str(RETARGET_S)))
    wait_until(lambda: planner_done(recorder), RUN_TIMEOUT_S, what="planner done")
    recorder.wait_quiet(0.3, timeout=5.0)
    assert not recorder.invalid, recorder.invalid[:5]
    plans = sorted({p.seq: p for p in recorder.get("plan")}.values(), key=lambda p: p.seq)
    assert [p.goal_seq for p in plans] == [1, 2, 3], [(p.seq, p.goal_seq) for p in plans]
    for prev, new in zip(plans, plans[1:]):
        assert new.replaces == prev.seq
        assert new.t0 == pytest.approx(prev.t0 + RETARGET_S, abs=DT / 2) and new.t0 < prev.t_end, "mid-move"
        for k in range(K):
            old = motion_state(trajectory_of(prev, prev.segments[k]), new.t0)
            s = new.segments[k]
            for name, mine, theirs in zip(("rho", "rho_dot", "rho_ddot", "rho_dddot"), old,
                                          (s.start, s.start_rho_dot, s.start_rho_ddot, s.start_rho_dddot)):
                np.testing.assert_allclose(theirs, mine, rtol=0, atol=1e-15, err_msg=f"plan {new.seq} seg {k} {name}")
            assert any(s.start_rho_dot), f"segment {k} was moving at the switch"
    for k in range(K):
        sp = sorted({m.seq: m for m in recorder.get("setpoint", k)}.values(), key=lambda m: m.seq)
        pos, vel, acc = (np.array([getattr(m, f) for m in sp]) for f in ("rho", "rho_dot", "rho_ddot"))
        consecutive = np.diff([m.seq for m in sp]) == 1
        pos_step = np.abs(pos[1:] - pos[:-1] - DT * (vel[1:] + vel[:-1]) / 2).max(axis=1)[consecutive]
        vel_step = np.abs(vel[1:] - vel[:-1] - DT * (acc[1:] + acc[:-1]) / 2).max(axis=1)[consecutive]
        assert pos_step.max() <= POSITION_STEP_TOL_M, (k, pos_step.max())
        assert vel_step.max() <= VELOCITY_STEP_TOL, (k, vel_step.max())
        for p in plans[1:]:  # the setpoint of the switch tick is the replanned plan's start
            tick = int(round(p.t0 / DT))
            m = next(m for m in sp if m.seq == tick)
            np.testing.assert_allclose(m.rho, p.segments[k].start, rtol=0, atol=1e-15)
            np.testing.assert_allclose(m.rho_dot, p.segments[k].start_rho_dot, rtol=0, atol=1e-15)
            np.testing.assert_allclose(m.rho_ddot, p.segments[k].start_rho_ddot, rtol=0, atol=1e-15)
    # joint limits on every tick, the last goal reached by every segment at one tick, tracking,
    # joint commands on the manifold: the demo's checks on the recorded run
    figures = check_run(recorder, moves=3)
    assert figures["t0"] == plans[-1].t0
    assert CONFIG.trajectory.on_new_goal == "replan"


def test_goto_replans_the_running_move_and_goto_stop_brings_it_to_rest(services, recorder, endpoint):
    import subprocess
    import sys

    from common.kinematics import clarke_from_bending
    from tests.integration.harness import DEMO_CONFIG, ROOT

    start_planner_first(services, recorder, ("--moves", "1"))
    wait_until(lambda: recorder.get("clock") and recorder.get("clock")[-1].t > 1.0, RUN_TIMEOUT_S, what="t > 1 s")
    goto = [sys.executable, "-m", "services.cli", "goto", "--config", str(DEMO_CONFIG), "--connect", endpoint,
            "--wait-s", "60"]
    done = subprocess.run(goto + ["--phi", "0.6", "--theta", "0.3", "--segment", "1"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    first = recorder.get("plan")[0]
    wait_until(lambda: any(p.goal_seq == 2 for p in recorder.get("plan")), 30, what="the goto plan")
    moved = next(p for p in recorder.get("plan") if p.goal_seq == 2)
    assert moved.replaces == first.seq and moved.t0 < first.t_end, "replanned mid-move"
    np.testing.assert_allclose(moved.segments[1].goal, clarke_from_bending(0.6, 0.3, CONFIG.layouts()[1].d_ref),
                               rtol=0, atol=1e-15)
    for k in (0, 2, 3):
        assert moved.segments[k].goal == first.segments[k].goal, "the other segments keep their goals"
    done = subprocess.run(goto + ["--stop"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    wait_until(lambda: any(p.goal_seq == 3 for p in recorder.get("plan")), 30, what="the stop plan")
    stopped = next(p for p in recorder.get("plan") if p.goal_seq == 3)
    assert stopped.replaces == moved.seq and stopped.t0 < moved.t_end
    assert stopped.T < moved.t_end - stopped.t0, "a stop is faster than finishing the move"
    wait_until(lambda: planner_done(recorder), RUN_TIMEOUT_S, what="planner done")
    recorder.wait_quiet(0.3, timeout=5.0)
    for k in range(K):
        layout = CONFIG.layouts()[k]
        sp = [m for m in recorder.get("setpoint", k)]
        vel = layout.decode(np.array([m.rho_dot for m in sp]))
        acc = layout.decode(np.array([m.rho_ddot for m in sp]))
        assert np.abs(vel).max() <= CONFIG.limits.v_max * (1 + 1e-9) and np.abs(acc).max() <= CONFIG.limits.a_max * (1 + 1e-9)
        last = max(sp, key=lambda m: m.seq)
        assert last.t >= stopped.t_end and not any(last.rho_dot) and not any(last.rho_ddot)
        np.testing.assert_allclose(last.rho, stopped.segments[k].goal, rtol=0, atol=1e-15)
