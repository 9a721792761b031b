"""Tests for common.trajectory.

Paper equations: the heptic primitive of section V-A, eq:trajectory, eq:rho_infty, eq:duration,
eq:trajectory_clarke, eq:rhoclarke_Linf, eq:kinematic_constraints_relation_vmax,
eq:kinematic_constraints_relation_amax, eq:sum_rho along trajectories; synchronisation of
section VII.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.clarke import JointLayout
from common.sampling import sample_clarke
from common.trajectory import (HEPTIC_PEAK_ACCELERATION, HEPTIC_PEAK_VELOCITY,
                               HEPTIC_TAU_PEAK_ACCELERATION, LIMIT_REL_TOL, PlanMode, PointToPoint,
                               duration, heptic, manifold_limits, max_joint_rates, plan,
                               segment_durations)

PROPERTY = settings(max_examples=60, deadline=None)
V_MAX = A_MAX = 0.01  # Table I
PHI_MAX = 2 * math.pi / 3
#: Points of the dense time grid on which joint limits are checked.
GRID_POINTS = 2001


# ---------------------------------------------------------------- heptic primitive


def test_heptic_boundary_conditions_and_clipping():
    s, ds, dds = heptic(np.array([-1.0, 0.0, 1.0, 2.0]))
    np.testing.assert_array_equal(s, [0.0, 0.0, 1.0, 1.0])
    np.testing.assert_array_equal(ds, 0.0)
    np.testing.assert_array_equal(np.abs(dds), 0.0)
    # C^3: the jerk s''' vanishes at both ends too (polynomial derivative)
    jerk = np.polyder(np.poly1d([-20, 70, -84, 35, 0, 0, 0, 0]), 3)
    assert jerk(0.0) == 0.0 and jerk(1.0) == 0.0
    s, ds, dds = heptic(0.3)
    assert np.ndim(s) == 0


def test_heptic_matches_the_papers_expanded_polynomials():
    """Section V-A: s, s' = -140t^6+420t^5-420t^4+140t^3, s'' = -840t^5+2100t^4-1680t^3+420t^2."""
    tau = np.linspace(0.0, 1.0, 1001)
    s, ds, dds = heptic(tau)
    np.testing.assert_allclose(s, np.polyval([-20, 70, -84, 35, 0, 0, 0, 0], tau), atol=1e-14)
    np.testing.assert_allclose(ds, np.polyval([-140, 420, -420, 140, 0, 0, 0], tau), atol=1e-12)
    np.testing.assert_allclose(dds, np.polyval([-840, 2100, -1680, 420, 0, 0], tau), atol=1e-11)
    assert np.all(np.diff(s) >= 0)  # monotone path parameter
    # derivatives are consistent with finite differences of s
    h = 1e-6
    mid = tau[1:-1]
    np.testing.assert_allclose((heptic(mid + h)[0] - heptic(mid - h)[0]) / (2 * h),
                               heptic(mid)[1], atol=1e-7)


def _golden_max(f, lo, hi, iterations=200):
    g = (math.sqrt(5) - 1) / 2
    a, b = lo, hi
    for _ in range(iterations):
        c, d = b - g * (b - a), a + g * (b - a)
        if f(c) > f(d):
            b = d
        else:
            a = c
    return (a + b) / 2


def test_heptic_peak_factors_numerically():
    """35/16 at tau = 1/2 and 84/(5 sqrt 5) at tau = 1/2 -+ sqrt(5)/10 (section V-C)."""
    tau = np.linspace(0.0, 1.0, 1_000_001)
    _, ds, dds = heptic(tau)
    assert ds.max() == pytest.approx(35 / 16, rel=1e-12)
    assert np.abs(dds).max() == pytest.approx(84 / (5 * math.sqrt(5)), rel=1e-10)
    t_v = _golden_max(lambda t: float(heptic(t)[1]), 0.0, 1.0)
    t_a = _golden_max(lambda t: float(heptic(t)[2]), 0.0, 0.5)
    t_d = _golden_max(lambda t: -float(heptic(t)[2]), 0.5, 1.0)
    assert t_v == pytest.approx(0.5, abs=1e-7)
    assert t_a == pytest.approx(0.5 - math.sqrt(5) / 10, abs=1e-7)
    assert t_d == pytest.approx(0.5 + math.sqrt(5) / 10, abs=1e-7)
    assert float(heptic(t_a)[2]) == pytest.approx(84 / (5 * math.sqrt(5)), rel=1e-12)
    assert HEPTIC_PEAK_VELOCITY == 35 / 16
    assert HEPTIC_PEAK_ACCELERATION == pytest.approx(84 / (5 * math.sqrt(5)), rel=1e-16)
    assert HEPTIC_TAU_PEAK_ACCELERATION == pytest.approx(t_a, abs=1e-7)


# ---------------------------------------------------------------- duration and limits


def test_eq_duration_branches():
    """eq:duration: T = max{35 D/(16 v), sqrt(84 D/(5 sqrt5 a)), T_user}."""
    delta = 0.02
    t_v = 35 * delta / (16 * 0.01)
    t_a = math.sqrt(84 * delta / (5 * math.sqrt(5) * 0.01))
    assert duration(delta, 0.01, 0.01) == pytest.approx(max(t_v, t_a), rel=1e-15)
    assert duration(delta, 0.01, 0.01) == pytest.approx(t_v, rel=1e-15)  # velocity-bound
    assert duration(delta, 1.0, 1e-4) == pytest.approx(
        math.sqrt(84 * delta / (5 * math.sqrt(5) * 1e-4)), rel=1e-15)  # acceleration-bound
    assert duration(delta, 0.01, 0.01, t_user=100.0) == 100.0
    assert duration(0.0, 0.01, 0.01) == 0.0
    out = duration(np.array([[0.0, 0.01], [0.02, 0.03]]), 0.01, 0.01)
    assert out.shape == (2, 2)
    np.testing.assert_allclose(out[1, 1], duration(0.03, 0.01, 0.01), rtol=1e-15)


@pytest.mark.parametrize("delta, v_max, a_max", [(0.02, 0.01, 0.01), (0.001, 0.01, 0.01),
                                                  (0.02, 1.0, 1e-4)])
def test_eq_duration_reaches_one_constraint_exactly(delta, v_max, a_max):
    """eq:duration with T_user = 0: the eq:trajectory motion reaches one limit and respects both."""
    T = duration(delta, v_max, a_max)
    traj = PointToPoint([0.0], [delta], T)
    _, vel, acc = traj.sample(np.linspace(0, T, 200_001))
    v_peak, a_peak = np.abs(vel).max(), np.abs(acc).max()
    assert v_peak <= v_max * (1 + LIMIT_REL_TOL) and a_peak <= a_max * (1 + LIMIT_REL_TOL)
    assert max(v_peak / v_max, a_peak / a_max) == pytest.approx(1.0, rel=1e-9)


@pytest.mark.parametrize("args, match", [
    ((-0.1, 0.01, 0.01), r"delta = -0.1 violates the bound delta >= 0.0"),
    ((0.1, 0.0, 0.01), r"v_max = 0.0 violates the bound v_max > 0.0"),
    ((0.1, 0.01, -1.0), r"a_max = -1.0 violates the bound a_max > 0.0"),
    ((0.1, 0.01, 0.01, -1.0), r"t_user = -1.0 violates the bound t_user >= 0.0"),
    ((np.nan, 0.01, 0.01), r"delta = nan is not finite"),
    ((0.1, np.inf, 0.01), r"v_max = inf is not finite"),
])
def test_duration_rejects_invalid_input(args, match):
    with pytest.raises(ValueError, match=match):
        duration(*args)


def test_eq_kinematic_constraints_relation_vmax_amax_formula():
    """eq:kinematic_constraints_relation_vmax/amax: sqrt(2/n) ||D||_inf/||D||_2 * limit."""
    start, goal = np.array([0.001, -0.002]), np.array([0.004, 0.002])
    step = goal - start
    ratio = np.abs(step).max() / np.linalg.norm(step)
    for n in (3, 5, 64):
        v_bar, a_bar = manifold_limits(start, goal, n, 0.01, 0.02)
        assert v_bar == pytest.approx(math.sqrt(2 / n) * ratio * 0.01, rel=1e-15)
        assert a_bar == pytest.approx(math.sqrt(2 / n) * ratio * 0.02, rel=1e-15)
        assert v_bar >= math.sqrt(2) / n * 0.01  # the paper's lower bound
        # a symmetric layout as n gives the same numbers
        layout_v, _ = manifold_limits(start, goal, JointLayout.symmetric(n, 0.01), 0.01, 0.02)
        assert layout_v == pytest.approx(v_bar, rel=1e-14)
    # zero step: the direction-independent bound v_max/sqrt(n)
    v0, a0 = manifold_limits(start, start, 8, 0.01, 0.02)
    assert v0 == pytest.approx(0.01 / math.sqrt(8), rel=1e-15)
    assert a0 == pytest.approx(0.02 / math.sqrt(8), rel=1e-15)
    # batch
    v_b, _ = manifold_limits(np.zeros((3, 4, 2)), np.ones((3, 4, 2)), 5, 0.01, 0.01)
    assert v_b.shape == (3, 4)
    with pytest.raises(ValueError, match=r"n = 2; bound: an int >= 3 or a JointLayout"):
        manifold_limits(start, goal, 2, 0.01, 0.01)


@given(n=st.integers(3, 64), seed=st.integers(0, 2**32 - 1))
@PROPERTY
def test_manifold_limits_are_a_lower_bound_of_the_exact_ratio(n, seed):
    """Derived (clarke_math.md section 8): v_bar <= v_max ||D rho_bar||_inf / ||D rho||_inf."""
    rng = np.random.default_rng(seed)
    layout = JointLayout.symmetric(n, 0.01, offset=rng.uniform(-math.pi, math.pi))
    start, goal = rng.uniform(-0.02, 0.02, (2, 2))
    v_bar, _ = manifold_limits(start, goal, n, V_MAX, A_MAX)
    exact = V_MAX * np.abs(goal - start).max() / np.abs(layout.decode(goal - start)).max()
    assert v_bar <= exact * (1 + 1e-12)


# ---------------------------------------------------------------- trajectories


def test_point_to_point_attributes_and_hold():
    traj = PointToPoint([0.0, 0.001], [0.01, -0.002], T=3.0, t0=1.5)
    assert traj.t0 == 1.5 and traj.T == 3.0 and traj.t_end == 4.5
    np.testing.assert_array_equal(traj.start, [0.0, 0.001])
    np.testing.assert_array_equal(traj.goal, [0.01, -0.002])
    assert not traj.start.flags.writeable
    for t, expected in ((0.0, traj.start), (1.5, traj.start), (4.5, traj.goal), (99.0, traj.goal)):
        pos, vel, acc = traj.sample(t)
        np.testing.assert_allclose(pos, expected, rtol=0, atol=1e-18)
        np.testing.assert_array_equal(np.abs(vel), 0.0)
        np.testing.assert_array_equal(np.abs(acc), 0.0)
    hold = PointToPoint([0.002, 0.003], [0.002, 0.003], T=0.0, t0=2.0)
    pos, vel, acc = hold.sample(np.array([0.0, 2.0, 5.0]))
    np.testing.assert_array_equal(pos, [[0.002, 0.003]] * 3)
    np.testing.assert_array_equal(vel, 0.0)
    np.testing.assert_array_equal(acc, 0.0)
    assert hold.t_end == 2.0


@pytest.mark.parametrize("t_shape", [(), (7,), (3, 4)])
def test_point_to_point_sample_shapes_and_derivatives(t_shape):
    rng = np.random.default_rng(401)
    start, goal = rng.uniform(-0.01, 0.01, (2, 5))
    traj = PointToPoint(start, goal, T=2.5, t0=0.5)
    t = rng.uniform(0.0, 3.5, t_shape)
    pos, vel, acc = traj.sample(t)
    assert pos.shape == vel.shape == acc.shape == t_shape + (5,)
    # eq:trajectory: start + (goal - start) s(t)
    s, ds, dds = heptic((t - 0.5) / 2.5)
    # (t - t0)/T is computed as (t - t0) * (1/T): agreement to a few ulp
    np.testing.assert_allclose(pos, start + (goal - start) * s[..., None], rtol=1e-13, atol=1e-17)
    np.testing.assert_allclose(vel, (goal - start) * ds[..., None] / 2.5, rtol=1e-13, atol=1e-17)
    np.testing.assert_allclose(acc, (goal - start) * dds[..., None] / 2.5**2, rtol=1e-13,
                               atol=1e-17)
    # finite differences in time
    h = 1e-6
    np.testing.assert_allclose((traj.sample(t + h)[0] - traj.sample(t - h)[0]) / (2 * h), vel,
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose((traj.sample(t + h)[1] - traj.sample(t - h)[1]) / (2 * h), acc,
                               rtol=0, atol=1e-8)


def test_scalar_fast_path_equals_array_path():
    traj = PointToPoint([0.001, 0.002], [0.01, -0.004], T=1.7, t0=0.2)
    for t in (-1.0, 0.2, 0.5, 1.0, 1.9, 3.0, np.float64(0.77), 1):
        fast = traj.sample(t)
        slow = traj.sample(np.array(t, dtype=float))
        for a, b in zip(fast, slow):
            np.testing.assert_allclose(a, b, rtol=1e-15, atol=1e-19)
    with pytest.raises(ValueError, match=r"t = nan is not finite"):
        traj.sample(float("nan"))
    with pytest.raises(ValueError, match=r"tau\[1\] = nan is not finite"):
        traj.sample(np.array([0.0, np.nan]))


@settings(max_examples=200, deadline=None)
@given(start=st.lists(st.floats(-0.05, 0.05), min_size=1, max_size=6),
       step=st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6),
       T=st.just(0.0) | st.floats(1e-3, 10.0), t0=st.floats(-5.0, 5.0), t=st.floats(-20.0, 20.0))
def test_sample_floats_is_the_scalar_sample_to_the_bit(start, step, T, t0, t):
    goal = start if T == 0.0 else [a + b for a, b in zip(start, step)]
    traj = PointToPoint(start, goal, T=T, t0=t0)
    floats = traj.sample_floats(t)
    for x, arr in zip(floats, traj.sample(t)):
        assert type(x) is tuple and all(type(v) is float for v in x)
        assert x == tuple(arr.tolist())  # equal floats, not within a tolerance
    with pytest.raises(ValueError, match=r"t = nan is not finite"):
        traj.sample_floats(float("nan"))


@pytest.mark.parametrize("args, match", [
    (([0.0, 0.0], [0.01, 0.0], -1.0), r"T = -1.0 violates the bound T >= 0.0"),
    (([0.0, 0.0], [0.01, 0.0], 0.0), r"T = 0.0 with start != goal"),
    (([0.0, 0.0], [0.01, 0.0, 0.0], 1.0), r"goal has shape \(3,\); expected \(2,\)"),
    (([[0.0, 0.0]], [[0.01, 0.0]], 1.0), r"start has shape \(1, 2\)"),
    (([0.0, np.nan], [0.01, 0.0], 1.0), r"start\[1\] = nan is not finite"),
    (([0.0, 0.0], [0.01, 0.0], np.inf), r"T = inf is not finite"),
])
def test_point_to_point_rejects_invalid_input(args, match):
    with pytest.raises(ValueError, match=match):
        PointToPoint(*args)


@given(n=st.integers(3, 64), seed=st.integers(0, 2**32 - 1))
@PROPERTY
def test_eq_trajectory_clarke_is_the_encoded_eq_trajectory(n, seed):
    """eq:trajectory_clarke = M_P applied to eq:trajectory; decoded path obeys eq:sum_rho."""
    rng = np.random.default_rng(seed)
    layout = JointLayout.symmetric(n, 0.01)
    start_bar, goal_bar = sample_clarke(2, 0.01, PHI_MAX, math.pi, rng=rng)
    T = float(rng.uniform(0.5, 5.0))
    clarke = PointToPoint(start_bar, goal_bar, T)
    joints = PointToPoint(layout.decode(start_bar), layout.decode(goal_bar), T)
    t = np.linspace(-0.5, T + 0.5, 101)
    for q, c in zip(joints.sample(t), clarke.sample(t)):
        np.testing.assert_allclose(layout.encode(q), c, rtol=0, atol=1e-15)
        np.testing.assert_allclose(layout.decode(c), q, rtol=0, atol=1e-15)
    assert np.abs(layout.decode(clarke.sample(t)[0]).sum(axis=-1)).max() < 1e-15 * n


# ---------------------------------------------------------------- planning


@st.composite
def plan_cases(draw):
    k_seg = draw(st.integers(1, 4))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    layouts = []
    for _ in range(k_seg):
        n = int(rng.integers(3, 65))
        if rng.random() < 0.5:
            layouts.append(JointLayout.symmetric(n, rng.uniform(0.003, 0.03),
                                                 offset=rng.uniform(-3, 3)))
        else:
            while True:
                try:
                    layout = JointLayout(rng.uniform(-np.pi, np.pi, n), rng.uniform(0.003, 0.03, n))
                except ValueError:
                    continue
                if layout.condition_number < 1e3:
                    break
            layouts.append(layout)
    starts = np.array([sample_clarke(1, lay.d_ref, PHI_MAX, np.pi, rng=rng)[0] for lay in layouts])
    goals = np.array([sample_clarke(1, lay.d_ref, PHI_MAX, np.pi, rng=rng)[0] for lay in layouts])
    if draw(st.booleans()):  # sometimes a segment holds still
        goals[0] = starts[0]
    v_max = draw(st.floats(1e-3, 0.1))
    a_max = draw(st.floats(1e-3, 0.1))
    t_user = draw(st.sampled_from([0.0, 0.0, 1.0, 20.0]))
    return starts, goals, layouts, v_max, a_max, t_user


def _joint_peaks_on_grid(traj, layout):
    t = np.linspace(traj.t0, traj.t_end, GRID_POINTS)
    _, vel, acc = traj.sample(t)
    return np.abs(layout.decode(vel)).max(), np.abs(layout.decode(acc)).max()


@given(case=plan_cases())
@PROPERTY
def test_planned_trajectories_respect_joint_limits_in_both_modes(case):
    """Both modes: one synchronised duration; decoded joint velocity and acceleration within
    v_max / a_max on a dense time grid; exact never longer than paper; exact reaches a limit."""
    starts, goals, layouts, v_max, a_max, t_user = case
    results = {}
    for mode in PlanMode:
        t_sync, trajs = plan(starts, goals, layouts, v_max, a_max, t_user=t_user, mode=mode)
        own = segment_durations(starts, goals, layouts, v_max, a_max, t_user, mode)
        assert t_sync == pytest.approx(own.max(), rel=1e-15) and t_sync >= t_user
        assert len(trajs) == len(layouts)
        for k, (traj, layout) in enumerate(zip(trajs, layouts)):
            assert traj.T == t_sync and traj.t0 == 0.0
            np.testing.assert_array_equal(traj.start, starts[k])
            np.testing.assert_array_equal(traj.goal, goals[k])
            v_grid, a_grid = _joint_peaks_on_grid(traj, layout)
            v_peak, a_peak = max_joint_rates(traj, layout)
            assert v_grid <= v_max * (1 + LIMIT_REL_TOL), (mode, k)
            assert a_grid <= a_max * (1 + LIMIT_REL_TOL), (mode, k)
            assert v_peak.max() <= v_max * (1 + LIMIT_REL_TOL)
            assert a_peak.max() <= a_max * (1 + LIMIT_REL_TOL)
            # the analytic peaks are the grid peaks (grid contains tau = 1/2)
            assert v_grid == pytest.approx(v_peak.max(), rel=1e-9, abs=1e-18)
            assert a_grid <= a_peak.max() * (1 + 1e-9) + 1e-18
        results[mode] = (t_sync, own)
    assert results[PlanMode.EXACT][0] <= results[PlanMode.PAPER][0] * (1 + 1e-12)
    assert np.all(results[PlanMode.EXACT][1] <= results[PlanMode.PAPER][1] * (1 + 1e-12))
    # exact mode is tight: the segment defining T_sync reaches a joint limit (unless t_user wins)
    t_exact, own_exact = results[PlanMode.EXACT]
    if t_exact > t_user * (1 + 1e-9):
        k = int(np.argmax(own_exact))
        traj = plan(starts, goals, layouts, v_max, a_max, t_user=t_user, mode=PlanMode.EXACT)[1][k]
        v_peak, a_peak = max_joint_rates(traj, layouts[k])
        assert max(v_peak.max() / v_max, a_peak.max() / a_max) == pytest.approx(1.0, rel=1e-9)


def test_eq_rhoclarke_Linf_and_eq_rho_infty_in_plan_durations():
    """eq:duration on the manifold with eq:rhoclarke_Linf and the manifold limits."""
    rng = np.random.default_rng(402)
    layouts = [JointLayout.symmetric(5, 0.01) for _ in range(4)]
    starts = sample_clarke(4, 0.01, PHI_MAX, np.pi, rng=rng)
    goals = sample_clarke(4, 0.01, PHI_MAX, np.pi, rng=rng)
    own = segment_durations(starts, goals, layouts, V_MAX, A_MAX)
    for k in range(4):
        delta_bar = np.abs(goals[k] - starts[k]).max()  # eq:rhoclarke_Linf
        v_bar, a_bar = manifold_limits(starts[k], goals[k], 5, V_MAX, A_MAX)
        assert own[k] == pytest.approx(float(duration(delta_bar, v_bar, a_bar)), rel=1e-14)
    t_sync, trajs = plan(starts, goals, layouts, V_MAX, A_MAX)
    assert t_sync == pytest.approx(own.max(), rel=1e-15)
    # exact mode: eq:duration in joint space with eq:rho_infty of the decoded step
    own_exact = segment_durations(starts, goals, layouts, V_MAX, A_MAX, mode=PlanMode.EXACT)
    for k in range(4):
        delta = np.abs(layouts[k].decode(goals[k]) - layouts[k].decode(starts[k])).max()
        assert own_exact[k] == pytest.approx(float(duration(delta, V_MAX, A_MAX)), rel=1e-14)


def test_plan_all_holds_and_t0():
    layouts = [JointLayout.symmetric(5, 0.01)] * 2
    starts = np.array([[0.001, 0.0], [0.0, -0.002]])
    t_sync, trajs = plan(starts, starts, layouts, V_MAX, A_MAX)
    assert t_sync == 0.0 and all(tr.T == 0.0 for tr in trajs)
    np.testing.assert_array_equal(trajs[1].sample(5.0)[0], starts[1])
    t_sync, trajs = plan(starts, -starts, layouts, V_MAX, A_MAX, t0=10.0, mode=PlanMode.EXACT)
    assert all(tr.t0 == 10.0 and tr.t_end == 10.0 + t_sync for tr in trajs)


def test_max_joint_rates_joint_space_and_hold():
    traj = PointToPoint([0.0, 0.0, 0.0], [0.01, -0.02, 0.0], T=2.0)
    v, a = max_joint_rates(traj)
    np.testing.assert_allclose(v, np.array([0.01, 0.02, 0.0]) * 35 / 16 / 2.0, rtol=1e-15)
    np.testing.assert_allclose(a, np.array([0.01, 0.02, 0.0]) * 84 / (5 * math.sqrt(5)) / 4.0,
                               rtol=1e-15)
    v, a = max_joint_rates(PointToPoint([0.0, 0.0], [0.0, 0.0], 0.0), JointLayout.symmetric(4, 1))
    np.testing.assert_array_equal(v, 0.0)
    np.testing.assert_array_equal(a, 0.0)
    with pytest.raises(ValueError, match=r"expected a PointToPoint"):
        max_joint_rates("traj")


def test_mode_is_the_enum_or_its_string():
    starts, goals = np.zeros((2, 2)), np.array([[0.01, 0.0], [0.0, -0.004]])
    layouts = [JointLayout.symmetric(5, 0.01), JointLayout([0.0, 2.0, 4.0], [0.01, 0.012, 0.009])]
    for mode in PlanMode:
        np.testing.assert_array_equal(segment_durations(starts, goals, layouts, V_MAX, A_MAX, mode=mode),
                                      segment_durations(starts, goals, layouts, V_MAX, A_MAX, mode=mode.value))


@pytest.mark.parametrize("kwargs, match", [
    ({"mode": "fast"}, r"mode = 'fast'; expected one of \('paper', 'exact'\)"),
    ({"v_max": -0.01}, r"v_max = -0.01 violates the bound v_max > 0.0"),
    ({"a_max": 0.0}, r"a_max = 0.0 violates the bound a_max > 0.0"),
    ({"t_user": -1.0}, r"t_user = -1.0 violates the bound t_user >= 0.0"),
    ({"layouts": [JointLayout.symmetric(5, 0.01)]}, r"layouts has 1 entries; expected K = 2"),
    ({"layouts": [JointLayout.symmetric(5, 0.01), 5]}, r"layouts\[1\] is a int"),
    ({"goals": np.zeros((3, 2))}, r"goals has shape \(3, 2\); expected \(2, 2\)"),
    ({"starts": np.zeros(2), "goals": np.zeros(2)}, r"starts has shape \(2,\)"),
    ({"goals": [[0.0, np.inf], [0.0, 0.0]]}, r"goals\[0, 1\] = inf is not finite"),
])
def test_plan_rejects_invalid_input(kwargs, match):
    args = {"starts": np.zeros((2, 2)), "goals": np.ones((2, 2)) * 1e-3,
            "layouts": [JointLayout.symmetric(5, 0.01)] * 2, "v_max": V_MAX, "a_max": A_MAX}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        plan(**args)


def test_table_one_four_segments_exact_is_faster():
    """Table I, four segments: exact mode is strictly shorter for n = 5. Velocity-bound ratio
    sqrt(n/2) ||D||_2 / ||M_P^-1 D||_inf lies in [sqrt(5/2), sqrt(5/2)/cos(pi/10)] for n = 5."""
    rng = np.random.default_rng(403)
    layouts = [JointLayout.symmetric(5, 0.01)] * 4
    starts = sample_clarke(4, 0.01, PHI_MAX, np.pi, rng=rng)
    goals = sample_clarke(4, 0.01, PHI_MAX, np.pi, rng=rng)
    assert np.abs(goals - starts).max() > 1e-3  # this seed gives real moves
    t_paper, _ = plan(starts, goals, layouts, V_MAX, A_MAX)
    t_exact, _ = plan(starts, goals, layouts, V_MAX, A_MAX, mode=PlanMode.EXACT)
    assert t_exact < t_paper
    assert t_paper / t_exact <= math.sqrt(5 / 2) / math.cos(math.pi / 10) * (1 + 1e-12)


# ---------------------------------------------------------------- replanning from a moving state

from common.trajectory import Motion, motion_state, replan, stop  # noqa: E402

#: Finer than the planner's own verification grid (VERIFY_POINTS per phase): the limits also hold
#: between its points.
REPLAN_GRID = 8001


def _layouts(rng, K, n, arbitrary):
    out = []
    for _ in range(K):
        if not arbitrary:
            out.append(JointLayout.symmetric(n, 0.01))
            continue
        while True:
            try:
                layout = JointLayout(rng.uniform(-np.pi, np.pi, n), rng.uniform(0.005, 0.015, n))
            except ValueError:
                continue
            if layout.condition_number < 1e2:
                out.append(layout)
                break
    return out


def _goals(rng, layouts):
    return np.array([sample_clarke(1, lay.d_ref, PHI_MAX, np.pi, rng=rng)[0] for lay in layouts])


def _state(trajs, t):
    rows = [motion_state(tr, t) for tr in trajs]
    return tuple(np.array([r[i] for r in rows]) for i in range(4))


@st.composite
def moving_states(draw):
    """A state the system reaches: a move from rest, then 0-2 replans, each cut at a random time."""
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    K = draw(st.integers(1, 4))
    n = draw(st.integers(3, 16))
    layouts = _layouts(rng, K, n, draw(st.booleans()))
    mode = draw(st.sampled_from(["paper", "exact"]))
    v_max = draw(st.sampled_from([0.01, 0.005, 0.02]))
    a_max = draw(st.sampled_from([0.01, 0.02, 0.004]))
    start = _goals(rng, layouts)
    T, trajs = plan(start, _goals(rng, layouts), layouts, v_max, a_max, mode=mode)
    t = 0.0
    for _ in range(draw(st.integers(0, 2))):
        t += draw(st.floats(0.0, 1.0)) * T
        pos, vel, acc, jerk = _state(trajs, t)
        r = replan(pos, _goals(rng, layouts), layouts, v_max, a_max, vel, acc, jerk, mode=mode, t0=t)
        T, trajs = r.T, r.motions
    t += draw(st.floats(0.0, 1.0)) * T
    goals = _goals(rng, layouts)
    if draw(st.booleans()):
        goals[0] = _state(trajs, t)[0][0]  # a segment asked to stay where it is, while moving
    return dict(trajs=trajs, t=t, layouts=layouts, mode=mode, v_max=v_max, a_max=a_max, goals=goals, seed=seed)


def _replan_peaks(motion, layout, mode):
    """Peak joint velocity and acceleration over the motion on REPLAN_GRID points, as the mode
    measures them: decoded (``"exact"``) or the paper's bound ``||M_P^-1||_2 ||x||_2`` (``"paper"``,
    never below the decoded value)."""
    _, vel, acc = motion.sample(np.linspace(motion.t0, motion.t_end, REPLAN_GRID))
    if mode == "paper":
        return (layout.decoder_norm * np.hypot(vel[:, 0], vel[:, 1]).max(),
                layout.decoder_norm * np.hypot(acc[:, 0], acc[:, 1]).max())
    return np.abs(layout.decode(vel)).max(), np.abs(layout.decode(acc)).max()


@given(case=moving_states())
@settings(max_examples=80, deadline=None)
def test_replan_from_a_moving_state_is_continuous_synchronised_within_limits_and_arrives(case):
    trajs, t, layouts = case["trajs"], case["t"], case["layouts"]
    v_max, a_max, mode = case["v_max"], case["a_max"], case["mode"]
    before = _state(trajs, t)
    r = replan(before[0], case["goals"], layouts, v_max, a_max, *before[1:], mode=mode, t0=t)
    assert r.within_limits, case["seed"]
    after = _state(r.motions, t)
    for name, b, a in zip(("position", "velocity", "acceleration", "jerk"), before, after):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15 * max(1.0, np.abs(b).max()), err_msg=name)
    for k, (m, layout) in enumerate(zip(r.motions, layouts)):
        assert m.t0 == t and m.t_end == t + r.T, "synchronised: every segment ends at t0 + T"
        v_peak, a_peak = _replan_peaks(m, layout, mode)
        assert v_peak <= v_max * (1 + LIMIT_REL_TOL), (case["seed"], k, v_peak / v_max)
        assert a_peak <= a_max * (1 + LIMIT_REL_TOL), (case["seed"], k, a_peak / a_max)
        pos, vel, acc, jerk = m.state(t + r.T)
        np.testing.assert_allclose(pos, case["goals"][k], rtol=0, atol=1e-15)
        assert not vel.any() and not acc.any() and not jerk.any()
        end = m.state(t + r.T * (1 - 1e-9))  # the polynomial itself arrives at rest
        np.testing.assert_allclose(end[0], case["goals"][k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(end[1], 0.0, atol=1e-10)
        assert r.T_own[k] <= r.T * (1 + 1e-12)
    if mode == "paper":  # the exact mapping is never slower from the same state
        exact = replan(before[0], case["goals"], layouts, v_max, a_max, *before[1:], mode="exact", t0=t)
        assert exact.T <= r.T * (1 + 2e-2)  # up to the search's resolution between the two families


def test_replan_from_rest_is_the_papers_plan():
    rng = np.random.default_rng(1301)
    layouts = _layouts(rng, 4, 5, False)
    starts, goals = _goals(rng, layouts), _goals(rng, layouts)
    for mode in ("paper", "exact"):
        T, trajs = plan(starts, goals, layouts, 0.01, 0.01, mode=mode, t0=2.0)
        r = replan(starts, goals, layouts, 0.01, 0.01, mode=mode, t0=2.0)
        assert r.T == T and not r.T_brake.any()
        np.testing.assert_array_equal(r.T_own, segment_durations(starts, goals, layouts, 0.01, 0.01, 0.0, mode))
        t = np.linspace(2.0, 2.0 + T, 101)
        for m, tr in zip(r.motions, trajs):
            for x, y in zip(m.sample(t), tr.sample(t)):
                np.testing.assert_allclose(x, y, rtol=0, atol=1e-12 * np.abs(y).max())


def test_one_heptic_from_a_fast_state_overshoots_and_the_brake_profile_does_not():
    """At full acceleration toward +re, a goal behind: no single heptic meets the limits for any T
    (short: the step; long: the initial acceleration, ``a0 T B2'``, builds up speed)."""
    layout = [JointLayout.symmetric(5, 0.01)]
    T, (traj,) = plan([[0.0, 0.0]], [[0.02, 0.0]], layout, 0.01, 0.01, mode="exact")
    t = T * HEPTIC_TAU_PEAK_ACCELERATION  # the joint at psi = 0 accelerates at a_max
    state = _state([traj], t)
    goal = [[-0.02, 0.0]]
    for T_try in np.geomspace(0.05, 100.0, 400):
        m = Motion(state[0][0], goal[0], T_try, t, state[1][0], state[2][0], state[3][0])
        v_peak, a_peak = _replan_peaks(m, layout[0], "exact")
        assert max(v_peak, a_peak) > 0.01 * 1.2, T_try
    r = replan(state[0], goal, layout, 0.01, 0.01, *state[1:], mode="exact", t0=t)
    assert r.within_limits and r.T_brake[0] > 0
    v_peak, a_peak = _replan_peaks(r.motions[0], layout[0], "exact")
    assert v_peak <= 0.01 * (1 + LIMIT_REL_TOL) and a_peak <= 0.01 * (1 + LIMIT_REL_TOL)


def test_worst_case_over_reachable_states_by_search():
    """Random search over states the system reaches (moves from rest cut anywhere, three replans
    deep, n = 3..16, both modes): the largest peak / limit ratio of any replanned move is <= 1.

    The search also drives states toward the hardest ones: the velocity peak of a velocity-bound
    move (joint at v_max, acceleration turning), where a one-part brake overshoots.
    """
    rng = np.random.default_rng(1302)
    worst = (0.0, None)
    for trial in range(60):
        K, n = int(rng.integers(1, 5)), int(rng.integers(3, 17))
        layouts = _layouts(rng, K, n, bool(trial % 2))
        mode = ("paper", "exact")[trial % 2]
        T, trajs = plan(_goals(rng, layouts), _goals(rng, layouts), layouts, 0.01, 0.01, mode=mode)
        t = 0.0
        for hop in range(3):
            frac = 0.5 + rng.uniform(-0.02, 0.02) if hop == 0 else rng.uniform(0.0, 1.0)
            t += frac * T
            state = _state(trajs, t)
            r = replan(state[0], _goals(rng, layouts), layouts, 0.01, 0.01, *state[1:], mode=mode, t0=t)
            assert r.within_limits, (trial, hop)
            for m, layout in zip(r.motions, layouts):
                ratio = max(_replan_peaks(m, layout, mode)) / 0.01
                if ratio > worst[0]:
                    worst = (ratio, (trial, hop, mode, m))
            T, trajs = r.T, r.motions
    assert worst[0] <= 1 + LIMIT_REL_TOL, worst
    assert worst[0] > 0.999, "the search reaches the limits (it is not too timid)"


@pytest.mark.parametrize("mode", ["paper", "exact"])
def test_stop_brings_every_segment_to_rest_within_the_limits(mode):
    rng = np.random.default_rng(1303)
    layouts = _layouts(rng, 4, 7, True)
    T, trajs = plan(_goals(rng, layouts), _goals(rng, layouts), layouts, 0.01, 0.01, mode=mode)
    t = 0.37 * T
    state = _state(trajs, t)
    r = stop(state[0], layouts, 0.01, 0.01, *state[1:], mode=mode, t0=t)
    assert r.within_limits and r.T == r.T_brake.max()
    for k, (m, layout) in enumerate(zip(r.motions, layouts)):
        v_peak, a_peak = _replan_peaks(m, layout, mode)
        assert v_peak <= 0.01 * (1 + LIMIT_REL_TOL) and a_peak <= 0.01 * (1 + LIMIT_REL_TOL)
        pos, vel, acc, _ = m.state(t + r.T_brake[k])
        assert not vel.any() and not acc.any()
        np.testing.assert_array_equal(pos, m.goal)
        for x, y in zip(m.state(t), (s[k] for s in state)):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-15)
    # as fast as the limits allow, within the search's resolution: a 2 % shorter brake overshoots
    seg = int(np.argmax(r.T_brake))
    shorter = Motion(state[0][seg], state[0][seg], r.T_brake[seg] * 0.98, t, state[1][seg], state[2][seg],
                     state[3][seg], T_brake=r.T_brake[seg] * 0.98, T_ramp=r.T_ramp[seg] * 0.98)
    assert max(_replan_peaks(shorter, layouts[seg], mode)) > 0.01 * (1 + 1e-6)


def test_motion_rejects_invalid_input():
    with pytest.raises(ValueError, match="T_brake"):
        Motion([0.0, 0.0], [0.01, 0.0], 1.0, T_brake=2.0)
    with pytest.raises(ValueError, match="T_ramp"):
        Motion([0.0, 0.0], [0.01, 0.0], 1.0, rho_dot=[0.001, 0.0], T_brake=0.5, T_ramp=0.5)
    with pytest.raises(ValueError, match="T = 0.0"):
        Motion([0.0, 0.0], [0.0, 0.0], 0.0, rho_dot=[0.001, 0.0])
    with pytest.raises(ValueError, match="rho_dot"):
        Motion([0.0, 0.0], [0.01, 0.0], 1.0, rho_dot=[0.001])
    with pytest.raises(ValueError, match="finite"):
        Motion([0.0, 0.0], [0.01, 0.0], 1.0, rho_ddot=[np.nan, 0.0])


def test_motion_scalar_and_array_sampling_agree_and_derivatives_are_consistent():
    m = Motion([0.001, -0.002], [0.01, 0.004], 3.0, t0=1.0, rho_dot=[0.004, -0.003], rho_ddot=[-0.002, 0.001],
               rho_dddot=[0.01, 0.0], T_brake=1.2, T_ramp=0.1)
    t = np.linspace(1.0, 4.5, 14001)  # (before t0 it holds start, at rest)
    arrays = m.state(t)
    for i in (0, 400, 1600, 1700, 4000, 8000, 12000, 14000):
        for x, y in zip(m.state(float(t[i])), arrays):
            np.testing.assert_array_equal(x, y[i])
        assert m.sample_floats(float(t[i])) == tuple(tuple(a[i].tolist()) for a in arrays[:3])
    h = t[1] - t[0]
    for lower, upper in zip(arrays, arrays[1:]):  # d/dt by central differences
        np.testing.assert_allclose((lower[2:] - lower[:-2]) / (2 * h), upper[1:-1], rtol=0,
                                   atol=2e-3 * np.abs(upper).max() + 1e-12)
