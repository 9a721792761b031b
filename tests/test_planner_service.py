"""Tests for the planner's pure core (services.planner.PlannerCore): sampling and move sequencing."""

import math
from pathlib import Path

import numpy as np
import pytest

from common.wire import messages as msg
from common.wire.config import load_config, parse_config
from common.sampling import is_feasible
from services.planner import PlannerCore

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load_config(ROOT / "deploy" / "demo.toml")


def plan_for(goal_seq, t0, T, K=4):
    seg = msg.PlanSegment(start=(0.0, 0.0), goal=(0.0, 0.0), T_own=T)
    return msg.Plan(seq=goal_seq, t=t0, t0=t0, T=T, mode=msg.PlanMode.PAPER, goal_seq=goal_seq, segments=(seg,) * K)


def test_goals_are_seeded_and_feasible():
    a, b = PlannerCore(CONFIG, seed=1, moves=3), PlannerCore(CONFIG, seed=1, moves=3)
    c = PlannerCore(CONFIG, seed=2, moves=3)
    for move in (1, 2, 3):
        ga = a.goals(move)
        assert ga.shape == (4, 2)
        np.testing.assert_array_equal(ga, b.goals(move))
        assert not np.array_equal(ga, c.goals(move))
        assert is_feasible(ga, 0.01, 2 * math.pi / 3, math.pi).all()
        for k in range(4):
            assert a.check_goal(k, msg.Clarke(seq=move, t=0.0, rho=tuple(ga[k]))) is None
    assert not np.array_equal(a.goals(1), a.goals(2))


def test_goals_do_not_depend_on_history():
    """Goal set m is a function of (seed, m) only, so a restarted planner issues the same goals."""
    fresh = PlannerCore(CONFIG, seed=5, moves=0)
    used = PlannerCore(CONFIG, seed=5, moves=0)
    for m in range(1, 5):
        used.goals(m)
    np.testing.assert_array_equal(fresh.goals(4), used.goals(4))


def test_goals_scale_with_each_segments_d_ref():
    raw = {k: dict(v) for k, v in CONFIG.raw.items()}
    raw["segments"] = {"2": {"d": 0.02}}
    core = PlannerCore(parse_config(raw), seed=1, moves=0)
    radii = np.array([np.hypot(*core.goals(m)[2]) for m in range(1, 60)])
    others = np.array([np.hypot(*core.goals(m)[1]) for m in range(1, 60)])
    phi_max = 2 * math.pi / 3
    assert radii.max() <= 0.02 * phi_max * (1 + 1e-12) and radii.max() > 0.01 * phi_max
    assert others.max() <= 0.01 * phi_max * (1 + 1e-12)


def test_sequencing_one_move():
    core = PlannerCore(CONFIG, seed=1, moves=1)
    assert core.next_move() == 1 and core.start_time(1) == 0.0
    core.saw_goal(1)
    assert core.finished() and core.next_move() is None
    assert not core.done(100.0), "goal set 1 is not planned yet"
    core.saw_plan(plan_for(1, t0=0.0, T=4.0))
    settle = CONFIG.planner.settle_s
    assert not core.done(4.0 + settle - 0.01) and not core.done(None)
    assert core.done(4.0 + settle)


def test_next_goal_set_is_issued_ahead_with_its_start_time():
    """Move m+1 is issued as soon as plan m is known and asks to start settle_s after it ends."""
    core = PlannerCore(CONFIG, seed=1, moves=3)
    settle = CONFIG.planner.settle_s
    core.saw_goal(core.next_move())
    assert core.next_move() is None, "plan 1 unknown: its end is unknown"
    core.saw_plan(plan_for(1, t0=0.0, T=4.0))
    assert core.next_move() == 2 and core.start_time(2) == pytest.approx(4.0 + settle)
    core.saw_goal(2)
    assert core.next_move() is None
    core.saw_plan(plan_for(2, t0=5.0, T=3.0))
    assert core.next_move() == 3 and core.start_time(3) == pytest.approx(8.0 + settle)
    core.saw_goal(3)
    core.saw_plan(plan_for(3, t0=9.0, T=3.0))
    assert core.finished() and core.next_move() is None
    assert core.done(12.0 + settle) and not core.done(11.9)


def test_forever_never_finishes():
    core = PlannerCore(CONFIG, seed=1, moves=0)
    for m in range(1, 20):
        assert core.next_move() == m
        core.saw_goal(m)
        core.saw_plan(plan_for(m, t0=10.0 * m - 9.0, T=1.0))
    assert not core.finished() and not core.done(1e9)


def test_a_restarted_planner_learns_issued_moves_from_the_plan():
    """Only the plan survives a planner restart (the trajectory serves it): move 2 is not re-issued."""
    core = PlannerCore(CONFIG, seed=1, moves=3)
    core.saw_plan(plan_for(2, t0=5.0, T=3.0))
    assert core.issued == 2
    assert core.next_move() == 3 and core.start_time(3) == pytest.approx(8.0 + CONFIG.planner.settle_s)


def test_an_older_plan_does_not_replace_a_newer_one():
    core = PlannerCore(CONFIG, seed=1, moves=3)
    core.saw_plan(plan_for(2, t0=5.0, T=3.0))
    core.saw_plan(plan_for(1, t0=0.0, T=4.0))
    assert core.plan.goal_seq == 2


@pytest.mark.parametrize("k,rho,expected", [
    (0, (0.03, 0.0), "exceeds phi_max"),
    (4, (0.0, 0.0), "no segment 4"),
    (None, (0.0, 0.0), "no segment None"),
])
def test_goals_seen_on_the_bus_are_validated(k, rho, expected):
    core = PlannerCore(CONFIG, seed=1, moves=1)
    why = core.check_goal(k, msg.Clarke(seq=7, t=0.0, rho=rho))
    assert why and expected in why


def test_theta_max_restricts_the_sampled_planes():
    cfg = CONFIG.with_values(planner={"theta_max": math.pi / 6})
    core = PlannerCore(cfg, seed=3, moves=1)
    for m in range(1, 30):
        theta = np.arctan2(core.goals(m)[:, 1], core.goals(m)[:, 0])
        assert np.all(np.abs(theta) <= math.pi / 6 + 1e-12)


def test_retarget_every_starts_the_next_goal_set_mid_move():
    core = PlannerCore(CONFIG, seed=1, moves=3, retarget_every=1.5)
    assert core.next_move() == 1 and core.start_time(1) == 0.0
    core.saw_goal(1)
    core.saw_plan(plan_for(1, 0.0, 6.0))
    assert core.next_move() == 2 and core.start_time(2) == 1.5, "mid-move: 1.5 s after the move began"
    core.saw_goal(2)
    assert core.next_move() is None, "goal set 2 is not planned yet"
    core.saw_plan(plan_for(2, 1.5, 7.0))
    assert core.start_time(3) == 3.0
    core.saw_goal(3)
    core.saw_plan(plan_for(3, 3.0, 7.0))
    assert core.next_move() is None and not core.done(10.0 + CONFIG.planner.settle_s - 0.01)
    assert core.done(10.0 + CONFIG.planner.settle_s)
