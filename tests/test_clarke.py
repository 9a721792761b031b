"""Tests for common.clarke.

Paper equations: eq:psi, eq:rho, eq:sum_rho, eq:forward, eq:inverse, eq:MP, eq:MP_inverse,
eq:rho_clarke_modulus_rho, eq:encoder-decoder; clarke_math.md sections 2-4 (arbitrary layouts,
d_ref rescaling).
"""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from common.clarke import (LAYOUT_RANK_TOL, ON_MANIFOLD_TOL_M, JointLayout, residual, transcode,
                           validate_clarke, validate_joints, validate_scalar)
from common.kinematics import bending, clarke_from_bending

PROPERTY = settings(max_examples=100, deadline=None)
#: Round-trip tolerance in m per metre of magnitude and per unit of condition number.
ROUND_TRIP_REL_TOL = 1e-13


# ---------------------------------------------------------------- strategies


@st.composite
def symmetric_layouts(draw, n_min=3, n_max=64):
    n = draw(st.integers(n_min, n_max))
    d = draw(st.floats(1e-3, 0.05))
    offset = draw(st.floats(-math.pi, math.pi))
    order = draw(st.sampled_from(["ccw", "cw", "permuted"]))
    psi = offset + 2 * math.pi * np.arange(n) / n
    if order == "cw":
        psi = offset - 2 * math.pi * np.arange(n) / n
    elif order == "permuted":
        psi = np.random.default_rng(draw(st.integers(0, 2**32 - 1))).permutation(psi)
    return JointLayout(psi, d)


@st.composite
def arbitrary_layouts(draw, n_min=3, n_max=64):
    n = draw(st.integers(n_min, n_max))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    psi = rng.uniform(-math.pi, math.pi, n)
    d = rng.uniform(2e-3, 0.05, n) if draw(st.booleans()) else draw(st.floats(1e-3, 0.05))
    try:
        layout = JointLayout(psi, d)
    except ValueError:
        assume(False)
    assume(layout.condition_number < 1e4)
    return layout


any_layouts = st.one_of(symmetric_layouts(), arbitrary_layouts())
clarke_vectors = st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1)).map(np.array)


def paper_encoder(psi):
    """eq:MP written out: (2/n) [cos psi_i; sin psi_i]."""
    n = len(psi)
    return (2.0 / n) * np.array([np.cos(psi), np.sin(psi)])


def paper_decoder(psi):
    """eq:MP_inverse written out: rows [cos psi_i, sin psi_i]."""
    return np.array([np.cos(psi), np.sin(psi)]).T


# ---------------------------------------------------------------- symmetric layouts: the paper


@pytest.mark.parametrize("n", [3, 4, 5, 7, 64])
def test_eq_psi_default_joint_angles(n):
    """eq:psi: psi_i = 2 pi (i - 1)/n and d_i = d."""
    layout = JointLayout.symmetric(n, 0.01)
    i = np.arange(1, n + 1)
    np.testing.assert_allclose(layout.psi, 2 * np.pi * (i - 1) / n, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(layout.d, np.full(n, 0.01))
    assert layout.n == n and layout.is_symmetric and layout.d_ref == 0.01
    assert layout.condition_number == 1.0


@pytest.mark.parametrize("n", [3, 4, 5, 6, 11, 64])
@pytest.mark.parametrize("offset", [0.0, 0.3, -2.0])
def test_eq_MP_and_eq_MP_inverse_are_the_paper_matrices(n, offset):
    """eq:MP (2/n factor) and eq:MP_inverse, exactly, for a symmetric layout."""
    layout = JointLayout.symmetric(n, 0.02, offset=offset)
    np.testing.assert_array_equal(layout.encoder, paper_encoder(layout.psi))
    np.testing.assert_array_equal(layout.decoder, paper_decoder(layout.psi))
    assert layout.encoder.shape == (2, n) and layout.decoder.shape == (n, 2)


@pytest.mark.parametrize("n", [3, 4, 5, 9, 64])
def test_eq_MP_inverse_is_right_inverse_and_transpose_property(n):
    """eq:MP_inverse is the right-inverse of eq:MP; M_P^T = (2/n) M_P^-1 (paper, sec. II-C)."""
    layout = JointLayout.symmetric(n, 0.01)
    np.testing.assert_allclose(layout.encoder @ layout.decoder, np.eye(2), rtol=0, atol=1e-15)
    np.testing.assert_allclose(layout.encoder.T, (2.0 / n) * layout.decoder, rtol=0, atol=1e-16)


@given(layout=symmetric_layouts())
@PROPERTY
def test_generalised_transform_reduces_to_paper_for_symmetric_layouts(layout):
    """clarke_math.md section 3: d_ref (A^T A)^-1 A^T and A/d_ref equal eq:MP / eq:MP_inverse."""
    a = np.stack([layout.d * np.cos(layout.psi), layout.d * np.sin(layout.psi)], axis=1)
    assert layout.is_symmetric
    np.testing.assert_allclose(layout.d_ref * np.linalg.pinv(a), layout.encoder, rtol=0,
                               atol=1e-14)
    np.testing.assert_allclose(a / layout.d_ref, layout.decoder, rtol=0, atol=1e-15)
    np.testing.assert_allclose(layout.decoder_norm, np.linalg.norm(layout.decoder, 2), rtol=1e-12)


@given(layout=arbitrary_layouts())
@PROPERTY
def test_arbitrary_layout_matrices_are_scaled_pseudo_inverse(layout):
    """clarke_math.md section 3: decoder = A/d_ref, encoder = d_ref pinv(A), d_ref = mean(d)."""
    a = np.stack([layout.d * np.cos(layout.psi), layout.d * np.sin(layout.psi)], axis=1)
    np.testing.assert_allclose(layout.decoder, a / layout.d_ref, rtol=0, atol=1e-15)
    scale = np.abs(layout.encoder).max()
    np.testing.assert_allclose(layout.encoder, layout.d_ref * np.linalg.pinv(a), rtol=0,
                               atol=1e-12 * scale * layout.condition_number)
    np.testing.assert_allclose(layout.d_ref, np.mean(layout.d), rtol=1e-15)
    np.testing.assert_allclose(layout.decoder_norm, np.linalg.norm(layout.decoder, 2), rtol=1e-12)


def test_d_ref_choices():
    """d_ref = d for equal distances (symmetric or not), mean(d_i) otherwise, or user-given."""
    psi = [0.0, 1.0, 2.5, 4.0]
    assert JointLayout(psi, 0.01).d_ref == 0.01
    assert JointLayout(psi, [0.01, 0.02, 0.03, 0.02]).d_ref == pytest.approx(0.02, rel=1e-15)
    custom = JointLayout.symmetric(5, 0.01)
    scaled = JointLayout(custom.psi, 0.01, d_ref=0.02)
    assert not np.array_equal(scaled.encoder, custom.encoder)
    np.testing.assert_allclose(scaled.encoder @ scaled.decoder, np.eye(2), atol=1e-15)
    # the latent of the scaled layout is d_ref * phi
    phi, theta = 0.7, -1.2
    rho = custom.decode(clarke_from_bending(phi, theta, 0.01))
    np.testing.assert_allclose(bending(scaled.encode(rho), 0.02), (phi, theta), rtol=1e-13)


def test_is_symmetric_detection():
    base = 2 * np.pi * np.arange(6) / 6
    assert JointLayout(base[::-1] + 0.4, 0.01).is_symmetric  # clockwise numbering, offset
    assert JointLayout(np.random.default_rng(11).permutation(base) + 7.0, 0.01).is_symmetric
    assert JointLayout(base + 2 * np.pi * np.array([0, 1, 0, -1, 2, 0]), 0.01).is_symmetric
    assert not JointLayout(base + np.array([0, 1e-6, 0, 0, 0, 0]), 0.01).is_symmetric
    assert not JointLayout(base, [0.01, 0.01, 0.01, 0.01, 0.01, 0.011]).is_symmetric


def test_layout_arrays_are_read_only():
    layout = JointLayout.symmetric(5, 0.01)
    for arr in (layout.psi, layout.d, layout.encoder, layout.decoder):
        assert not arr.flags.writeable
        with pytest.raises(ValueError):
            arr[0] = 1.0


# ---------------------------------------------------------------- encode / decode


@pytest.mark.parametrize("batch", [(), (7,), (3, 4), (2, 1, 3)])
def test_eq_rho_decode_elementwise_and_batch_ranks(batch):
    """eq:rho / eq:inverse: rho_i = rho_Re cos psi_i + rho_Im sin psi_i; batch ranks 0, 1, >= 2."""
    rng = np.random.default_rng(101)
    layout = JointLayout.symmetric(5, 0.01, offset=0.2)
    rho_bar = rng.uniform(-0.02, 0.02, batch + (2,))
    rho = layout.decode(rho_bar)
    assert rho.shape == batch + (5,) and rho.dtype == np.float64
    expected = (rho_bar[..., 0:1] * np.cos(layout.psi) + rho_bar[..., 1:2] * np.sin(layout.psi))
    np.testing.assert_allclose(rho, expected, rtol=0, atol=1e-17)
    # batch against a loop over single vectors
    flat_bar = rho_bar.reshape(-1, 2)
    looped = np.array([layout.decode(v) for v in flat_bar]).reshape(batch + (5,))
    np.testing.assert_allclose(rho, looped, rtol=1e-15, atol=1e-18)  # BLAS may round differently
    enc = layout.encode(rho)
    assert enc.shape == batch + (2,)
    looped_enc = np.array([layout.encode(v) for v in rho.reshape(-1, 5)]).reshape(batch + (2,))
    np.testing.assert_allclose(enc, looped_enc, rtol=1e-15, atol=1e-18)


def test_lists_and_ints_are_accepted_and_float64_returned():
    layout = JointLayout.symmetric(3, 0.01)
    out = layout.encode([1, 0, -1])
    assert out.dtype == np.float64 and out.shape == (2,)
    assert layout.decode([0, 0]).tolist() == [0.0, 0.0, 0.0]


@given(layout=symmetric_layouts(), rho_bar=clarke_vectors)
@PROPERTY
def test_eq_forward_eq_inverse_round_trip_symmetric(layout, rho_bar):
    """eq:forward after eq:inverse is the identity; and the other way round on the manifold."""
    rho = layout.decode(rho_bar)
    tol = ROUND_TRIP_REL_TOL * max(np.abs(rho_bar).max(), 1e-3)
    np.testing.assert_allclose(layout.encode(rho), rho_bar, rtol=0, atol=tol)
    np.testing.assert_allclose(layout.decode(layout.encode(rho)), rho, rtol=0, atol=tol)


@given(layout=arbitrary_layouts(), rho_bar=clarke_vectors)
@PROPERTY
def test_round_trip_arbitrary_layouts(layout, rho_bar):
    """encode(decode(x)) = x for arbitrary joint locations (clarke_math.md section 3)."""
    rho = layout.decode(rho_bar)
    tol = ROUND_TRIP_REL_TOL * layout.condition_number * max(np.abs(rho_bar).max(), 1e-3)
    np.testing.assert_allclose(layout.encode(rho), rho_bar, rtol=0, atol=tol)
    np.testing.assert_allclose(layout.decode(layout.encode(rho)), rho, rtol=0, atol=tol)


@given(layout=any_layouts, rho_bar=clarke_vectors)
@PROPERTY
def test_decode_is_always_on_the_manifold(layout, rho_bar):
    """Every decoded vector has residual far below ON_MANIFOLD_TOL_M."""
    rho = layout.decode(rho_bar)
    assert residual(rho, layout) <= 1e-15 * layout.condition_number + 1e-17
    assert residual(rho, layout) < ON_MANIFOLD_TOL_M


@given(layout=symmetric_layouts(), rho_bar=clarke_vectors)
@PROPERTY
def test_eq_sum_rho_displacement_constraint_of_decoded_values(layout, rho_bar):
    """eq:sum_rho: sum_i rho_i = 0 for every decoded joint vector of a symmetric layout."""
    rho = layout.decode(rho_bar)
    assert abs(rho.sum()) <= 1e-15 * layout.n * max(np.abs(rho_bar).max(), 1e-3)


@given(layout=symmetric_layouts(), rho_bar=clarke_vectors)
@PROPERTY
def test_eq_rho_clarke_modulus_rho(layout, rho_bar):
    """eq:rho_clarke_modulus_rho: |rho_bar| = sqrt(2/n) sqrt(rho^T rho)."""
    rho = layout.decode(rho_bar)
    np.testing.assert_allclose(np.hypot(*layout.encode(rho)),
                               math.sqrt(2.0 / layout.n) * np.linalg.norm(rho),
                               rtol=1e-12, atol=1e-18)


@given(phi=st.floats(0.0, 2 * math.pi), theta=st.floats(-math.pi, math.pi), layout=any_layouts)
@PROPERTY
def test_arbitrary_layout_decodes_physical_joint_values(phi, theta, layout):
    """clarke_math.md section 3: rho_i = d_i phi cos(theta - psi_i) from d_ref phi e^{i theta}."""
    rho = layout.decode(clarke_from_bending(phi, theta, layout.d_ref))
    np.testing.assert_allclose(rho, layout.d * phi * np.cos(theta - layout.psi), rtol=0,
                               atol=1e-15)
    phi_back, theta_back = bending(layout.encode(rho), layout.d_ref)
    assert phi_back == pytest.approx(phi, abs=1e-9 * layout.condition_number)
    if phi > 1e-6:
        assert math.remainder(theta_back - theta, 2 * math.pi) == pytest.approx(
            0.0, abs=1e-8 * layout.condition_number)


# ---------------------------------------------------------------- projection and residual


def test_project_is_the_orthogonal_least_squares_projection():
    rng = np.random.default_rng(102)
    tol = 1e-14 * 1e-3  # relative rounding on 1 mm inputs
    for layout in (JointLayout.symmetric(6, 0.01),
                   JointLayout([0.1, 1.4, 2.0, 3.9, 5.0], [0.01, 0.012, 0.008, 0.01, 0.015])):
        x = rng.normal(0, 1e-3, (50, layout.n))
        p = layout.project(x)
        np.testing.assert_allclose(layout.project(p), p, rtol=0, atol=tol)  # idempotent
        # residual orthogonal to the manifold (to both decoder columns)
        np.testing.assert_allclose((x - p) @ layout.decoder, 0.0, atol=tol)
        np.testing.assert_allclose(residual(x, layout), np.linalg.norm(x - p, axis=-1),
                                   rtol=1e-12)
        # least squares: no on-manifold vector is closer (compare with lstsq)
        a = layout.decoder
        coef, *_ = np.linalg.lstsq(a, x.T, rcond=None)
        np.testing.assert_allclose(p, (a @ coef).T, rtol=0, atol=tol)
        # encoding a noisy vector is encoding its projection
        np.testing.assert_allclose(layout.encode(x), layout.encode(p), rtol=0, atol=tol)


def test_residual_three_joints_is_displacement_constraint():
    """eq:sum_rho for n = 3: the manifold is exactly sum = 0, residual = |sum|/sqrt(3)."""
    layout = JointLayout.symmetric(3, 0.01)
    rng = np.random.default_rng(103)
    x = rng.normal(0, 1e-3, (20, 3))
    np.testing.assert_allclose(residual(x, layout), np.abs(x.sum(-1)) / math.sqrt(3), rtol=1e-12)


def test_manifold_stricter_than_sum_zero_for_n_ge_4():
    """clarke_math.md section 2: for n >= 4, sum = 0 does not imply on-manifold."""
    layout = JointLayout.symmetric(4, 0.01)
    x = np.array([1e-3, -1e-3, 1e-3, -1e-3])  # sum 0, orthogonal to cos and sin of 0, 90, ...
    assert x.sum() == 0.0
    assert residual(x, layout) == pytest.approx(2e-3, rel=1e-12)
    assert residual(x, layout) > ON_MANIFOLD_TOL_M


@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_residual_and_project_batch_ranks(batch):
    rng = np.random.default_rng(104)
    layout = JointLayout.symmetric(5, 0.01)
    x = rng.normal(0, 1e-3, batch + (5,))
    r = residual(x, layout)
    assert r.shape == batch
    np.testing.assert_allclose(r, np.linalg.norm(x - layout.project(x), axis=-1), rtol=1e-12)
    assert layout.project(x).shape == batch + (5,)


def test_encoder_noise_scaling():
    """clarke_math.md section 2: iid joint noise of std s gives std s sqrt(2/n) per coordinate."""
    rng = np.random.default_rng(105)
    n, s = 5, 1e-4
    layout = JointLayout.symmetric(n, 0.01)
    out = layout.encode(rng.normal(0, s, (200_000, n)))
    np.testing.assert_allclose(out.std(axis=0), s * math.sqrt(2.0 / n), rtol=0.01)


# ---------------------------------------------------------------- encoder-decoder architecture


def test_eq_encoder_decoder_equals_paper_formula_for_equal_d_ref():
    """eq:encoder-decoder: rho_B = M_P,B^-1 M_P,A rho_A when d_ref is the same."""
    rng = np.random.default_rng(106)
    a = JointLayout.symmetric(3, 0.01)
    b = JointLayout.symmetric(7, 0.01, offset=0.5)
    rho_a = a.decode(rng.uniform(-0.01, 0.01, (10, 2)))
    np.testing.assert_allclose(transcode(rho_a, a, b), rho_a @ (b.decoder @ a.encoder).T,
                               rtol=0, atol=1e-17)


@given(layout_a=any_layouts, layout_b=any_layouts, phi=st.floats(0.0, 2.0),
       theta=st.floats(-3.1, 3.1))
@PROPERTY
def test_transcode_preserves_phi_and_theta(layout_a, layout_b, phi, theta):
    """eq:encoder-decoder with the d_ref_B/d_ref_A rescaling keeps the bending (section 4)."""
    rho_a = layout_a.decode(clarke_from_bending(phi, theta, layout_a.d_ref))
    rho_b = transcode(rho_a, layout_a, layout_b)
    assert rho_b.shape == (layout_b.n,)
    cond = layout_a.condition_number * layout_b.condition_number
    phi_b, theta_b = bending(layout_b.encode(rho_b), layout_b.d_ref)
    assert phi_b == pytest.approx(phi, abs=1e-10 * cond)
    if phi > 1e-6:
        assert math.remainder(theta_b - theta, 2 * math.pi) == pytest.approx(0.0, abs=1e-8 * cond)
    # physical joint values of B for that bending
    np.testing.assert_allclose(rho_b, layout_b.d * phi * np.cos(theta - layout_b.psi), rtol=0,
                               atol=1e-13 * cond)
    # lossless: back to A
    np.testing.assert_allclose(transcode(rho_b, layout_b, layout_a), rho_a, rtol=0,
                               atol=1e-13 * cond)


def test_transcode_without_rescaling_would_change_phi():
    """The paper's plain formula changes phi when d differs; ours does not (section 4)."""
    a, b = JointLayout.symmetric(4, 0.01), JointLayout.symmetric(4, 0.02)
    rho_a = a.decode(clarke_from_bending(0.5, 0.3, 0.01))
    plain = rho_a @ (b.decoder @ a.encoder).T
    assert bending(b.encode(plain), 0.02)[0] == pytest.approx(0.25, rel=1e-12)
    assert bending(b.encode(transcode(rho_a, a, b)), 0.02)[0] == pytest.approx(0.5, rel=1e-12)


@pytest.mark.parametrize("batch", [(), (3,), (2, 5)])
def test_transcode_batch_ranks(batch):
    rng = np.random.default_rng(107)
    a, b = JointLayout.symmetric(5, 0.01), JointLayout([0, 1, 2.5, 4], [0.01, 0.02, 0.01, 0.02])
    rho_a = rng.normal(0, 1e-3, batch + (5,))
    out = transcode(rho_a, a, b)
    assert out.shape == batch + (4,)
    looped = np.array([transcode(v, a, b) for v in rho_a.reshape(-1, 5)]).reshape(batch + (4,))
    np.testing.assert_allclose(out, looped, rtol=0, atol=1e-18)


# ---------------------------------------------------------------- validation


@pytest.mark.parametrize("args, match", [
    (([0.0, 1.0], 0.01), r"n = 2 joints; bound: n >= 3"),
    (([[0.0, 1.0, 2.0]], 0.01), r"psi has shape \(1, 3\)"),
    (([0.0, np.nan, 2.0], 0.01), r"psi\[1\] = nan is not finite"),
    (([0.0, 1.0, 2.0], [0.01, np.inf, 0.01]), r"d\[1\] = inf is not finite"),
    (([0.0, 1.0, 2.0], -0.01), r"d\[0\] = -0.01 violates the bound d > 0.0"),
    (([0.0, 1.0, 2.0], [0.01, 0.0, 0.01]), r"d\[1\] = 0.0 violates the bound d > 0.0"),
    (([0.0, 1.0, 2.0], [0.01, 0.01]), r"d has shape \(2,\); expected a scalar or \(3,\)"),
    (([0.0, 0.0, 0.0], 0.01), r"rank-deficient"),
    (([0.0, math.pi, 0.0, math.pi], 0.01), r"rank-deficient"),
])
def test_layout_rejects_invalid_input(args, match):
    with pytest.raises(ValueError, match=match):
        JointLayout(*args)


def test_layout_rank_tolerance_is_applied():
    eps = LAYOUT_RANK_TOL / 10
    with pytest.raises(ValueError, match="rank-deficient"):
        JointLayout([0.0, eps, math.pi], 0.01)
    JointLayout([0.0, 1e-3, math.pi], 0.01)  # ill-conditioned but rank 2: accepted


@pytest.mark.parametrize("kwargs, match", [
    ({"n": 2, "d": 0.01}, r"n = 2 joints; bound: n >= 3"),
    ({"n": 3.0, "d": 0.01}, r"must be an int"),
    ({"n": True, "d": 0.01}, r"must be an int"),
    ({"n": 3, "d": 0.0}, r"d = 0.0 violates the bound d > 0.0"),
    ({"n": 3, "d": [0.01, 0.01, 0.01]}, r"must be scalars"),
    ({"n": 3, "d": 0.01, "offset": np.nan}, r"offset = nan is not finite"),
])
def test_symmetric_rejects_invalid_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        JointLayout.symmetric(**kwargs)


def test_d_ref_must_be_positive():
    with pytest.raises(ValueError, match=r"d_ref = -1.0 violates the bound d_ref > 0.0"):
        JointLayout([0, 2, 4], 0.01, d_ref=-1.0)


def test_encode_decode_reject_invalid_input():
    layout = JointLayout.symmetric(5, 0.01)
    with pytest.raises(ValueError, match=r"rho has shape \(4,\); expected \(\.\.\., 5\)"):
        layout.encode(np.zeros(4))
    with pytest.raises(ValueError, match=r"rho has shape \(\)"):
        layout.encode(1.0)
    with pytest.raises(ValueError, match=r"rho_bar has shape \(3, 3\); expected \(\.\.\., 2\)"):
        layout.decode(np.zeros((3, 3)))
    for index in range(5):
        x = np.zeros(5)
        x[index] = np.inf
        with pytest.raises(ValueError, match=rf"rho\[{index}\] = inf is not finite"):
            layout.encode(x)
    x = np.zeros((2, 3, 5))
    x[1, 2, 3] = np.nan
    with pytest.raises(ValueError, match=r"rho\[1, 2, 3\] = nan is not finite"):
        layout.encode(x)
    with pytest.raises(ValueError, match=r"rho_bar\[1\] = -inf is not finite"):
        layout.decode([0.0, -np.inf])
    with pytest.raises(ValueError, match=r"rho\[0\] = nan"):
        layout.project([np.nan, 0, 0, 0, 0])
    with pytest.raises(ValueError, match=r"rho has shape"):
        residual(np.zeros(3), layout)
    with pytest.raises(ValueError, match=r"expected a JointLayout"):
        residual(np.zeros(5), "layout")


def test_huge_but_finite_values_are_not_rejected():
    layout = JointLayout.symmetric(3, 0.01)
    with np.errstate(over="ignore"):
        out = layout.encode([1e200, -1e200, 0.0])  # fast check overflows; exact check passes
    assert np.isfinite(out).all()


def test_transcode_rejects_invalid_input():
    a, b = JointLayout.symmetric(3, 0.01), JointLayout.symmetric(4, 0.01)
    with pytest.raises(ValueError, match=r"rho has shape \(4,\); expected \(\.\.\., 3\)"):
        transcode(np.zeros(4), a, b)
    with pytest.raises(ValueError, match=r"JointLayout"):
        transcode(np.zeros(3), a, None)


def test_validators():
    assert validate_joints([1, 2, 3], 3).dtype == np.float64
    assert validate_clarke([[1, 2]]).shape == (1, 2)
    with pytest.raises(ValueError, match=r"q\[2\] = nan"):
        validate_joints([0, 0, np.nan], 3, name="q")
    with pytest.raises(ValueError, match=r"v_max\[1\] = -1.0 violates the bound v_max > 0.0"):
        validate_scalar("v_max", [1.0, -1.0], minimum=0.0, strict=True)
    with pytest.raises(ValueError, match=r"theta_max = 4.0 violates the bound theta_max <= 3.14"):
        validate_scalar("theta_max", 4.0, maximum=3.14)
    assert float(validate_scalar("t_user", 0.0, minimum=0.0)) == 0.0


@PROPERTY
@given(layout=any_layouts, seed=st.integers(0, 2**32 - 1), scale=st.floats(1e-6, 0.05))
def test_encode_one_and_decode_one_are_encode_decode(layout, seed, scale):
    """The services' per-tick encode: bit-identical Clarke coordinates, the same distance from the
    manifold (to rounding), on and off the manifold."""
    q = np.random.default_rng(seed).uniform(-scale, scale, layout.n)
    rho_bar, off = layout.encode_one(tuple(q.tolist()))
    assert type(rho_bar) is tuple and all(type(x) is float for x in rho_bar)
    assert rho_bar == tuple(layout.encode(q).tolist())  # the same numpy product: equal floats
    assert off == pytest.approx(float(residual(q, layout)), rel=1e-9, abs=1e-15)
    assert layout.residual_one(tuple(q.tolist())) == pytest.approx(off, rel=1e-9, abs=1e-15)
    on = layout.decode(np.array(rho_bar))
    assert layout.encode_one(tuple(on.tolist()))[1] <= ON_MANIFOLD_TOL_M
    assert layout.residual_one(tuple(on.tolist())) <= ON_MANIFOLD_TOL_M
    q_one = layout.decode_one(rho_bar)
    assert type(q_one) is tuple and all(type(x) is float for x in q_one)
    np.testing.assert_allclose(q_one, on, rtol=1e-15, atol=1e-18)  # a two-term sum: exact but for a fused multiply-add
