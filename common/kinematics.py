"""Arc parameters and constant-curvature kinematics from Clarke coordinates.

Frames: each segment's base frame has z along the centre line (tangent) and x toward the joint at
``psi = 0``. The segment bends in the plane at angle ``theta = arg(rho_bar)`` from x, toward the
joint with the largest (shortening-positive) joint value, by the bending angle
``phi = |rho_bar| / d`` (the tip orientation relative to the base). Frames are torsion-free:
``R = Rz(theta) Ry(phi) Rz(-theta)``.

Names follow the paper, **not** Webster & Jones (2010): here ``theta`` is the bending-plane angle
and ``phi`` the bending angle (``phi = l * kappa``); Webster & Jones call the bending-plane angle
phi.
Array rule: see :mod:`common.clarke`.
"""

from __future__ import annotations

import numpy as np

from .clarke import _raise_nonfinite, _shape_error, validate_clarke, validate_scalar

__all__ = ["bending", "clarke_from_bending", "segment_transform", "backbone", "to_crvis"]

_INV_PI = 1.0 / np.pi
_INV_TWO_PI = 0.5 / np.pi


def bending(rho_bar, d):
    """Bending angle and bending-plane angle from Clarke coordinates.

    Implements eqs. ``eq:rho_clarke_modulus_alt`` (``|rho_bar| = d phi``; with constant
    curvature ``eq:rho_clarke_modulus``, ``|rho_bar| = d l kappa``) and ``eq:rho_clarke_argument``
    (``arg rho_bar = theta``).

    Parameters
    ----------
    rho_bar : array_like, shape (..., 2)
        Clarke coordinates ``[rho_Re, rho_Im]`` in m.
    d : float or array_like, shape broadcastable to (...,)
        Joint distance (the layout's ``d_ref``) in m, > 0.

    Returns
    -------
    phi : numpy.ndarray, shape (...,)
        Bending angle (tip orientation) in rad, >= 0. Curvature is ``kappa = phi / l``.
    theta : numpy.ndarray, shape (...,)
        Bending-plane angle in rad, in (-pi, pi]; 0 for the straight configuration.

    Examples
    --------
    >>> phi, theta = bending([0.0, 0.01], 0.01)
    >>> round(float(phi), 12), round(float(theta), 12)
    (1.0, 1.570796326795)
    """
    rb = validate_clarke(rho_bar)
    d = validate_scalar("d", d, minimum=0.0, strict=True)
    re, im = rb[..., 0], rb[..., 1]
    return np.hypot(re, im) / d, np.arctan2(im, re)


def clarke_from_bending(phi, theta, d):
    """Clarke coordinates from bending angle and bending-plane angle.

    Implements eq. ``eq:relation_to_arc`` with ``phi = l kappa``:
    ``rho_bar = d * phi * [cos theta, sin theta]``.

    Parameters
    ----------
    phi : array_like, shape (...)
        Bending angle in rad (negative values flip the bending plane by pi).
    theta : array_like, shape broadcastable with phi
        Bending-plane angle in rad.
    d : float or array_like, broadcastable
        Joint distance (``d_ref``) in m, > 0.

    Returns
    -------
    numpy.ndarray, shape (..., 2)
        ``[rho_Re, rho_Im]`` in m.

    Examples
    --------
    >>> clarke_from_bending(1.0, 0.0, 0.01).round(12).tolist()
    [0.01, 0.0]
    """
    phi = validate_scalar("phi", phi)
    theta = validate_scalar("theta", theta)
    d = validate_scalar("d", d, minimum=0.0, strict=True)
    r = d * phi
    return np.stack(np.broadcast_arrays(r * np.cos(theta), r * np.sin(theta)), axis=-1)


def segment_transform(rho_bar, d, l, s=None):
    """Constant-curvature, torsion-free frame of one segment at arc length s.

    Branchless closed form (clarke_math.md section 6, robot-independent mapping), smooth through the
    straight configuration and valid for any bending angle (also beyond pi). With
    ``a = rho_Re/d``, ``b = rho_Im/d`` (scaled by ``s/l``), ``phi = hypot(a, b)``,
    ``sc = sin(phi)/phi`` and ``cc = (1 - cos phi)/phi^2`` (``np.sinc``, both even and smooth)::

        R = [[1 - cc a^2, -cc a b, sc a], [-cc a b, 1 - cc b^2, sc b], [-sc a, -sc b, cos phi]]
        p = s * [cc a, cc b, sc]

    i.e. ``Rz(theta) Ry(phi) Rz(-theta)`` and ``p = (s/phi) [cos theta (1 - cos phi),
    sin theta (1 - cos phi), sin phi]`` with ``phi = (s/l) |rho_bar|/d`` (eqs.
    ``eq:relation_to_arc``, ``eq:rho_clarke_modulus_alt``, ``eq:rho_clarke_argument``).

    Parameters
    ----------
    rho_bar : array_like, shape (..., 2)
        Clarke coordinates ``[rho_Re, rho_Im]`` in m.
    d : float or array_like, broadcastable to (...,)
        Joint distance (``d_ref``) in m, > 0.
    l : float or array_like, broadcastable to (...,)
        Segment length in m, > 0.
    s : float or array_like, optional
        Arc length(s) in m, ``0 <= s <= l``; broadcasts against the batch (e.g. shape (P, 1) with
        rho_bar (K, 2) gives (P, K, 4, 4)). Default: ``l`` (the tip).

    Returns
    -------
    numpy.ndarray, shape (broadcast(...), 4, 4)
        Homogeneous transform from the segment base to the frame at s (position in m).

    Examples
    --------
    >>> segment_transform([0.0, 0.0], 0.01, 0.07)[:3, 3].tolist()   # straight: T = [I, (0, 0, l)]
    [0.0, 0.0, 0.07]
    >>> T = segment_transform([np.pi * 0.01, 0.0], 0.01, 0.07)   # half circle in the x-z plane
    >>> T[:3, 3].round(9).tolist()
    [0.044563384, 0.0, 0.0]
    """
    rb = validate_clarke(rho_bar)
    d = validate_scalar("d", d, minimum=0.0, strict=True)
    l = validate_scalar("l", l, minimum=0.0, strict=True)
    a = rb[..., 0] / d
    b = rb[..., 1] / d
    if s is None:
        length = l
    else:
        length = validate_scalar("s", s, minimum=0.0)
        over = length > l
        if np.any(over):
            s_b, l_b = np.broadcast_arrays(length, l)
            idx = tuple(int(i) for i in np.argwhere(np.broadcast_to(over, s_b.shape))[0])
            raise ValueError(f"s{list(idx) if idx else ''} = {float(s_b[idx])!r} violates the "
                             f"bound s <= l = {float(l_b[idx])!r}")
        frac = length / l
        a = a * frac
        b = b * frac
    a, b, length = np.broadcast_arrays(a, b, length)
    phi = np.hypot(a, b)
    sc = np.sinc(phi * _INV_PI)
    half = np.sinc(phi * _INV_TWO_PI)
    cc = 0.5 * half * half
    cca, ccb = cc * a, cc * b
    sca, scb = sc * a, sc * b
    out = np.empty(a.shape + (4, 4))
    out[..., 0, 0] = 1.0 - cca * a
    out[..., 0, 1] = -cca * b
    out[..., 0, 2] = sca
    out[..., 1, 0] = -cca * b
    out[..., 1, 1] = 1.0 - ccb * b
    out[..., 1, 2] = scb
    out[..., 2, 0] = -sca
    out[..., 2, 1] = -scb
    out[..., 2, 2] = np.cos(phi)
    out[..., 0, 3] = length * cca
    out[..., 1, 3] = length * ccb
    out[..., 2, 3] = length * sc
    out[..., 3, :3] = 0.0
    out[..., 3, 3] = 1.0
    return out


def backbone(rho_bars, d, l, points: int = 20):
    """Frames along a K-segment robot, in the robot base frame.

    Segment k's Clarke coordinates are expressed in the tip frame of segment k-1 (the paper treats
    segments independently; they compose as ``T = T_1 T_2 ... T_K``). Each segment contributes
    ``points`` frames at arc lengths ``linspace(0, l_k, points)``: its first frame equals the
    previous segment's tip frame (the identity for k = 0), its last frame is its tip.

    Parameters
    ----------
    rho_bars : array_like, shape (..., K, 2)
        Clarke coordinates ``[rho_Re, rho_Im]`` of the K segments, base first, in m.
    d : float or array_like, shape (K,)
        Joint distance (``d_ref``) per segment in m, > 0.
    l : float or array_like, shape (K,)
        Segment lengths in m, > 0.
    points : int
        Frames per segment, >= 2.

    Returns
    -------
    numpy.ndarray, shape (..., K*points, 4, 4)
        Homogeneous transforms, segment-major (segment 0's frames first).

    Examples
    --------
    >>> frames = backbone(np.zeros((2, 2)), 0.01, 0.07, points=3)
    >>> frames.shape, frames[:, 2, 3].round(9).tolist()
    ((6, 4, 4), [0.0, 0.035, 0.07, 0.07, 0.105, 0.14])
    """
    rb = validate_clarke(rho_bars, "rho_bars")
    if rb.ndim < 2 or rb.shape[-2] < 1:
        raise _shape_error("rho_bars", rb, "(..., K, 2) with K >= 1 segments")
    if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or points < 2:
        raise ValueError(f"points = {points!r}; bound: an int >= 2")
    k_seg = rb.shape[-2]
    d_k = validate_scalar("d", d, minimum=0.0, strict=True)
    l_k = validate_scalar("l", l, minimum=0.0, strict=True)
    for name, value in (("d", d_k), ("l", l_k)):
        if value.shape not in ((), (k_seg,)):
            raise ValueError(f"{name} has shape {value.shape}; expected a scalar or ({k_seg},) "
                             f"(one per segment)")
    d_k = np.broadcast_to(d_k, (k_seg,))
    l_k = np.broadcast_to(l_k, (k_seg,))
    frac = np.linspace(0.0, 1.0, points)
    frac[-1] = 1.0
    s = frac[:, None] * l_k  # (P, K); s[-1] == l_k exactly
    local = segment_transform(rb[..., None, :, :], d_k, l_k, s)  # (..., P, K, 4, 4)
    local = np.moveaxis(local, -4, -3)  # (..., K, P, 4, 4)
    base = np.broadcast_to(np.eye(4), local.shape[:-4] + (4, 4)).copy()
    world = np.empty_like(local)
    for k in range(k_seg):
        world[..., k, :, :, :] = base[..., None, :, :] @ local[..., k, :, :, :]
        base = world[..., k, -1, :, :]
    return world.reshape(local.shape[:-4] + (k_seg * points, 4, 4))


def to_crvis(frames):
    """Flatten frames to the CRVisToolkit ``g`` format.

    CRVisToolkit (``draw_tdcr``) takes an (N, 16) matrix whose rows are 4x4 transforms stored
    column-wise (MATLAB ``reshape(T, 1, 16)``), so ``g[:, 12:15]`` are the positions.

    Parameters
    ----------
    frames : array_like, shape (..., 4, 4)
        Homogeneous transforms (m).

    Returns
    -------
    numpy.ndarray, shape (N, 16)
        N = product of the leading axes; column-major flattened frames.

    Examples
    --------
    >>> g = to_crvis(segment_transform([0.0, 0.0], 0.01, 0.07))
    >>> g.shape, g[0, 12:16].round(9).tolist()
    ((1, 16), [0.0, 0.0, 0.07, 1.0])
    """
    f = np.asarray(frames, dtype=np.float64)
    if f.shape[-2:] != (4, 4):
        raise _shape_error("frames", f, "(..., 4, 4)")
    if not np.isfinite(f).all():
        _raise_nonfinite("frames", f)
    return np.ascontiguousarray(np.swapaxes(f.reshape(-1, 4, 4), -1, -2)).reshape(-1, 16)
