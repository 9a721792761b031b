"""Rejection-free sampling of feasible Clarke coordinates (paper section IV, ``sec:sampling``).

Array rule: see :mod:`common.clarke`.
"""

from __future__ import annotations

import numpy as np

from .clarke import validate_clarke, validate_scalar
from .kinematics import bending

__all__ = ["FEASIBILITY_TOL_RAD", "sample_clarke", "is_feasible", "feasibility_error", "as_generator"]

#: Angular slack (rad) of :func:`is_feasible` on phi and |theta|, covering the rounding of the
#: modulus/argument round trip (~1e-16 rad).
FEASIBILITY_TOL_RAD = 1e-12


def as_generator(rng) -> np.random.Generator:
    """Return ``rng`` if it is a ``numpy.random.Generator``, else ``default_rng(rng)``.

    Parameters
    ----------
    rng : numpy.random.Generator, int, numpy.random.SeedSequence or None
        ``None`` draws fresh OS entropy (not reproducible); pass a seed for reproducible runs.
    """
    if isinstance(rng, np.random.Generator):
        return rng
    try:
        return np.random.default_rng(rng)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"rng = {rng!r} is not a Generator, seed or None ({exc})") from None


def sample_clarke(count: int, d, phi_max, theta_max, rng=None, uniform_area: bool = False):
    """Draw feasible Clarke coordinates without rejection (the paper's sampler, section IV).

    ::

        |rho_bar| = phi_max * d * U[0, 1)      (modulus, eq. eq:rho_clarke_modulus_alt)
        arg rho_bar = theta_max * U[-1, 1)     (argument, eq. eq:rho_clarke_argument)

    Every sample satisfies ``phi = |rho_bar|/d <= phi_max`` and ``|theta| <= theta_max`` by
    construction, and decodes to a joint vector on the manifold with any layout of ``d_ref = d``.
    Branchless and vectorised. The modulus is uniform in phi (the paper's choice, denser near
    the straight configuration per unit area); ``uniform_area=True`` uses
    ``phi_max * d * sqrt(U)`` instead, uniform over the disc's area (for theta_max = pi).

    Parameters
    ----------
    count : int
        Number of samples, >= 0.
    d : float or array_like, shape (count,)
        Joint distance (the layout's ``d_ref``) in m, > 0.
    phi_max : float
        Largest bending angle in rad, >= 0 (Table I: 2*pi/3; ``phi_max = l * kappa_max``).
    theta_max : float
        Largest |bending-plane angle| in rad, in [0, pi] (Table I: pi, the full circle).
    rng : numpy.random.Generator, int or None
        Random source; draws the modulus variates first, then the argument variates.
    uniform_area : bool
        See above.

    Returns
    -------
    numpy.ndarray, shape (count, 2)
        ``[rho_Re, rho_Im]`` in m.

    Examples
    --------
    >>> rb = sample_clarke(1000, 0.01, 2 * np.pi / 3, np.pi, rng=7)
    >>> rb.shape, bool(is_feasible(rb, 0.01, 2 * np.pi / 3, np.pi).all())
    ((1000, 2), True)
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 0:
        raise ValueError(f"count = {count!r}; bound: an int >= 0")
    d = validate_scalar("d", d, minimum=0.0, strict=True)
    if d.shape not in ((), (count,)):
        raise ValueError(f"d has shape {d.shape}; expected a scalar or ({count},)")
    phi_max = float(validate_scalar("phi_max", phi_max, minimum=0.0))
    theta_max = float(validate_scalar("theta_max", theta_max, minimum=0.0, maximum=np.pi))
    gen = as_generator(rng)
    u_mod = gen.random(count)
    u_arg = gen.random(count)
    if uniform_area:
        u_mod = np.sqrt(u_mod)
    modulus = (phi_max * d) * u_mod
    arg = theta_max * (2.0 * u_arg - 1.0)
    return np.stack([modulus * np.cos(arg), modulus * np.sin(arg)], axis=-1)


def _within_bounds(rho_bar, d, phi_max, theta_max, tol):
    """Validated inputs; ``(phi, theta, phi_ok, theta_ok)``, each of shape (...,): the one bounds check."""
    rb = validate_clarke(rho_bar)
    d = validate_scalar("d", d, minimum=0.0, strict=True)
    phi_max = float(validate_scalar("phi_max", phi_max, minimum=0.0))
    theta_max = float(validate_scalar("theta_max", theta_max, minimum=0.0, maximum=np.pi))
    tol = float(validate_scalar("tol", tol, minimum=0.0))
    phi, theta = bending(rb, d)
    return phi, theta, phi <= phi_max + tol, (np.abs(theta) <= theta_max + tol) | (phi == 0.0)


def is_feasible(rho_bar, d, phi_max, theta_max, tol: float = FEASIBILITY_TOL_RAD):
    """Whether Clarke coordinates lie inside the sampler's bounds.

    ``|rho_bar|/d <= phi_max + tol`` and ``|arg rho_bar| <= theta_max + tol`` (the straight
    configuration, whose argument is undefined, is always feasible). :func:`feasibility_error`
    says why a single vector is not.

    Parameters
    ----------
    rho_bar : array_like, shape (..., 2)
        Clarke coordinates in m.
    d : float or array_like, broadcastable to (...,)
        Joint distance (``d_ref``) in m, > 0.
    phi_max, theta_max : float
        Bounds in rad (>= 0; theta_max <= pi).
    tol : float
        Angular slack in rad, >= 0.

    Returns
    -------
    numpy.ndarray of bool, shape (...,)

    Examples
    --------
    >>> is_feasible([[0.01, 0.0], [0.03, 0.0]], 0.01, 2.0, np.pi).tolist()
    [True, False]
    """
    _, _, phi_ok, theta_ok = _within_bounds(rho_bar, d, phi_max, theta_max, tol)
    return phi_ok & theta_ok


def feasibility_error(rho_bar, d, phi_max, theta_max=np.pi, tol: float = FEASIBILITY_TOL_RAD) -> str | None:
    """Why one Clarke vector lies outside the sampler's bounds, or None when it is feasible.

    The check of :func:`is_feasible`; the text names the quantity, its value and the bound (rad,
    4 decimals), as the ``reason`` of an Error: a service prefixes the field it checked, e.g.
    ``f"rho: {why}"``.

    Parameters
    ----------
    rho_bar : array_like, shape (2,)
        Clarke coordinates ``[re, im]`` in m.
    d : float
        Joint distance (``d_ref``) in m, > 0.
    phi_max : float
        Largest bending angle in rad, >= 0.
    theta_max : float
        Largest |bending-plane angle| in rad, in [0, pi]; pi (the default) admits every plane.
    tol : float
        Angular slack in rad, >= 0.

    Returns
    -------
    str or None

    Examples
    --------
    >>> feasibility_error([0.03, 0.0], 0.01, 2.0)
    'bending angle phi = 3.0000 rad exceeds phi_max = 2.0000 rad'
    >>> feasibility_error([0.0, 0.01], 0.01, 2.0, theta_max=np.pi / 4)
    'bending plane theta = 1.5708 rad outside [-0.7854, 0.7854] rad'
    >>> feasibility_error([0.01, 0.0], 0.01, 2.0) is None
    True
    """
    if np.shape(rho_bar) != (2,):
        raise ValueError(f"rho_bar has shape {np.shape(rho_bar)}; expected (2,) (one Clarke vector)")
    phi, theta, phi_ok, theta_ok = _within_bounds(rho_bar, d, phi_max, theta_max, tol)
    if not phi_ok:
        return f"bending angle phi = {float(phi):.4f} rad exceeds phi_max = {float(phi_max):.4f} rad"
    if not theta_ok:
        return (f"bending plane theta = {float(theta):.4f} rad outside "
                f"[-{float(theta_max):.4f}, {float(theta_max):.4f}] rad")
    return None
