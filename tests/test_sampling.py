"""Tests for common.sampling: the paper's rejection-free sampler (sec:sampling), built on
eq:rho_clarke_modulus_alt (modulus d phi) and eq:rho_clarke_argument (argument theta)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.clarke import ON_MANIFOLD_TOL_M, JointLayout, residual
from common.kinematics import bending
from common.sampling import FEASIBILITY_TOL_RAD, as_generator, feasibility_error, is_feasible, sample_clarke

PROPERTY = settings(max_examples=100, deadline=None)
PHI_MAX, THETA_MAX, D = 2 * math.pi / 3, math.pi, 0.01  # Table I


@given(count=st.integers(0, 300), d=st.floats(1e-3, 0.05), phi_max=st.floats(0.0, 2 * math.pi),
       theta_max=st.floats(0.0, math.pi), seed=st.integers(0, 2**32 - 1),
       uniform_area=st.booleans(), n=st.integers(3, 64))
@PROPERTY
def test_every_sample_is_feasible(count, d, phi_max, theta_max, seed, uniform_area, n):
    """sec:sampling: |rho_bar| = phi_max d U, arg = theta_max U[-1, 1): feasible by construction,
    and decoding gives a joint vector on the manifold."""
    rb = sample_clarke(count, d, phi_max, theta_max, rng=seed, uniform_area=uniform_area)
    assert rb.shape == (count, 2) and rb.dtype == np.float64
    assert is_feasible(rb, d, phi_max, theta_max).all()
    phi, theta = bending(rb, d)
    assert np.all(phi <= phi_max * (1 + 1e-15))
    assert np.all((np.abs(theta) <= theta_max + 1e-15) | (phi == 0))
    layout = JointLayout.symmetric(n, d)
    assert np.all(residual(layout.decode(rb), layout) < ON_MANIFOLD_TOL_M)


def test_distribution_matches_the_paper():
    """Modulus uniform in [0, phi_max d), argument uniform in [-theta_max, theta_max)."""
    rb = sample_clarke(200_000, D, PHI_MAX, 2.0, rng=301)
    phi, theta = bending(rb, D)
    u_mod = np.sort(phi / PHI_MAX)
    u_arg = np.sort((theta / 2.0 + 1.0) / 2.0)
    grid = (np.arange(u_mod.size) + 0.5) / u_mod.size
    # Kolmogorov-Smirnov distance against U[0, 1]; 1.63/sqrt(N) is the 1 % critical value
    assert np.max(np.abs(u_mod - grid)) < 1.63 / math.sqrt(u_mod.size)
    assert np.max(np.abs(u_arg - grid)) < 1.63 / math.sqrt(u_arg.size)
    assert theta.min() >= -2.0 and theta.max() < 2.0


def test_uniform_area_option():
    rb = sample_clarke(200_000, D, PHI_MAX, math.pi, rng=302, uniform_area=True)
    phi, _ = bending(rb, D)
    u = np.sort((phi / PHI_MAX) ** 2)
    grid = (np.arange(u.size) + 0.5) / u.size
    assert np.max(np.abs(u - grid)) < 1.63 / math.sqrt(u.size)
    # ... and the paper's default is not area-uniform
    phi_paper, _ = bending(sample_clarke(200_000, D, PHI_MAX, math.pi, rng=303), D)
    u_paper = np.sort((phi_paper / PHI_MAX) ** 2)
    assert np.max(np.abs(u_paper - grid)) > 0.1


def test_reproducible_and_documented_draw_order():
    a = sample_clarke(50, D, PHI_MAX, THETA_MAX, rng=304)
    b = sample_clarke(50, D, PHI_MAX, THETA_MAX, rng=np.random.default_rng(304))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, sample_clarke(50, D, PHI_MAX, THETA_MAX, rng=305))
    gen = np.random.default_rng(304)
    u_mod, u_arg = gen.random(50), gen.random(50)
    modulus = PHI_MAX * D * u_mod
    arg = THETA_MAX * (2 * u_arg - 1)
    np.testing.assert_allclose(a, np.stack([modulus * np.cos(arg), modulus * np.sin(arg)], -1),
                               rtol=0, atol=1e-18)
    # a passed Generator is advanced, not copied
    gen = np.random.default_rng(306)
    first, second = sample_clarke(5, D, 1.0, 1.0, rng=gen), sample_clarke(5, D, 1.0, 1.0, rng=gen)
    assert not np.array_equal(first, second)
    assert as_generator(gen) is gen


def test_per_sample_d_and_edge_values():
    d = np.array([0.01, 0.02, 0.005])
    rb = sample_clarke(3, d, PHI_MAX, THETA_MAX, rng=307)
    assert is_feasible(rb, d, PHI_MAX, THETA_MAX).all()
    assert sample_clarke(0, D, PHI_MAX, THETA_MAX, rng=1).shape == (0, 2)
    np.testing.assert_array_equal(sample_clarke(4, D, 0.0, THETA_MAX, rng=2), 0.0)
    rb = sample_clarke(100, D, PHI_MAX, 0.0, rng=3)  # theta_max = 0: all in the x-z plane
    np.testing.assert_array_equal(rb[:, 1], 0.0)
    assert np.all(rb[:, 0] >= 0)


def test_is_feasible_bounds():
    phi_max, theta_max = 1.0, 0.5
    inside = [D * 1.0 * math.cos(0.5), D * 1.0 * math.sin(0.5)]
    assert is_feasible(inside, D, phi_max, theta_max)
    assert not is_feasible([D * 1.01, 0.0], D, phi_max, theta_max)
    assert not is_feasible([D * 0.5 * math.cos(0.6), D * 0.5 * math.sin(0.6)], D, phi_max,
                           theta_max)
    assert is_feasible([0.0, 0.0], D, phi_max, 0.0)
    edge = [D * (phi_max + FEASIBILITY_TOL_RAD / 2), 0.0]
    assert is_feasible(edge, D, phi_max, theta_max)
    assert is_feasible(np.zeros((2, 3, 2)), D, phi_max, theta_max).shape == (2, 3)


def test_feasibility_error_agrees_with_is_feasible_and_names_value_and_bound():
    rng = np.random.default_rng(131)
    phi_max, theta_max = 1.0, 2.0
    for rb in rng.uniform(-1.5 * D, 1.5 * D, (400, 2)):
        why = feasibility_error(rb, D, phi_max, theta_max)
        assert (why is None) == bool(is_feasible(rb, D, phi_max, theta_max)), rb
        if why is not None and np.hypot(*rb) / D > phi_max:
            assert why == f"bending angle phi = {np.hypot(*rb) / D:.4f} rad exceeds phi_max = 1.0000 rad"
        elif why is not None:
            theta = math.atan2(rb[1], rb[0])
            assert why == f"bending plane theta = {theta:.4f} rad outside [-2.0000, 2.0000] rad"
    assert feasibility_error([0.0, 0.0], D, phi_max, 0.0) is None  # straight: any plane
    assert feasibility_error([D * (phi_max + FEASIBILITY_TOL_RAD / 2), 0.0], D, phi_max) is None
    with pytest.raises(ValueError, match=r"rho_bar has shape \(2, 2\); expected \(2,\)"):
        feasibility_error(np.zeros((2, 2)), D, phi_max)


@pytest.mark.parametrize("args, match", [
    ((-1, D, PHI_MAX, THETA_MAX), r"count = -1; bound: an int >= 0"),
    ((2.5, D, PHI_MAX, THETA_MAX), r"count = 2.5"),
    ((3, 0.0, PHI_MAX, THETA_MAX), r"d = 0.0 violates the bound d > 0.0"),
    ((3, [0.01, 0.01], PHI_MAX, THETA_MAX), r"d has shape \(2,\); expected a scalar or \(3,\)"),
    ((3, D, -0.1, THETA_MAX), r"phi_max = -0.1 violates the bound phi_max >= 0.0"),
    ((3, D, np.nan, THETA_MAX), r"phi_max = nan is not finite"),
    ((3, D, PHI_MAX, 4.0), r"theta_max = 4.0 violates the bound theta_max <= 3.14159"),
])
def test_sampler_rejects_invalid_input(args, match):
    with pytest.raises(ValueError, match=match):
        sample_clarke(*args, rng=0)


def test_bad_rng_rejected():
    with pytest.raises(ValueError, match=r"rng = 'seed' is not a Generator"):
        sample_clarke(3, D, PHI_MAX, THETA_MAX, rng="seed")
