"""Tests for common.kinematics.

Paper equations: eq:relation_to_arc, eq:rho_clarke_modulus, eq:rho_clarke_argument,
eq:rho_clarke_modulus_alt (and the parallel-curve sign argument of sec:virtual_displacement);
clarke_math.md section 6. Independent references written here: Webster & Jones (2010) arc-parameter
transform, the Jones & Walker (2006) three-tendon closed form, a Taylor expansion for the
near-straight case, and Rz(theta) Ry(phi) Rz(-theta).
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.clarke import JointLayout
from common.kinematics import (backbone, bending, clarke_from_bending, segment_transform,
                               to_crvis)

PROPERTY = settings(max_examples=100, deadline=None)
#: Agreement with the independent references, in m (positions) and dimensionless (rotations).
KINEMATICS_TOL = 1e-14

D, L = 0.01, 0.07  # Table I


def webster_jones(kappa, phi_wj, s):
    """Webster & Jones (IJRR 2010) transform, in *their* names: kappa curvature, phi_wj the
    bending-plane angle (our theta), s arc length. Valid for kappa != 0."""
    c, sn = math.cos(phi_wj), math.sin(phi_wj)
    ck, sk = math.cos(kappa * s), math.sin(kappa * s)
    return np.array([
        [c * c * (ck - 1) + 1, sn * c * (ck - 1), c * sk, c * (1 - ck) / kappa],
        [sn * c * (ck - 1), c * c * (1 - ck) + ck, sn * sk, sn * (1 - ck) / kappa],
        [-c * sk, -sn * sk, ck, sk / kappa],
        [0.0, 0.0, 0.0, 1.0],
    ])


def rot_z(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def rot_y(a):
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


# ---------------------------------------------------------------- arc parameters


@given(phi=st.floats(0.0, 4 * math.pi), theta=st.floats(-math.pi, math.pi),
       d=st.floats(1e-3, 0.05), l=st.floats(0.01, 0.5))
@PROPERTY
def test_eq_relation_to_arc_modulus_and_argument(phi, theta, d, l):
    """eq:relation_to_arc rho_bar = d l kappa [cos, sin]; eq:rho_clarke_modulus |rho_bar| = d l
    kappa; eq:rho_clarke_argument arg rho_bar = theta; with phi = l kappa."""
    kappa = phi / l
    rho_bar = clarke_from_bending(phi, theta, d)
    np.testing.assert_allclose(rho_bar, [d * l * kappa * math.cos(theta),
                                         d * l * kappa * math.sin(theta)], rtol=1e-14, atol=1e-18)
    phi_b, theta_b = bending(rho_bar, d)
    assert float(np.hypot(*rho_bar)) == pytest.approx(d * l * kappa, rel=1e-14, abs=1e-18)
    assert float(phi_b) == pytest.approx(phi, rel=1e-14, abs=1e-15)
    if phi > 1e-300:  # below, d * phi underflows to 0 and the argument is undefined
        assert math.remainder(float(theta_b) - theta, 2 * math.pi) == pytest.approx(0, abs=1e-12)


def test_bending_of_straight_and_ranges():
    phi, theta = bending([0.0, 0.0], D)
    assert phi == 0.0 and theta == 0.0
    _, theta = bending([-0.01, 0.0], D)
    assert theta == pytest.approx(math.pi)  # (-pi, pi]
    phi, theta = bending(np.zeros((3, 4, 2)), np.full((3, 4), D))
    assert phi.shape == theta.shape == (3, 4)


@pytest.mark.parametrize("batch", [(), (5,), (2, 3)])
def test_bending_batch_ranks(batch):
    rng = np.random.default_rng(201)
    rb = rng.uniform(-0.02, 0.02, batch + (2,))
    phi, theta = bending(rb, D)
    assert phi.shape == batch
    back = clarke_from_bending(phi, theta, D)
    np.testing.assert_allclose(back, rb, rtol=0, atol=1e-17)


# ---------------------------------------------------------------- segment transform


@given(phi=st.floats(1e-3, 2 * math.pi), theta=st.floats(-math.pi, math.pi),
       frac=st.floats(0.05, 1.0))
@PROPERTY
def test_segment_transform_matches_webster_jones(phi, theta, frac):
    """Positions and full rotations against Webster & Jones, bends up to 2 pi (beyond pi)."""
    s = frac * L
    ours = segment_transform(clarke_from_bending(phi, theta, D), D, L, s)
    ref = webster_jones(phi / L, theta, s)
    # the reference's own rounding: (1 - cos(kappa s))/kappa loses eps*l/phi to cancellation
    ref_err = 2 * np.finfo(float).eps * L / (phi * frac)
    np.testing.assert_allclose(ours[:3, :3], ref[:3, :3], rtol=0, atol=KINEMATICS_TOL)
    np.testing.assert_allclose(ours[:3, 3], ref[:3, 3], rtol=0,
                               atol=KINEMATICS_TOL * L + ref_err)
    np.testing.assert_array_equal(ours[3], [0, 0, 0, 1])


@pytest.mark.parametrize("phi", [math.pi, 1.5 * math.pi, 1.99 * math.pi, 3.0 * math.pi])
def test_bends_beyond_pi_match_webster_jones(phi):
    theta = 0.7
    ours = segment_transform(clarke_from_bending(phi, theta, D), D, L)
    np.testing.assert_allclose(ours, webster_jones(phi / L, theta, L), rtol=0, atol=1e-14)


def test_full_circle_returns_to_base():
    """phi = 2 pi: tip pose equals base pose (paper Fig. parallel curves, right)."""
    T = segment_transform(clarke_from_bending(2 * math.pi, 1.1, D), D, L)
    np.testing.assert_allclose(T, np.eye(4), rtol=0, atol=1e-14)  # sin near 2 pi: ~2 pi eps


def test_straight_configuration_exact():
    T = segment_transform([0.0, 0.0], D, L, s=np.array([0.0, 0.03, L]))
    for k, s in enumerate([0.0, 0.03, L]):
        expected = np.eye(4)
        expected[2, 3] = s
        np.testing.assert_array_equal(np.abs(T[k]), expected)


@pytest.mark.parametrize("phi", [1e-12, 1e-9, 1e-7, 1e-5])
def test_near_straight_matches_taylor_and_webster_jones(phi):
    """phi -> 0: smooth, no cancellation. Taylor reference to O(phi^3); Webster & Jones itself
    loses ~l*phi/2 to cancellation in 1 - cos, hence its looser tolerance."""
    theta = -2.3
    c, s = math.cos(theta), math.sin(theta)
    T = segment_transform(clarke_from_bending(phi, theta, D), D, L)
    taylor_p = L * np.array([phi / 2 * c, phi / 2 * s, 1 - phi**2 / 6])
    np.testing.assert_allclose(T[:3, 3], taylor_p, rtol=1e-9, atol=1e-25)
    taylor_r = np.array([[1 - phi**2 / 2 * c * c, -phi**2 / 2 * c * s, phi * c],
                         [-phi**2 / 2 * c * s, 1 - phi**2 / 2 * s * s, phi * s],
                         [-phi * c, -phi * s, 1 - phi**2 / 2]])
    np.testing.assert_allclose(T[:3, :3], taylor_r, rtol=0, atol=1e-15)
    wj = webster_jones(phi / L, theta, L)
    np.testing.assert_allclose(T[:3, :3], wj[:3, :3], rtol=0, atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], wj[:3, 3], rtol=0, atol=1e-10)


def test_derivative_continuous_through_straight():
    """Branchless and smooth: dp/drho_Re is the same from both sides of rho_bar = 0."""
    h = 1e-9
    plus = segment_transform([h, 0.0], D, L)[:3, 3]
    minus = segment_transform([-h, 0.0], D, L)[:3, 3]
    zero = segment_transform([0.0, 0.0], D, L)[:3, 3]
    slope = (plus - minus) / (2 * h)
    np.testing.assert_allclose(slope, [L / (2 * D), 0.0, 0.0], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose((plus - zero) / h, slope, rtol=1e-5, atol=1e-6)


@given(phi=st.floats(0.0, 4 * math.pi), theta=st.floats(-math.pi, math.pi))
@PROPERTY
def test_rotation_is_torsion_free_rz_ry_rz(phi, theta):
    """clarke_math.md section 6: R = Rz(theta) Ry(phi) Rz(-theta), proper orthonormal."""
    T = segment_transform(clarke_from_bending(phi, theta, D), D, L)
    R = T[:3, :3]
    np.testing.assert_allclose(R, rot_z(theta) @ rot_y(phi) @ rot_z(-theta), atol=1e-14)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-13)
    if phi > 1e-6:
        p = (L / phi) * np.array([math.cos(theta) * (1 - math.cos(phi)),
                                  math.sin(theta) * (1 - math.cos(phi)), math.sin(phi)])
        # the reference's 1 - cos(phi) loses ~eps to cancellation: error ~ 2 eps l/phi
        np.testing.assert_allclose(T[:3, 3], p, rtol=0,
                                   atol=1e-14 + 2 * np.finfo(float).eps * L / phi)


@given(phi=st.floats(0.0, math.pi), theta=st.floats(-math.pi, math.pi))
@PROPERTY
def test_eq_rho_clarke_modulus_alt_phi_is_tip_orientation(phi, theta):
    """eq:rho_clarke_modulus_alt: phi = |rho_bar|/d is the angle between base and tip tangent, and
    the tip tilts toward theta."""
    T = segment_transform(clarke_from_bending(phi, theta, D), D, L)
    z_tip = T[:3, 2]
    assert math.acos(max(-1.0, min(1.0, z_tip[2]))) == pytest.approx(phi, abs=1e-7)
    if 1e-3 < phi < math.pi - 1e-3:  # at phi = pi the tip tangent has no horizontal part
        np.testing.assert_allclose(z_tip[:2] / np.hypot(*z_tip[:2]),
                                   [math.cos(theta), math.sin(theta)], atol=1e-12)


@pytest.mark.parametrize("theta", [0.0, 0.4, 2.0, -1.3])
def test_sign_convention_by_parallel_curves(theta):
    """sec:virtual_displacement: each joint runs along a parallel curve at d; its length is
    l - rho_i, i.e. positive rho = shortening, and the segment bends toward the largest rho."""
    layout = JointLayout.symmetric(5, D)
    phi = 1.9
    rho_bar = clarke_from_bending(phi, theta, D)
    rho = layout.decode(rho_bar)
    s = np.linspace(0.0, L, 4001)
    frames = segment_transform(rho_bar, D, L, s)
    offsets = np.stack([D * np.cos(layout.psi), D * np.sin(layout.psi), np.zeros(5)], axis=1)
    paths = frames[:, None, :3, 3] + np.einsum("sij,kj->ski", frames[:, :3, :3], offsets)
    lengths = np.linalg.norm(np.diff(paths, axis=0), axis=-1).sum(axis=0)
    np.testing.assert_allclose(lengths, L - rho, rtol=0, atol=1e-9)
    # the tip moves toward the joint with the largest (shortening) value
    i_max = int(np.argmax(rho))
    tip_dir = frames[-1, :2, 3]
    assert tip_dir @ offsets[i_max, :2] > 0


def test_jones_walker_three_tendon_closed_form():
    """Jones & Walker (2006), as given by Webster & Jones (2010) for three tendons at 120 deg:
    kappa = 2 sqrt(l1^2+l2^2+l3^2-l1 l2-l2 l3-l1 l3) / (d (l1+l2+l3)),
    phi_JW = atan2(sqrt(3) (l2 + l3 - 2 l1), 3 (l2 - l3)).
    Their tendon 1 lies on the +y axis (psi offset pi/2 in our frame, numbering counter-clockwise);
    tendon lengths are l_i = l - rho_i."""
    rng = np.random.default_rng(202)
    layout = JointLayout.symmetric(3, D, offset=math.pi / 2)
    for _ in range(50):
        phi = rng.uniform(1e-3, 2 * math.pi)
        theta = rng.uniform(-math.pi, math.pi)
        rho_bar = clarke_from_bending(phi, theta, D)
        l1, l2, l3 = L - layout.decode(rho_bar)
        root = math.sqrt(l1 * l1 + l2 * l2 + l3 * l3 - l1 * l2 - l2 * l3 - l1 * l3)
        kappa_jw = 2 * root / (D * (l1 + l2 + l3))
        phi_jw = math.atan2(math.sqrt(3) * (l2 + l3 - 2 * l1), 3 * (l2 - l3))
        phi_ours, theta_ours = bending(layout.encode([L - l1, L - l2, L - l3]), D)
        assert kappa_jw * L == pytest.approx(float(phi_ours), rel=1e-9)
        assert math.remainder(phi_jw - float(theta_ours), 2 * math.pi) == pytest.approx(
            0.0, abs=1e-9)
        np.testing.assert_allclose(segment_transform(rho_bar, D, L),
                                   webster_jones(kappa_jw, phi_jw, L), atol=1e-9)


@pytest.mark.parametrize("batch", [(), (6,), (2, 3)])
def test_segment_transform_batch_ranks(batch):
    rng = np.random.default_rng(203)
    rb = rng.uniform(-0.03, 0.03, batch + (2,))
    T = segment_transform(rb, D, L)
    assert T.shape == batch + (4, 4)
    looped = np.array([segment_transform(v, D, L) for v in rb.reshape(-1, 2)])
    np.testing.assert_allclose(T.reshape(-1, 4, 4), looped, rtol=0, atol=1e-17)


def test_segment_transform_s_broadcasts_against_batch():
    rng = np.random.default_rng(204)
    rb = rng.uniform(-0.02, 0.02, (3, 2))
    d = np.array([0.01, 0.02, 0.015])
    l = np.array([0.07, 0.05, 0.1])
    s = np.linspace(0, 1, 5)[:, None] * l  # (5, 3)
    T = segment_transform(rb, d, l, s)
    assert T.shape == (5, 3, 4, 4)
    for p in range(5):
        for k in range(3):
            np.testing.assert_allclose(T[p, k], segment_transform(rb[k], d[k], l[k], s[p, k]),
                                       rtol=0, atol=1e-17)
    # s scales the bend: at s the bending angle is (s/l) phi
    phi_k, theta_k = bending(rb[0], d[0])
    sub = segment_transform(rb[0], d[0], l[0], 0.5 * l[0])
    np.testing.assert_allclose(sub, webster_jones(float(phi_k) / l[0], float(theta_k),
                                                  0.5 * l[0]), atol=1e-14)


@pytest.mark.parametrize("kwargs, match", [
    ({"rho_bar": [0.0, 0.0], "d": 0.01, "l": 0.07, "s": 0.08},
     r"s = 0.08 violates the bound s <= l"),
    ({"rho_bar": [0.0, 0.0], "d": 0.01, "l": 0.07, "s": [0.0, -0.01]}, r"s\[1\] = -0.01 violates"),
    ({"rho_bar": [0.0, 0.0], "d": 0.0, "l": 0.07}, r"d = 0.0 violates the bound d > 0.0"),
    ({"rho_bar": [0.0, 0.0], "d": 0.01, "l": -1.0}, r"l = -1.0 violates the bound l > 0.0"),
    ({"rho_bar": [0.0, np.nan], "d": 0.01, "l": 0.07}, r"rho_bar\[1\] = nan is not finite"),
    ({"rho_bar": [0.0, 0.0, 0.0], "d": 0.01, "l": 0.07}, r"rho_bar has shape \(3,\)"),
])
def test_segment_transform_rejects_invalid_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        segment_transform(**kwargs)


# ---------------------------------------------------------------- backbone and CRVisToolkit


def test_backbone_frames_compose_segments():
    rng = np.random.default_rng(205)
    K, P = 4, 7
    rb = rng.uniform(-0.02, 0.02, (K, 2))
    d = np.array([0.01, 0.012, 0.009, 0.01])
    l = np.array([0.07, 0.06, 0.05, 0.08])
    frames = backbone(rb, d, l, points=P)
    assert frames.shape == (K * P, 4, 4)
    np.testing.assert_array_equal(frames[0], np.eye(4))  # first frame of segment 0: the base
    tip = np.eye(4)
    for k in range(K):
        seg = frames[k * P:(k + 1) * P]
        np.testing.assert_allclose(seg[0], tip, rtol=0, atol=1e-17)  # first == previous tip
        for j, frac in enumerate(np.linspace(0, 1, P)):
            expected = tip @ segment_transform(rb[k], d[k], l[k], frac * l[k])
            np.testing.assert_allclose(seg[j], expected, rtol=0, atol=1e-16)
        tip = tip @ segment_transform(rb[k], d[k], l[k])
        np.testing.assert_allclose(seg[-1], tip, rtol=0, atol=1e-16)  # last at full length
    # arc length of the drawn backbone approaches the total length
    dense = backbone(rb, d, l, points=2000)
    seg_len = np.linalg.norm(np.diff(dense[:, :3, 3], axis=0), axis=-1).sum()
    assert seg_len == pytest.approx(l.sum(), rel=1e-6)


def test_backbone_batch_and_scalar_parameters():
    rng = np.random.default_rng(206)
    rb = rng.uniform(-0.02, 0.02, (3, 2, 2))  # batch of 3 robots with 2 segments
    frames = backbone(rb, D, L, points=4)
    assert frames.shape == (3, 8, 4, 4)
    for b in range(3):
        np.testing.assert_allclose(frames[b], backbone(rb[b], D, L, points=4), rtol=0,
                                   atol=1e-17)
    assert backbone(rb[0, :1], D, L).shape == (20, 4, 4)  # default points, K = 1


@pytest.mark.parametrize("args, kwargs, match", [
    (([0.0, 0.0], 0.01, 0.07), {}, r"rho_bars has shape \(2,\); expected \(\.\.\., K, 2\)"),
    ((np.zeros((2, 2)), 0.01, 0.07), {"points": 1}, r"points = 1; bound: an int >= 2"),
    ((np.zeros((2, 2)), [0.01, 0.01, 0.01], 0.07), {}, r"d has shape \(3,\)"),
    ((np.zeros((2, 2)), 0.01, [0.07, -0.07]), {}, r"l\[1\] = -0.07 violates"),
])
def test_backbone_rejects_invalid_input(args, kwargs, match):
    with pytest.raises(ValueError, match=match):
        backbone(*args, **kwargs)


def test_to_crvis_column_major():
    rng = np.random.default_rng(207)
    frames = backbone(rng.uniform(-0.02, 0.02, (2, 2)), D, L, points=5)
    g = to_crvis(frames)
    assert g.shape == (10, 16)
    for i in range(10):
        np.testing.assert_array_equal(g[i].reshape(4, 4, order="F"), frames[i])
    np.testing.assert_array_equal(g[:, 12:15], frames[:, :3, 3])  # positions (MATLAB 13:15)
    np.testing.assert_array_equal(g[:, [3, 7, 11, 15]], np.tile([0, 0, 0, 1], (10, 1)))
    assert to_crvis(frames.reshape(2, 5, 4, 4)).shape == (10, 16)
    with pytest.raises(ValueError, match=r"frames has shape \(3, 3\)"):
        to_crvis(np.eye(3))
    bad = frames.copy()
    bad[2, 1, 1] = np.inf
    with pytest.raises(ValueError, match=r"frames\[2, 1, 1\] = inf"):
        to_crvis(bad)
