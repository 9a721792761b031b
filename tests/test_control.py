"""Tests for common.control: the P/PD controller with pre-compensation on Clarke coordinates
(paper section VI and the demonstration of section VII)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.actuator import PT1
from common.clarke import ON_MANIFOLD_TOL_M, JointLayout, residual
from common.control import ClarkeController

PROPERTY = settings(max_examples=100, deadline=None)
clarke = st.tuples(st.floats(-0.05, 0.05), st.floats(-0.05, 0.05)).map(np.array)


@given(rho_d=clarke, rho_dot_d=clarke, rho_m=clarke, rho_dot_m=clarke,
       kp=st.floats(0, 50), kd=st.floats(0, 5), tau_ff=st.floats(0, 1))
@PROPERTY
def test_update_formula_scalar_gains(rho_d, rho_dot_d, rho_m, rho_dot_m, kp, kd, tau_ff):
    """u = rho_d + tau_ff rho_dot_d + K_P (rho_d - rho_m) + K_D (rho_dot_d - rho_dot_m)."""
    ctrl = ClarkeController(kp, kd=kd, tau_ff=tau_ff)
    expected = rho_d + tau_ff * rho_dot_d + kp * (rho_d - rho_m) + kd * (rho_dot_d - rho_dot_m)
    np.testing.assert_allclose(ctrl.update(rho_d, rho_dot_d, rho_m, rho_dot_m), expected,
                               rtol=1e-14, atol=1e-17)
    # no measured velocity: the derivative term is omitted
    np.testing.assert_allclose(ctrl.update(rho_d, rho_dot_d, rho_m),
                               rho_d + tau_ff * rho_dot_d + kp * (rho_d - rho_m),
                               rtol=1e-14, atol=1e-17)


def test_update_formula_matrix_gains():
    rng = np.random.default_rng(501)
    kp = rng.normal(size=(2, 2))
    kd = rng.normal(size=(2, 2))
    ctrl = ClarkeController(kp, kd=kd, tau_ff=0.2)
    rd, vd, rm, vm = rng.normal(0, 0.01, (4, 2))
    expected = rd + 0.2 * vd + kp @ (rd - rm) + kd @ (vd - vm)
    np.testing.assert_allclose(ctrl.update(rd, vd, rm, vm), expected, rtol=1e-13, atol=1e-17)
    # k I as a matrix equals the scalar gain
    np.testing.assert_allclose(ClarkeController(3.0 * np.eye(2)).update(rd, vd, rm),
                               ClarkeController(3.0).update(rd, vd, rm), rtol=1e-15)


@pytest.mark.parametrize("batch", [(), (6,), (2, 3)])
def test_update_batch_ranks_and_broadcasting(batch):
    rng = np.random.default_rng(502)
    ctrl = ClarkeController(np.array([[10.0, 1.0], [-1.0, 10.0]]), kd=0.5, tau_ff=0.2, r_max=0.01)
    rd, vd, rm, vm = rng.normal(0, 0.01, (4,) + batch + (2,))
    u = ctrl.update(rd, vd, rm, vm)
    assert u.shape == batch + (2,)
    flat = [ctrl.update(*args) for args in zip(*(x.reshape(-1, 2) for x in (rd, vd, rm, vm)))]
    np.testing.assert_allclose(u.reshape(-1, 2), np.array(flat), rtol=1e-14, atol=1e-18)
    # a single desired state broadcast against a batch of measurements
    u_b = ctrl.update(rd.reshape(-1, 2)[0], vd.reshape(-1, 2)[0], rm)
    assert u_b.shape == batch + (2,)


def test_radial_saturation_keeps_direction():
    ctrl = ClarkeController(10.0, r_max=0.005)
    u = ctrl.update([0.01, 0.0], [0.0, 0.0], [0.0, 0.01])  # raw u = [0.11, -0.1]
    assert np.hypot(*u) == pytest.approx(0.005, rel=1e-14)
    raw = np.array([0.11, -0.1])
    np.testing.assert_allclose(u / np.hypot(*u), raw / np.hypot(*raw), rtol=1e-14)
    inside = ctrl.update([0.001, 0.0], [0.0, 0.0], [0.001, 0.0])
    np.testing.assert_array_equal(inside, [0.001, 0.0])  # unchanged below r_max
    np.testing.assert_array_equal(ctrl.update([0.0, 0.0], [0.0, 0.0], [0.0, 0.0]), [0.0, 0.0])


@given(rho_d=clarke, rho_m=clarke, noise=st.lists(st.floats(-1e-4, 1e-4), min_size=5,
                                                  max_size=5))
@PROPERTY
def test_decoded_command_always_on_the_manifold(rho_d, rho_m, noise):
    """Section VI: the output is a Clarke vector, so the decoded command is always feasible,
    however noisy the (encoded) measurement."""
    layout = JointLayout.symmetric(5, 0.01)
    measured = layout.encode(layout.decode(rho_m) + np.array(noise))
    u = ClarkeController(10.0, tau_ff=0.2, r_max=0.02).update(rho_d, [0.0, 0.0], measured)
    assert residual(layout.decode(u), layout) < ON_MANIFOLD_TOL_M
    assert np.hypot(*u) <= 0.02 * (1 + 1e-15)


def test_stateless_restart_resumes_without_jump():
    rng = np.random.default_rng(503)
    args = rng.normal(0, 0.01, (4, 2))
    first = ClarkeController(10.0, kd=0.1, tau_ff=0.2)
    a = first.update(*args)
    for _ in range(5):
        first.update(*rng.normal(0, 0.01, (4, 2)))
    restarted = ClarkeController(10.0, kd=0.1, tau_ff=0.2)
    np.testing.assert_array_equal(first.update(*args), a)
    np.testing.assert_array_equal(restarted.update(*args), a)


def _track_ramp(tau_ff, kp, tau=0.2, dt=0.01, v=0.01, steps=300):
    """Noise-free PT1 tracking a ramp in one Clarke coordinate; returns the final lag."""
    act = PT1(tau, dt, np.zeros(2))
    ctrl = ClarkeController(kp, tau_ff=tau_ff)
    for k in range(steps):
        t = k * dt
        u = ctrl.update([v * t, 0.0], [v, 0.0], act.x)
        act.step(u)
    return v * steps * dt - act.x[0]


def test_pre_compensation_removes_the_pt1_lag():
    """With tau_ff = tau the lag on a ramp shrinks from tau v (open loop) or tau v/(1+kp) (P) to
    the zero-order-hold residue of about v dt/2."""
    tau, dt, v = 0.2, 0.01, 0.01
    lag_open = _track_ramp(0.0, 0.0)
    lag_p = _track_ramp(0.0, 10.0)
    lag_ff = _track_ramp(tau, 0.0)
    lag_ff_p = _track_ramp(tau, 10.0)
    assert lag_open == pytest.approx(v * (dt / (1 - math.exp(-dt / tau))), rel=1e-6)
    assert lag_p == pytest.approx(tau * v / 11, rel=0.1)
    # exact steady state of the ZOH loop with feed-forward only: v (dt/(1 - e^{-dt/tau}) - tau)
    assert lag_ff == pytest.approx(v * (dt / (1 - math.exp(-dt / tau)) - tau), rel=1e-6)
    assert abs(lag_ff) < v * dt  # about v dt / 2
    assert abs(lag_ff_p) < abs(lag_ff) and abs(lag_ff_p) < abs(lag_p) / 10


@pytest.mark.parametrize("kwargs, match", [
    ({"kp": -1.0}, r"kp = -1.0 violates the bound kp >= 0.0"),
    ({"kp": np.nan}, r"kp = nan is not finite"),
    ({"kp": np.ones(3)}, r"kp has shape \(3,\); expected \(\) \(scalar, >= 0\) or \(2, 2\)"),
    ({"kp": [[1.0, np.inf], [0.0, 1.0]]}, r"kp\[0, 1\] = inf is not finite"),
    ({"kp": 1.0, "kd": -0.1}, r"kd = -0.1 violates the bound kd >= 0.0"),
    ({"kp": 1.0, "tau_ff": -0.2}, r"tau_ff = -0.2 violates the bound tau_ff >= 0.0"),
    ({"kp": 1.0, "r_max": 0.0}, r"r_max = 0.0 violates the bound r_max > 0.0"),
])
def test_controller_rejects_invalid_gains(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ClarkeController(**kwargs)


@pytest.mark.parametrize("gain", [10.0, 0.0, np.array([[1.0, 0.0], [0.0, 0.0]])])
def test_update_rejects_non_finite_and_bad_shapes(gain):
    ctrl = ClarkeController(gain, kd=0.0, tau_ff=0.0)
    ok = np.zeros(2)
    for pos, name in enumerate(["rho_d", "rho_dot_d", "rho_m", "rho_dot_m"]):
        for bad_value in (np.nan, np.inf, -np.inf):
            args = [ok, ok, ok, ok]
            bad = np.zeros(2)
            bad[1] = bad_value
            args[pos] = bad
            with pytest.raises(ValueError, match=rf"{name}\[1\] = {bad_value} is not finite"):
                ctrl.update(*args)
    with pytest.raises(ValueError, match=r"rho_m has shape \(3,\); expected \(\.\.\., 2\)"):
        ctrl.update(ok, ok, np.zeros(3))
    with pytest.raises(ValueError, match=r"rho_dot_m has shape \(5,\)"):
        ctrl.update(ok, ok, ok, np.zeros(5))
    with pytest.raises(ValueError, match=r"do not broadcast"):
        ctrl.update(np.zeros((3, 2)), ok, np.zeros((4, 2)))


@settings(max_examples=200, deadline=None)
@given(vecs=st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6),
       kp=st.one_of(st.floats(0.0, 50.0), st.lists(st.floats(-50.0, 50.0), min_size=4, max_size=4)
                    .map(lambda k: np.array(k).reshape(2, 2))),
       tau=st.floats(0.0, 1.0), r_max=st.one_of(st.none(), st.floats(1e-4, 0.1)))
def test_update_one_is_update_to_the_bit(vecs, kp, tau, r_max):
    """The services' per-tick path (on Python floats) gives the very command update() (numpy) gives,
    for scalar and full 2x2 gains, with and without saturation."""
    ctrl = ClarkeController(kp=kp, tau_ff=tau, r_max=r_max)
    rd, vd, rm = (np.array(vecs[i:i + 2]) for i in (0, 2, 4))
    assert np.array_equal(ctrl.update_one(rd, vd, rm), ctrl.update(rd, vd, rm))
