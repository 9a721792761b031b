"""Actuator and sensor models of the demonstration (paper section VII, Table I).

Each actuator is a first-order lag (PT1) ``tau x' = u - x`` discretised exactly under a
zero-order hold; the measured joint values carry additive uniform noise. Array rule: see
:mod:`common.clarke`.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np

from .clarke import _check_finite, _raise_nonfinite, _shape_error, validate_scalar
from .sampling import as_generator

__all__ = ["PT1", "FloatPT1", "UniformNoise"]


class PT1:
    """First-order lag, exact zero-order-hold discretisation, vectorised over joints.

    ``x_{k+1} = u_k + (x_k - u_k) * exp(-dt/tau)``: exact at the sample instants for a command held
    constant over each interval (step response ``x(t) = u + (x0 - u) exp(-t/tau)``).

    Parameters
    ----------
    tau : float or array_like, broadcastable to x0's shape
        Time constant(s) in s, >= 0 (0: an ideal actuator, ``x_{k+1} = u_k``). Table I: 0.2 s.
    dt : float
        Sampling time in s, > 0. Table I: 0.01 s.
    x0 : array_like, shape (n,) (any shape)
        Initial state, e.g. joint values in m.

    Attributes
    ----------
    x : numpy.ndarray, shape of x0
        Current state (a new array after every step).
    tau : numpy.ndarray
        Time constant(s) in s.
    dt : float
        Sampling time in s.
    alpha : numpy.ndarray
        ``exp(-dt/tau)`` (0 where tau = 0).

    Examples
    --------
    >>> act = PT1(tau=0.2, dt=0.01, x0=[0.0, 0.0])
    >>> for _ in range(20):
    ...     x = act.step([1.0, -1.0])
    >>> x.round(6).tolist()   # 1 - exp(-1) after t = tau
    [0.632121, -0.632121]
    """

    __slots__ = ("x", "tau", "dt", "alpha", "_shape")

    def __init__(self, tau, dt, x0):
        x0 = np.array(x0, dtype=np.float64)
        if not np.isfinite(x0).all():
            _raise_nonfinite("x0", x0)
        tau = validate_scalar("tau", tau, minimum=0.0)
        self.dt = float(validate_scalar("dt", dt, minimum=0.0, strict=True))
        try:
            np.broadcast_to(tau, x0.shape)
        except ValueError:
            raise _shape_error("tau", tau, f"a scalar or broadcastable to x0's shape {x0.shape}") \
                from None
        with np.errstate(divide="ignore"):
            alpha = np.where(tau > 0.0, np.exp(-self.dt / np.where(tau > 0.0, tau, 1.0)), 0.0)
        self.tau = tau
        self.alpha = alpha
        self.x = x0
        self._shape = x0.shape

    def reset(self, x0) -> None:
        """Set the state to ``x0`` (same shape as before)."""
        x0 = np.array(x0, dtype=np.float64)
        if x0.shape != self._shape:
            raise _shape_error("x0", x0, f"{self._shape}")
        if not np.isfinite(x0).all():
            _raise_nonfinite("x0", x0)
        self.x = x0

    def step(self, u):
        """Advance one sampling period with the command held at ``u``.

        Parameters
        ----------
        u : array_like, shape of x0 (or broadcastable to it)
            Command (e.g. desired joint values in m), held over [t_k, t_k + dt).

        Returns
        -------
        numpy.ndarray, shape of x0
            The new state ``x_{k+1}`` (also stored in ``.x``).
        """
        u = np.asarray(u, dtype=np.float64)
        if u.shape != self._shape:
            try:
                u = np.broadcast_to(u, self._shape)
            except ValueError:
                raise _shape_error("u", u, f"{self._shape} (the state's shape)") from None
        _check_finite("u", u)
        return self.advance(u)

    def advance(self, u: np.ndarray) -> np.ndarray:
        """:meth:`step` without the checks (a service's per-tick path): ``u`` is a float64 array of
        the state's shape whose values the caller has validated as finite."""
        x = u + (self.x - u) * self.alpha
        self.x = x
        return x


class FloatPT1:
    """A bank of :class:`PT1` over a joint vector, on Python floats (a service's per-tick path).

    The same parameters, checks and update as ``PT1(tau, dt, x0)`` for a 1-D ``x0``, element by
    element: ``x_{k+1} = u_k + (x_k - u_k) * alpha`` with the same three roundings per element as
    :meth:`PT1.advance`, so the states are bit-identical. On a tick's few joint values a numpy call
    costs more than its arithmetic.

    Attributes
    ----------
    x : list of float, length n
        Current state (m; a new list after every step).
    alpha : list of float
        ``exp(-dt/tau)`` per element (0 where tau = 0).

    Examples
    --------
    >>> act = FloatPT1(tau=0.2, dt=0.01, x0=[0.0, 0.0])
    >>> for _ in range(20):
    ...     x = act.advance([1.0, -1.0])
    >>> [round(v, 6) for v in x]   # as PT1's example
    [0.632121, -0.632121]
    """

    __slots__ = ("x", "alpha")

    def __init__(self, tau, dt, x0) -> None:
        model = PT1(tau, dt, x0)
        if model.x.ndim != 1:
            raise _shape_error("x0", model.x, "(n,) (one joint vector)")
        self.x: list[float] = model.x.tolist()
        self.alpha: list[float] = np.broadcast_to(model.alpha, model.x.shape).tolist()

    def advance(self, u: Sequence[float]) -> list[float]:
        """One sampling period with the command held at ``u`` (n floats the caller has validated as
        finite, m); returns the new state (also stored in ``.x``)."""
        x = [ui + (xi - ui) * a for xi, ui, a in zip(self.x, u, self.alpha)]
        self.x = x
        return x


class UniformNoise:
    """Additive measurement noise, uniform on ``[-amplitude, amplitude)``.

    Table I demonstration: amplitude 0.1 mm (1e-4 m) on every measured joint value; its standard
    deviation is ``amplitude / sqrt(3)``, and after the encoder ``amplitude * sqrt(2/(3 n))`` per
    Clarke coordinate (symmetric layout).

    Parameters
    ----------
    amplitude : float or array_like
        Half-width of the distribution in m, >= 0 (per joint if an array).
    rng : numpy.random.Generator, int or None
        Random source (seed it for reproducible runs).

    Notes
    -----
    ``noise.sample(shape)`` and ``noise(shape)`` with an int or a tuple of ints return samples of
    that shape; ``noise(x)`` with an array (or list, or float) returns samples shaped like ``x``
    (not ``x`` plus noise); ``noise.apply(x)`` returns ``x + noise``.

    Examples
    --------
    >>> noise = UniformNoise(1e-4, rng=3)
    >>> e = noise.sample((1000, 5))
    >>> e.shape, bool(np.abs(e).max() <= 1e-4)
    ((1000, 5), True)
    >>> noise(np.zeros(5)).shape
    (5,)
    """

    __slots__ = ("amplitude", "rng")

    def __init__(self, amplitude, rng=None):
        self.amplitude = validate_scalar("amplitude", amplitude, minimum=0.0)
        self.rng = as_generator(rng)

    def sample(self, shape):
        """Noise samples in m of the given shape (int or tuple of ints)."""
        if isinstance(shape, (int, np.integer)) and not isinstance(shape, bool):
            shape = (int(shape),)
        if not isinstance(shape, tuple) or not all(
                isinstance(s, (int, np.integer)) and not isinstance(s, bool) and s >= 0
                for s in shape):
            raise ValueError(f"shape = {shape!r}; expected an int or a tuple of ints >= 0")
        a = self.amplitude
        if a.ndim:
            try:
                np.broadcast_shapes(a.shape, shape)
            except ValueError:
                raise _shape_error("amplitude", a, f"broadcastable to {shape}") from None
        return self.rng.uniform(-1.0, 1.0, size=shape) * a

    def rows(self, n: int, block: int) -> Iterator[list[float]]:
        """Endless samples of shape ``(n,)`` as lists of Python floats (m), drawn ``block`` rows at a
        time: the same values in the same order as successive ``sample(n)`` calls (the generator
        fills its output element by element), for one numpy call per ``block`` rows instead of two
        per row."""
        while True:
            yield from self.sample((block, n)).tolist()

    def __call__(self, shape_or_like):
        """Samples of a shape (int or tuple) or shaped like an array-like; see the class docs."""
        if isinstance(shape_or_like, (tuple, int, np.integer)) and not isinstance(shape_or_like,
                                                                                  bool):
            return self.sample(shape_or_like)
        return self.sample(np.shape(shape_or_like))

    def apply(self, x):
        """Return ``x + noise`` (a new array, float64, shape of x)."""
        x = np.asarray(x, dtype=np.float64)
        return x + self.sample(x.shape)
