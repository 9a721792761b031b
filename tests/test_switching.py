"""SetpointLimiter: joint-exact limits for any target, exact lock-on, time-optimal-ish hand-over."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.clarke import JointLayout
from common.switching import GUARD_REL_TOL, SetpointLimiter

V_MAX, A_MAX, DT = 0.01, 0.01, 0.01
TOL = 1.0 + GUARD_REL_TOL


def layouts():
    sym = st.builds(JointLayout.symmetric, st.integers(3, 8), st.floats(0.003, 0.03),
                    st.floats(-math.pi, math.pi))

    @st.composite
    def arbitrary(draw):
        n = draw(st.integers(3, 7))
        base = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
        psi = base + np.array(draw(st.lists(st.floats(-0.4, 0.4), min_size=n, max_size=n)))
        d = np.array(draw(st.lists(st.floats(0.004, 0.02), min_size=n, max_size=n)))
        return JointLayout(psi, d)

    return st.one_of(sym, arbitrary())


def check_step(layout, prev_pos, prev_vel, pos, vel, what=""):
    """The output may follow the previous one within v_max, a_max (joint infinity norms)."""
    dec = layout.decoder
    prev_pos, prev_vel, pos, vel = (np.asarray(x) for x in (prev_pos, prev_vel, pos, vel))
    assert np.abs(dec @ vel).max() <= V_MAX * TOL + 1e-15, what
    assert np.abs(dec @ (pos - prev_pos)).max() <= V_MAX * DT * TOL + 1e-15, what
    assert np.abs(dec @ (vel - prev_vel)).max() <= A_MAX * DT * TOL + 1e-15, what


def joint_max(layout, x) -> float:
    """The largest decoded joint magnitude of a Clarke vector (the limiter's joint norm, computed apart)."""
    return float(np.abs(layout.decode(x)).max())


def bang_bang_time(layout, gap):
    """Rest-to-rest minimum time over a Clarke gap with the direction's limits (continuous)."""
    g = float(np.hypot(*gap))
    if g == 0:
        return 0.0
    jn = joint_max(layout, gap / g)
    V, A = V_MAX / jn, A_MAX / jn
    return 2 * math.sqrt(g / A) if g < V * V / A else g / V + V / A


vec = st.tuples(st.floats(-0.02, 0.02), st.floats(-0.02, 0.02)).map(np.array)


@settings(max_examples=150, deadline=None)
@given(layout=layouts(), start=vec, v0=vec, targets=st.lists(st.tuples(vec, vec, vec, st.integers(1, 60)),
                                                              min_size=1, max_size=6))
def test_limits_hold_for_any_target_sequence(layout, start, v0, targets):
    """Random jumps, infeasible velocities and accelerations: every output step stays within limits."""
    lim = SetpointLimiter(layout.decoder, V_MAX, A_MAX, DT, start)
    v0 = v0 * (V_MAX / max(joint_max(layout, v0), 1e-300)) * 0.9 if np.any(v0) else v0
    lim.vel = v0
    lim.start()
    pos, vel = np.array(lim.pos), np.array(lim.vel)
    for p, v, a, ticks in targets:
        for i in range(ticks):
            new_pos, new_vel, acc = lim.step(p + v * i * DT, v, a)
            check_step(layout, pos, vel, new_pos, new_vel, (p, v, a, i))
            pos, vel = new_pos, new_vel


@settings(max_examples=100, deadline=None)
@given(layout=layouts(), start=vec, goal=vec)
def test_static_target_from_rest_locks_exactly_without_overshoot(layout, start, goal):
    lim = SetpointLimiter(layout.decoder, V_MAX, A_MAX, DT, start)
    lim.start()
    T = bang_bang_time(layout, goal - start)
    dist = float(np.hypot(*(goal - start)))
    for k in range(int((T * 1.1 + 0.1) / DT) + 10):
        pos, vel, _ = lim.step(goal, (0.0, 0.0))
        d = float(np.hypot(*(goal - pos)))
        assert d <= dist + 1e-15  # never moves away: no overshoot
        dist = d
        if lim.locked:
            break
    assert lim.locked, (T, k)
    assert pos == tuple(goal.tolist()) and vel == (0.0, 0.0)
    assert k * DT <= T * 1.1 + 0.05  # within 10 % (+ discrete braking margin) of the continuous optimum


@settings(max_examples=60, deadline=None)
@given(layout=layouts(), start=vec, p0=vec, direction=st.floats(-math.pi, math.pi), frac=st.floats(0.0, 0.8))
def test_constant_velocity_feasible_target_is_caught_and_tracked_exactly(layout, start, p0, direction, frac):
    u = np.array([math.cos(direction), math.sin(direction)])
    v = u * frac * V_MAX / joint_max(layout, u)
    lim = SetpointLimiter(layout.decoder, V_MAX, A_MAX, DT, start)
    lim.start()
    locked_at = None
    for k in range(3000):
        pos, vel, _ = lim.step(p0 + v * k * DT, v)
        if lim.locked and locked_at is None:
            locked_at = k
        if locked_at is not None:
            assert lim.locked
            np.testing.assert_array_equal(pos, p0 + v * k * DT)
            np.testing.assert_array_equal(vel, v)
        if locked_at is not None and k > locked_at + 50:
            break
    assert locked_at is not None


def test_circle_target_with_its_acceleration_locks_and_passes_through():
    layout = JointLayout.symmetric(5, 0.01)
    r, w = 0.005, 2 * math.pi / 8
    lim = SetpointLimiter(layout.decoder, V_MAX, A_MAX, DT, (-0.004, 0.001))
    lim.vel = np.array([0.0, -0.006])
    lim.start()
    prev = (np.array(lim.pos), np.array(lim.vel))
    for k in range(600):
        t = k * DT
        p = r * np.array([math.cos(w * t), math.sin(w * t)])
        v = r * w * np.array([-math.sin(w * t), math.cos(w * t)])
        a = -w * w * p
        pos, vel, _ = lim.step(p, v, a)
        check_step(layout, *prev, pos, vel)
        prev = (pos, vel)
    assert lim.locked and np.array_equal(pos, p)


def test_infeasible_target_is_followed_at_the_limits_and_flagged():
    layout = JointLayout.symmetric(5, 0.01)
    lim = SetpointLimiter(layout.decoder, V_MAX, A_MAX, DT)
    v = np.array([0.03, 0.0])  # three times v_max along joint 1
    for k in range(400):
        pos, vel, _ = lim.step(v * k * DT, v)
    assert not lim.locked and lim.limited
    assert np.abs(layout.decoder @ vel).max() == pytest.approx(V_MAX, rel=1e-12)


def test_locked_pass_through_returns_the_source_unchanged():
    layout = JointLayout.symmetric(4, 0.01)
    lim = SetpointLimiter(layout.decoder, V_MAX, A_MAX, DT, (0.001, 0.0))
    pos, vel, acc = lim.step((0.001 + 5e-7, 0.0), (5e-5, 0.0), (0.005, 0.0))  # within a_max dt of rest
    assert lim.locked
    assert pos == (0.001 + 5e-7, 0.0) and vel == (5e-5, 0.0) and acc == (0.005, 0.0)


def test_a_jump_of_the_source_unlocks_and_is_rate_limited():
    layout = JointLayout.symmetric(4, 0.01)
    lim = SetpointLimiter(layout.decoder, V_MAX, A_MAX, DT)
    pos, vel, _ = lim.step((0.005, 0.0), (0.0, 0.0))
    assert not lim.locked
    assert np.abs(layout.decoder @ vel).max() <= A_MAX * DT * TOL


def test_stopping_point_brakes_forward_to_rest():
    layout = JointLayout.symmetric(5, 0.01)
    lim = SetpointLimiter(layout.decoder, V_MAX, A_MAX, DT, (0.0, 0.0))
    lim.vel = np.array([0.004, 0.003])
    v0 = lim.vel.copy()
    stop = lim.stopping_point()
    lim.start()
    for _ in range(300):
        pos, vel, _ = lim.step(stop, (0.0, 0.0))
        assert float(vel @ v0) >= -1e-15  # never backwards
        if lim.locked:
            break
    assert lim.locked and np.array_equal(pos, stop)


def test_switch_time_slows_a_short_hand_over():
    layout = JointLayout.symmetric(5, 0.01)
    ticks = {}
    for T in (0.0, 2.0):
        lim = SetpointLimiter(layout.decoder, V_MAX, A_MAX, DT)
        lim.start(min_time_s=T)
        for k in range(1000):
            lim.step((0.001, 0.0), (0.0, 0.0))
            if lim.locked:
                break
        ticks[T] = k
    assert ticks[0.0] * DT < 1.0 and ticks[2.0] * DT >= 2.0 * 0.95


def test_joint_norm_is_the_largest_decoded_joint():
    rng = np.random.default_rng(501)
    layout = JointLayout([0.1, 2.0, 4.0, 5.0], [0.01, 0.012, 0.008, 0.01])
    lim = SetpointLimiter(layout.decoder, V_MAX, A_MAX, DT)
    for x, y in rng.normal(size=(100, 2)):
        assert lim.joint_norm(x, y) == pytest.approx(joint_max(layout, [x, y]), rel=1e-14)


@pytest.mark.parametrize("bad", [dict(v_max=0.0), dict(a_max=-1.0), dict(dt=0.0), dict(v_max=float("nan"))])
def test_invalid_limits_are_rejected(bad):
    args = dict(v_max=V_MAX, a_max=A_MAX, dt=DT) | bad
    with pytest.raises(ValueError, match="bound"):
        SetpointLimiter(JointLayout.symmetric(3, 0.01).decoder, **args)
