"""Clarke transform: joint layouts, encoder and decoder, transcoding between robot designs.

Array rule (for the whole of :mod:`common`): the last axis holds one object. Joint values are
``(..., n)`` arrays ``[rho_1, ..., rho_n]`` in metres, Clarke coordinates are ``(..., 2)`` arrays
``[rho_Re, rho_Im]`` in metres (paper eq. ``eq:rho_clarke``). Leading axes are batch axes and broadcast. Every function returns
new float64 arrays and raises :class:`ValueError` on invalid input; the message names the
quantity, the index, the value and the bound.

Conventions (``docs/clarke_math.md`` section 1, stated again in the README):

* A positive joint value is a **shortening** of the joint; the segment bends toward the joint with
  the largest ``rho`` (toward the bending-plane angle ``theta = arg(rho_bar)``).
* Paper default joint angles ``psi_i = 2*pi*(i - 1)/n`` (eq. ``eq:psi``), joint 1 on the x axis,
  numbered counter-clockwise about z. Any offset or numbering direction of an equally spaced layout
  gives the same formulas.
* The encoder of a symmetric layout carries the factor ``2/n`` (eq. ``eq:MP``); the decoder has none
  (eq. ``eq:MP_inverse``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "ON_MANIFOLD_TOL_M",
    "LAYOUT_RANK_TOL",
    "SYMMETRY_TOL",
    "JointLayout",
    "transcode",
    "residual",
    "validate_joints",
    "validate_clarke",
    "validate_scalar",
]

#: Distance from the manifold (m, Euclidean norm of the joint-space residual) below which a joint
#: vector counts as lying on the manifold. Decoded vectors are on it to ~1e-17 m; services reject
#: external joint vectors whose :func:`residual` exceeds this.
ON_MANIFOLD_TOL_M = 1e-9

#: Smallest admissible ratio sigma_min/sigma_max of the layout matrix A (rows
#: ``[d_i cos psi_i, d_i sin psi_i]``); below it the layout counts as rank-deficient (rank(A) < 2).
LAYOUT_RANK_TOL = 1e-9

#: Relative tolerance (of 2*pi/n for the spacing, of d for the distances) used to recognise a
#: symmetric layout, for which the paper's exact matrices are used.
SYMMETRY_TOL = 1e-12

_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------------------------------
# validation (one error type: ValueError; message = quantity, index, value, bound)


def _raise_nonfinite(name: str, x: np.ndarray) -> None:
    """Raise the ValueError for the first non-finite entry of ``x`` (slow path only)."""
    x = np.asarray(x)
    if x.ndim == 0:
        if not np.isfinite(x):
            raise ValueError(f"{name} = {float(x)!r} is not finite (bound: a finite float)")
        return
    bad = np.argwhere(~np.isfinite(x))
    if bad.size == 0:  # finite after all (an overflow in the fast check): nothing to report
        return
    index = tuple(int(i) for i in bad[0])
    raise ValueError(
        f"{name}[{', '.join(map(str, index))}] = {float(x[index])!r} is not finite "
        f"(bound: a finite float)"
    )


def _check_finite(name: str, x: np.ndarray) -> None:
    """Cheap finiteness check: one dot product for vectors, one ufunc otherwise."""
    if x.ndim == 1:
        if not math.isfinite(x.dot(x)):
            _raise_nonfinite(name, x)
    elif not np.isfinite(x).all():
        _raise_nonfinite(name, x)


def _shape_error(name: str, x: np.ndarray, expected: str) -> ValueError:
    return ValueError(f"{name} has shape {x.shape}; expected {expected}")


def validate_joints(rho, n: int, name: str = "rho") -> np.ndarray:
    """Validate joint values and return them as a float64 array.

    Parameters
    ----------
    rho : array_like, shape (..., n)
        Joint values in metres, ``[rho_1, ..., rho_n]``.
    n : int
        Expected number of joints (length of the last axis).
    name : str
        Quantity name used in the error message.

    Returns
    -------
    numpy.ndarray, shape (..., n), float64

    Raises
    ------
    ValueError
        Wrong last-axis length, rank 0 input, or a NaN/inf entry (index and value in the message).

    Examples
    --------
    >>> validate_joints([0.0, 1e-3, -1e-3], 3).shape
    (3,)
    """
    x = np.asarray(rho, dtype=np.float64)
    if x.shape[-1:] != (n,):
        raise _shape_error(name, x, f"(..., {n}) (last axis = the n = {n} joints)")
    _check_finite(name, x)
    return x


def validate_clarke(rho_bar, name: str = "rho_bar") -> np.ndarray:
    """Validate Clarke coordinates and return them as a float64 array.

    Parameters
    ----------
    rho_bar : array_like, shape (..., 2)
        Clarke coordinates ``[rho_Re, rho_Im]`` in metres.
    name : str
        Quantity name used in the error message.

    Returns
    -------
    numpy.ndarray, shape (..., 2), float64

    Raises
    ------
    ValueError
        Last axis not of length 2, or a NaN/inf entry.

    Examples
    --------
    >>> validate_clarke([1e-3, 0.0]).tolist()
    [0.001, 0.0]
    """
    x = np.asarray(rho_bar, dtype=np.float64)
    if x.shape[-1:] != (2,):
        raise _shape_error(name, x, "(..., 2) (last axis = [re, im])")
    _check_finite(name, x)
    return x


def validate_scalar(name: str, value, minimum: float | None = None, strict: bool = False,
                    maximum: float | None = None) -> np.ndarray:
    """Validate a finite (array of) scalar(s) against optional bounds; return float64.

    Parameters
    ----------
    name : str
        Quantity name used in the error message (e.g. ``"v_max"``).
    value : array_like, any shape
        The value(s); broadcasting is left to the caller.
    minimum : float, optional
        Lower bound; ``value >= minimum`` (``> minimum`` if ``strict``).
    strict : bool
        Whether the lower bound is exclusive.
    maximum : float, optional
        Inclusive upper bound.

    Returns
    -------
    numpy.ndarray, float64 (0-d for a scalar input)

    Raises
    ------
    ValueError
        NaN/inf or a bound violated; the message gives the index, the value and the bound.

    Examples
    --------
    >>> float(validate_scalar("v_max", 0.01, minimum=0.0, strict=True))
    0.01
    """
    x = np.asarray(value, dtype=np.float64)
    if not np.isfinite(x).all():
        _raise_nonfinite(name, x)
    if minimum is not None:
        bad = (x <= minimum) if strict else (x < minimum)
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0]) if x.ndim else ()
            where = f"[{', '.join(map(str, idx))}]" if idx else ""
            op = ">" if strict else ">="
            raise ValueError(f"{name}{where} = {float(x[idx])!r} violates the bound "
                             f"{name} {op} {minimum!r}")
    if maximum is not None:
        bad = x > maximum
        if bad.any():
            idx = tuple(int(i) for i in np.argwhere(bad)[0]) if x.ndim else ()
            where = f"[{', '.join(map(str, idx))}]" if idx else ""
            raise ValueError(f"{name}{where} = {float(x[idx])!r} violates the bound "
                             f"{name} <= {maximum!r}")
    return x


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _equally_spaced(psi: np.ndarray) -> bool:
    """True if the set {psi_i mod 2 pi} is equally spaced (any offset, any numbering order)."""
    n = psi.size
    step = _TWO_PI / n
    ang = np.sort(np.mod(psi, _TWO_PI))
    gaps = np.diff(np.concatenate([ang, ang[:1] + _TWO_PI]))
    return bool(np.all(np.abs(gaps - step) <= SYMMETRY_TOL * step * n))


# --------------------------------------------------------------------------------------------------
# layouts


class JointLayout:
    """Locations of the n joints of one segment in its cross-section, with encoder and decoder.

    Joint i sits at polar coordinates ``(d_i, psi_i)`` in the segment's base frame (x axis at
    ``psi = 0``, angles counter-clockwise about z). For a symmetric layout (equally spaced angles,
    equal distances) the matrices are exactly the paper's eqs. ``eq:MP`` and ``eq:MP_inverse``;
    for an arbitrary layout they are the generalised transform of clarke_math.md section 3
    (companion paper arXiv 2412.16401)::

        A       = [d_i cos psi_i, d_i sin psi_i]   (n x 2)
        decoder = M_P^-1 = A / d_ref               (n x 2)
        encoder = M_P    = d_ref (A^T A)^-1 A^T    (2 x n, the pseudo-inverse)

    so that ``rho_bar = d_ref * phi * [cos theta, sin theta]`` for every layout.

    Parameters
    ----------
    psi : array_like, shape (n,)
        Joint angles in rad, n >= 3. Any real values (taken mod 2 pi).
    d : float or array_like, shape (n,)
        Joint distances from the centre line in m, > 0; a scalar is broadcast to all joints.
    d_ref : float, optional
        Reference distance in m (> 0) that scales the latent: ``|rho_bar| = d_ref * phi``.
        Default: ``d`` for a layout with equal distances (so symmetric layouts reproduce the paper
        exactly), and the **mean of the d_i** for layouts with unequal distances.

    Attributes
    ----------
    n : int
        Number of joints.
    psi : numpy.ndarray, shape (n,)
        Joint angles (rad), read-only.
    d : numpy.ndarray, shape (n,)
        Joint distances (m), read-only.
    d_ref : float
        Reference distance (m).
    encoder : numpy.ndarray, shape (2, n)
        ``M_P``, maps joint values to ``[re, im]``.
    decoder : numpy.ndarray, shape (n, 2)
        ``M_P^-1``, maps ``[re, im]`` to joint values; ``encoder @ decoder = I_2``.
    is_symmetric : bool
        Equally spaced angles (any offset, any numbering order) and equal distances.
    decoder_norm : float
        Spectral norm of the decoder, ``sqrt(n/2) * d / d_ref`` for symmetric layouts. It bounds
        ``||decoder x||_inf <= ||decoder x||_2 <= decoder_norm * ||x||_2`` and is what the
        generalised manifold limits of :func:`common.trajectory.manifold_limits` use.
    condition_number : float
        ``sigma_max / sigma_min`` of ``A``; 1 for symmetric layouts.

    Raises
    ------
    ValueError
        ``psi`` not 1-D, n < 3, NaN/inf, ``d`` or ``d_ref`` not > 0, ``d`` not broadcastable to
        (n,), or a rank-deficient layout (``sigma_min/sigma_max < LAYOUT_RANK_TOL``).

    Examples
    --------
    >>> layout = JointLayout.symmetric(4, 0.01)
    >>> np.round(layout.encoder, 12).tolist()
    [[0.5, 0.0, -0.5, -0.0], [0.0, 0.5, 0.0, -0.5]]
    >>> rho = layout.decode([0.001, 0.0])
    >>> np.round(rho, 12).tolist()
    [0.001, 0.0, -0.001, -0.0]
    >>> layout.encode(rho).round(12).tolist()
    [0.001, 0.0]
    """

    __slots__ = ("n", "psi", "d", "d_ref", "encoder", "decoder", "is_symmetric", "decoder_norm",
                 "condition_number", "_encoder_T", "_decoder_T", "_decoder_rows", "_encoder_cols",
                 "_n_shape")

    def __init__(self, psi, d, d_ref=None):
        psi = np.asarray(psi, dtype=np.float64)
        if psi.ndim != 1:
            raise ValueError(f"psi has shape {psi.shape}; expected (n,) with n >= 3")
        n = psi.size
        if n < 3:
            raise ValueError(f"psi has n = {n} joints; bound: n >= 3")
        if not np.isfinite(psi).all():
            _raise_nonfinite("psi", psi)
        d_arr = np.asarray(d, dtype=np.float64)
        try:
            d_arr = np.broadcast_to(d_arr, (n,)).astype(np.float64)
        except ValueError:
            raise ValueError(f"d has shape {np.shape(d)}; expected a scalar or ({n},)") from None
        validate_scalar("d", d_arr, minimum=0.0, strict=True)
        equal_d = bool(np.all(np.abs(d_arr - d_arr[0]) <= SYMMETRY_TOL * d_arr[0]))
        if d_ref is None:
            d_ref = float(d_arr[0]) if equal_d else float(np.mean(d_arr))
        else:
            d_ref = float(validate_scalar("d_ref", d_ref, minimum=0.0, strict=True))

        cos_psi, sin_psi = np.cos(psi), np.sin(psi)
        a = np.stack([d_arr * cos_psi, d_arr * sin_psi], axis=1)  # (n, 2)
        sv = np.linalg.svd(a, compute_uv=False)
        ratio = sv[1] / sv[0]
        if not ratio >= LAYOUT_RANK_TOL:
            raise ValueError(
                f"layout is rank-deficient: sigma_min/sigma_max of A = {ratio!r} "
                f"(bound: >= LAYOUT_RANK_TOL = {LAYOUT_RANK_TOL!r}); the joints must not all lie "
                f"on one line through the centre")
        symmetric = equal_d and _equally_spaced(psi)

        if symmetric:
            scale = float(d_arr[0]) / d_ref  # exactly 1.0 for the default d_ref
            decoder = np.stack([cos_psi, sin_psi], axis=1) * scale  # eq:MP_inverse
            encoder = (2.0 / n) * np.stack([cos_psi, sin_psi], axis=0) / scale  # eq:MP
            decoder_norm = math.sqrt(n / 2.0) * scale
            cond = 1.0
        else:
            decoder = a / d_ref
            encoder = d_ref * np.linalg.solve(a.T @ a, a.T)
            decoder_norm = float(sv[0]) / d_ref
            cond = float(sv[0] / sv[1])

        self.n = n
        self.psi = _readonly(psi)
        self.d = _readonly(d_arr)
        self.d_ref = d_ref
        self.encoder = _readonly(encoder)
        self.decoder = _readonly(decoder)
        self.is_symmetric = symmetric
        self.decoder_norm = float(decoder_norm)
        self.condition_number = cond
        self._encoder_T = _readonly(encoder.T)
        self._decoder_T = _readonly(decoder.T)
        self._decoder_rows = tuple(map(tuple, decoder.tolist()))  # (d_i0, d_i1) per joint, for decode_one
        self._encoder_cols = tuple(map(tuple, encoder.T.tolist()))  # (e_0i, e_1i) per joint, for residual_one
        self._n_shape = (n,)

    @classmethod
    def symmetric(cls, n: int, d: float, offset: float = 0.0) -> "JointLayout":
        """Equally spaced layout ``psi_i = offset + 2*pi*(i - 1)/n`` (paper eq. ``eq:psi``).

        Parameters
        ----------
        n : int
            Number of joints, >= 3.
        d : float
            Distance of every joint from the centre line, m, > 0.
        offset : float
            Angle of joint 1 in rad (0: joint 1 on the x axis, the paper's default).

        Returns
        -------
        JointLayout
            With ``is_symmetric`` True and ``d_ref = d``.

        Examples
        --------
        >>> JointLayout.symmetric(3, 0.01).psi.round(6).tolist()
        [0.0, 2.094395, 4.18879]
        """
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)):
            raise ValueError(f"n = {n!r} must be an int (bound: n >= 3)")
        if n < 3:
            raise ValueError(f"n = {n} joints; bound: n >= 3")
        if np.ndim(d) != 0 or np.ndim(offset) != 0:
            raise ValueError(f"d (shape {np.shape(d)}) and offset (shape {np.shape(offset)}) "
                             f"must be scalars for a symmetric layout")
        offset = float(validate_scalar("offset", offset))
        psi = offset + _TWO_PI * np.arange(n) / n
        return cls(psi, float(validate_scalar("d", d, minimum=0.0, strict=True)))

    def __repr__(self) -> str:
        kind = "symmetric" if self.is_symmetric else "arbitrary"
        return (f"JointLayout(n={self.n}, {kind}, psi={np.round(self.psi, 6).tolist()}, "
                f"d={np.round(self.d, 9).tolist()}, d_ref={self.d_ref!r})")

    def encode(self, rho) -> np.ndarray:
        """Joint values to Clarke coordinates, ``rho_bar = M_P rho`` (eq. ``eq:forward``).

        Off-manifold input is projected in the least-squares sense (the encoder is the
        pseudo-inverse of the decoder).

        Parameters
        ----------
        rho : array_like, shape (..., n)
            Joint values in m, ``[rho_1, ..., rho_n]`` (positive = shortening).

        Returns
        -------
        numpy.ndarray, shape (..., 2)
            Clarke coordinates ``[rho_Re, rho_Im]`` in m.

        Raises
        ------
        ValueError
            Last axis not n, or NaN/inf.
        """
        x = np.asarray(rho, dtype=np.float64)
        if x.shape[-1:] != self._n_shape:
            raise _shape_error("rho", x, f"(..., {self.n}) (last axis = the n = {self.n} joints)")
        _check_finite("rho", x)
        return x.dot(self._encoder_T)

    def decode(self, rho_bar) -> np.ndarray:
        """Clarke coordinates to joint values, ``rho = M_P^-1 rho_bar``.

        Paper eqs. ``eq:inverse`` and ``eq:rho``. Every output lies on the manifold (for
        symmetric layouts it satisfies ``eq:sum_rho``).

        Parameters
        ----------
        rho_bar : array_like, shape (..., 2)
            Clarke coordinates ``[rho_Re, rho_Im]`` in m.

        Returns
        -------
        numpy.ndarray, shape (..., n)
            Joint values in m; ``rho_i = (d_i/d_ref) (rho_Re cos psi_i + rho_Im sin psi_i)``.

        Raises
        ------
        ValueError
            Last axis not 2, or NaN/inf.
        """
        x = np.asarray(rho_bar, dtype=np.float64)
        if x.shape[-1:] != (2,):
            raise _shape_error("rho_bar", x, "(..., 2) (last axis = [re, im])")
        _check_finite("rho_bar", x)
        return x.dot(self._decoder_T)

    def project(self, rho) -> np.ndarray:
        """Least-squares projection of joint values onto the manifold, ``decode(encode(rho))``.

        Parameters
        ----------
        rho : array_like, shape (..., n)
            Joint values in m (possibly noisy / off the manifold).

        Returns
        -------
        numpy.ndarray, shape (..., n)
            The closest on-manifold joint vector (orthogonal projection onto range(A)).
        """
        return self.encode(rho).dot(self._decoder_T)

    def encode_one(self, rho: Sequence[float]) -> tuple[tuple[float, float], float]:
        """One joint vector to Clarke coordinates and its distance from the manifold (the per-tick
        path of a service, without the checks: ``rho`` holds the n joint values (m) as Python
        floats, validated as finite by the caller, e.g. a decoded message's ``q``).

        Returns ``(encode(rho), residual(rho))``: the Clarke coordinates as a float pair (m,
        bit-identical to :meth:`encode`: the same numpy product) and the Euclidean distance from
        the manifold (m, equal to :func:`residual` up to rounding), summed on Python floats over
        the decoded vector of :meth:`decode_one`. One numpy product instead of four calls: on
        the chain's 2-vectors each numpy call costs more than the arithmetic it does.
        """
        x, y = np.array(rho).dot(self._encoder_T).tolist()
        return (x, y), self._off_manifold(rho, x, y)

    def residual_one(self, rho: Sequence[float]) -> float:
        """:func:`residual` of one joint vector given as Python floats (validated as finite by the
        caller), without numpy: the check of the sim's every command, whose Clarke coordinates
        nobody needs. The projection is summed on Python floats, so the distance (m) equals
        :func:`residual`'s up to rounding (not to the bit)."""
        x = y = 0.0
        for q, (a, b) in zip(rho, self._encoder_cols):
            x += q * a
            y += q * b
        return self._off_manifold(rho, x, y)

    def _off_manifold(self, rho: Sequence[float], x: float, y: float) -> float:
        """``|rho - decode((x, y))|`` (m) on Python floats, for the Clarke coordinates (x, y) of rho."""
        off2 = 0.0
        for q, (a, b) in zip(rho, self._decoder_rows):
            e = q - (x * a + y * b)
            off2 += e * e
        return math.sqrt(off2)

    def decode_one(self, rho_bar: tuple[float, float]) -> tuple[float, ...]:
        """:meth:`decode` of one Clarke float pair (m) known to be finite, without the checks (a
        service's per-tick path): the n joint values (m) as Python floats, ``re d_i0 + im d_i1``
        per decoder row. Equal to :meth:`decode` up to the rounding of that two-term sum (the same
        to the bit where numpy's product does not fuse the multiply-add, as on this project's
        x86-64 hosts)."""
        x, y = rho_bar
        return tuple([x * a + y * b for a, b in self._decoder_rows])

    def residual(self, rho) -> np.ndarray:
        """Distance of joint values from the manifold in m; see :func:`residual`."""
        x = validate_joints(rho, self.n)
        return np.linalg.norm(x - x.dot(self._encoder_T).dot(self._decoder_T), axis=-1)


def residual(rho, layout: JointLayout) -> np.ndarray:
    """Euclidean distance of joint values from the layout's manifold.

    ``||rho - M_P^-1 M_P rho||_2``: zero (to rounding) exactly for vectors that some Clarke
    coordinates decode to. For a symmetric layout with n = 3 this is ``|sum_i rho_i| / sqrt(3)``,
    the displacement constraint ``eq:sum_rho``; for n >= 4 the manifold is stricter than
    ``sum = 0``. Compare against :data:`ON_MANIFOLD_TOL_M`.

    Parameters
    ----------
    rho : array_like, shape (..., n)
        Joint values in m.
    layout : JointLayout
        The segment's layout (n joints).

    Returns
    -------
    numpy.ndarray, shape (...,)
        Residual in m (0-d for a single vector).

    Examples
    --------
    >>> layout = JointLayout.symmetric(3, 0.01)
    >>> round(float(residual([1e-3, 1e-3, 1e-3], layout)) * 1e3, 9)   # |sum|/sqrt(3), in mm
    1.732050808
    """
    if not isinstance(layout, JointLayout):
        raise ValueError(f"layout is a {type(layout).__name__}; expected a JointLayout")
    return layout.residual(rho)


def transcode(rho_a, layout_a: JointLayout, layout_b: JointLayout) -> np.ndarray:
    """Encoder-decoder architecture: joint values of robot A to joint values of robot B.

    Implements eq. ``eq:encoder-decoder``, ``rho_B = M_P,B^-1 M_P,A rho_A``, with the latent
    rescaled by ``d_ref,B / d_ref,A`` so that the bending angle phi and the bending-plane angle
    theta are preserved when the designs have different joint distances (clarke_math.md section 4)::

        rho_B = M_P,B^-1 (d_ref,B / d_ref,A) M_P,A rho_A

    For equal ``d_ref`` this is exactly the paper's formula. Lossless on the manifold; off-manifold
    input is projected first (least squares). The same rescaling turns robot-A Clarke coordinates
    into robot-B Clarke coordinates: ``layout_a.encode(rho_a) * layout_b.d_ref / layout_a.d_ref``.

    Parameters
    ----------
    rho_a : array_like, shape (..., n_a)
        Joint values of robot A in m.
    layout_a, layout_b : JointLayout
        Layouts of robot A (n_a joints) and robot B (n_b joints).

    Returns
    -------
    numpy.ndarray, shape (..., n_b)
        Joint values of robot B in m, on B's manifold.

    Examples
    --------
    >>> a, b = JointLayout.symmetric(3, 0.01), JointLayout.symmetric(4, 0.02)
    >>> np.round(transcode(a.decode([1e-3, 0.0]), a, b), 12).tolist()
    [0.002, 0.0, -0.002, -0.0]
    """
    if not isinstance(layout_a, JointLayout) or not isinstance(layout_b, JointLayout):
        raise ValueError("layout_a and layout_b must be JointLayout instances")
    latent = layout_a.encode(rho_a) * (layout_b.d_ref / layout_a.d_ref)
    return latent.dot(layout_b._decoder_T)
