"""Tests for common.actuator: exact zero-order-hold PT1 and the uniform measurement noise of the
paper's demonstration (section VII, Table I)."""

import math

import numpy as np
import pytest

from hypothesis import given, settings
from hypothesis import strategies as st

from common.actuator import PT1, FloatPT1, UniformNoise

TAU, DT = 0.2, 0.01  # Table I demonstration


def test_step_response_equals_the_analytic_solution():
    """x(t) = u + (x0 - u) exp(-t/tau) at every sample instant (exact ZOH, no drift)."""
    x0 = np.array([0.002, -0.001, 0.0, 0.003, -0.004])
    u = np.array([-0.001, 0.004, 0.002, 0.003, 0.0])
    act = PT1(TAU, DT, x0)
    for k in range(1, 301):
        x = act.step(u)
        expected = u + (x0 - u) * math.exp(-k * DT / TAU)
        np.testing.assert_allclose(x, expected, rtol=0, atol=1e-17)
    np.testing.assert_array_equal(act.x, x)
    # time-constant reading: 63.2 % of the step after t = tau
    act = PT1(TAU, DT, [0.0])
    for _ in range(int(round(TAU / DT))):
        act.step([1.0])
    assert act.x[0] == pytest.approx(1 - math.exp(-1), rel=1e-12)


def test_piecewise_constant_command_matches_ode_integration():
    """Exact ZOH: the discrete update equals integrating tau x' = u - x over each interval."""
    rng = np.random.default_rng(601)
    commands = rng.uniform(-0.01, 0.01, (40, 3))
    act = PT1(TAU, DT, np.zeros(3))
    x_ref = np.zeros(3)
    h = DT / 1000
    for u in commands:
        act.step(u)
        for _ in range(1000):  # RK4 on the linear ODE
            f = lambda x: (u - x) / TAU  # noqa: E731
            k1 = f(x_ref)
            k2 = f(x_ref + h / 2 * k1)
            k3 = f(x_ref + h / 2 * k2)
            k4 = f(x_ref + h * k3)
            x_ref = x_ref + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        np.testing.assert_allclose(act.x, x_ref, rtol=0, atol=1e-15)


def test_per_joint_time_constants_and_ideal_actuator():
    """alpha = exp(-dt/tau) per joint, 0 for tau = 0 (the ideal actuator follows at once). Compared
    within two units in the last place of 1: numpy's vectorised exp may round differently from libm's
    by one ulp (CPU- and version-dependent), and 1 - alpha keeps that absolute error."""
    tau = np.array([0.1, 0.2, 0.0])
    act = PT1(tau, DT, np.zeros(3))
    alpha = [math.exp(-DT / 0.1), math.exp(-DT / 0.2), 0.0]
    ulp2 = 2 * np.finfo(float).eps
    np.testing.assert_allclose(act.alpha, alpha, rtol=0, atol=ulp2)
    x = act.step([1.0, 1.0, 1.0])
    np.testing.assert_allclose(x, [1 - alpha[0], 1 - alpha[1], 1.0], rtol=0, atol=ulp2)
    act.reset([0.5, 0.5, 0.5])
    np.testing.assert_array_equal(act.x, 0.5)
    x = act.step(2.0)  # a scalar command broadcasts to all joints
    assert x.shape == (3,)


@pytest.mark.parametrize("args, match", [
    ((-0.2, DT, [0.0]), r"tau = -0.2 violates the bound tau >= 0.0"),
    ((TAU, 0.0, [0.0]), r"dt = 0.0 violates the bound dt > 0.0"),
    ((TAU, DT, [0.0, np.nan]), r"x0\[1\] = nan is not finite"),
    (([0.1, 0.2], DT, [0.0, 0.0, 0.0]), r"tau has shape \(2,\)"),
])
def test_pt1_rejects_invalid_parameters(args, match):
    with pytest.raises(ValueError, match=match):
        PT1(*args)


def test_pt1_step_rejects_invalid_commands():
    act = PT1(TAU, DT, np.zeros(5))
    with pytest.raises(ValueError, match=r"u has shape \(4,\); expected \(5,\)"):
        act.step(np.zeros(4))
    with pytest.raises(ValueError, match=r"u\[2\] = inf is not finite"):
        act.step([0, 0, np.inf, 0, 0])
    np.testing.assert_array_equal(act.x, 0.0)  # a rejected command leaves the state unchanged
    with pytest.raises(ValueError, match=r"x0 has shape \(3,\); expected \(5,\)"):
        act.reset(np.zeros(3))


def test_uniform_noise_distribution_and_shapes():
    amplitude = 1e-4  # 0.1 mm, Table I demonstration
    noise = UniformNoise(amplitude, rng=602)
    e = noise.sample((200_000, 5))
    assert e.shape == (200_000, 5) and e.dtype == np.float64
    assert e.min() >= -amplitude and e.max() < amplitude
    assert e.min() < -0.999 * amplitude and e.max() > 0.999 * amplitude
    assert abs(e.mean()) < 1e-6
    np.testing.assert_allclose(e.std(), amplitude / math.sqrt(3), rtol=0.01)
    assert noise(5).shape == (5,)
    assert noise((2, 3)).shape == (2, 3)
    assert noise(np.zeros((4, 5))).shape == (4, 5)
    assert noise([0.0, 0.0, 0.0]).shape == (3,)
    assert noise.sample(0).shape == (0,)
    x = np.full(5, 0.01)
    y = noise.apply(x)
    assert y.shape == (5,) and np.all(np.abs(y - x) <= amplitude) and np.any(y != x)


def test_uniform_noise_seeding_and_amplitudes():
    a = UniformNoise(1e-4, rng=603).sample(10)
    b = UniformNoise(1e-4, rng=np.random.default_rng(603)).sample(10)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, UniformNoise(1e-4, rng=604).sample(10))
    np.testing.assert_array_equal(UniformNoise(0.0, rng=605).sample(4), 0.0)
    per_joint = UniformNoise([1e-4, 0.0, 2e-4], rng=606).sample((1000, 3))
    assert np.abs(per_joint[:, 0]).max() <= 1e-4 and np.all(per_joint[:, 1] == 0)
    assert np.abs(per_joint[:, 2]).max() > 1e-4
    with pytest.raises(ValueError, match=r"amplitude = -1e-05 violates the bound"):
        UniformNoise(-1e-5, rng=1)
    with pytest.raises(ValueError, match=r"shape = \(2, -1\)"):
        UniformNoise(1e-4, rng=1).sample((2, -1))
    with pytest.raises(ValueError, match=r"amplitude has shape \(3,\)"):
        UniformNoise([1e-4, 1e-4, 1e-4], rng=1).sample((2, 4))


def test_advance_is_step_without_the_checks():
    """The sim's per-tick path gives the very states step() gives (the same operations)."""
    rng = np.random.default_rng(5)
    checked, unchecked = PT1([0.2, 0.05, 0.0, 1.0], DT, np.zeros(4)), PT1([0.2, 0.05, 0.0, 1.0], DT, np.zeros(4))
    for _ in range(50):
        u = rng.uniform(-0.01, 0.01, 4)
        assert np.array_equal(checked.step(u), unchecked.advance(u))
    assert np.array_equal(checked.x, unchecked.x)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(1, 12), seed=st.integers(0, 2**32 - 1), scale=st.sampled_from([1e-6, 1e-3, 1.0, 1e3]),
       ideal=st.booleans())
def test_float_pt1_is_the_numpy_bank_to_the_bit(n, seed, scale, ideal):
    """The sim's bank on Python floats: the very states of PT1.advance, with the same parameters."""
    rng = np.random.default_rng(seed)
    tau = rng.uniform(0.01, 1.0, n)
    if ideal:
        tau[0] = 0.0
    x0 = rng.uniform(-scale, scale, n)
    bank, floats = PT1(tau, DT, x0), FloatPT1(tau, DT, x0)
    assert floats.x == x0.tolist() and floats.alpha == bank.alpha.tolist()
    for _ in range(20):
        u = rng.uniform(-scale, scale, n)
        x = floats.advance(u.tolist())
        assert all(type(v) is float for v in x)
        assert x == bank.advance(u).tolist() and floats.x is x


def test_float_pt1_checks_like_pt1():
    with pytest.raises(ValueError, match="tau"):
        FloatPT1(-0.1, DT, [0.0])
    with pytest.raises(ValueError, match="x0"):
        FloatPT1(0.2, DT, [0.0, float("nan")])
    with pytest.raises(ValueError, match=r"x0 has shape \(2, 2\)"):
        FloatPT1(0.2, DT, np.zeros((2, 2)))
    assert FloatPT1(0.2, DT, [1.0, 2.0]).alpha == [math.exp(-DT / 0.2)] * 2  # a scalar tau, per joint


@pytest.mark.parametrize("amplitude", [1e-4, [1e-4, 0.0, 2e-4]])
@pytest.mark.parametrize("block", [1, 7, 256])
def test_noise_rows_are_successive_samples(amplitude, block):
    """Drawn a block at a time, the rows are the values (and the order) of one sample(n) per row."""
    n = np.size(amplitude) if np.ndim(amplitude) else 3
    rows, one_by_one = UniformNoise(amplitude, rng=11).rows(n, block), UniformNoise(amplitude, rng=11)
    for _ in range(3 * block + 5):
        row = next(rows)
        assert all(type(v) is float for v in row)
        assert row == one_by_one.sample(n).tolist()
