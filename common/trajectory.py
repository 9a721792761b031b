"""Heptic point-to-point trajectories on the manifold and in joint space (paper section V).

Array rule: see :mod:`common.clarke`. Times in s, positions in m (joint values or Clarke
coordinates), velocities in m/s, accelerations in m/s^2.

Two duration modes for :func:`plan`:

``"paper"``
    The paper's manifold trajectory generator: eq. ``eq:duration`` on the manifold with
    ``Delta_bar = ||rho_bar_goal - rho_bar_start||_inf`` (eq. ``eq:rhoclarke_Linf``) and the
    manifold limits of eqs. ``eq:kinematic_constraints_relation_vmax`` /
    ``eq:kinematic_constraints_relation_amax`` (:func:`manifold_limits`). A conservative bound:
    the decoded joint trajectory never exceeds v_max / a_max; for a velocity-bound move of a
    symmetric layout its peak joint velocity is at most ``sqrt(2/n) v_max``.
``"exact"``
    Decode the Clarke step with the segment's layout, ``Delta rho = M_P^-1 Delta rho_bar``, and use
    the joint-space eq. ``eq:duration`` with ``Delta rho = ||Delta rho||_inf``
    (eq. ``eq:rho_infty``) and the joint limits themselves. The shortest heptic duration that
    respects the joint limits, never longer than ``"paper"``; one joint reaches a limit unless
    t_user dominates.

Both keep the path a straight line on the manifold (eq. ``eq:trajectory_clarke``), so the decoded
trajectory is the joint-space straight line of eq. ``eq:trajectory`` and stays on the manifold.
"""

from __future__ import annotations

import math
from enum import StrEnum

import numpy as np

from .clarke import (JointLayout, _raise_nonfinite, _shape_error, validate_clarke,
                     validate_scalar)

__all__ = [
    "HEPTIC_PEAK_VELOCITY",
    "HEPTIC_PEAK_ACCELERATION",
    "HEPTIC_TAU_PEAK_ACCELERATION",
    "LIMIT_REL_TOL",
    "PlanMode",
    "heptic",
    "duration",
    "manifold_limits",
    "PointToPoint",
    "segment_durations",
    "plan",
    "max_joint_rates",
    "Motion",
    "motion_state",
    "Replan",
    "replan",
    "stop",
]

#: max s'(tau) = s'(1/2) = 35/16 (peak of the velocity profile w.r.t. tau).
HEPTIC_PEAK_VELOCITY = 35.0 / 16.0
#: max |s''(tau)| = 84/(5 sqrt 5), at tau = 1/2 -+ sqrt(5)/10.
HEPTIC_PEAK_ACCELERATION = 84.0 / (5.0 * math.sqrt(5.0))
#: tau of the acceleration peak, 1/2 - sqrt(5)/10 (the deceleration peak is at 1/2 + sqrt(5)/10).
HEPTIC_TAU_PEAK_ACCELERATION = 0.5 - math.sqrt(5.0) / 10.0
#: Relative tolerance with which planned trajectories respect v_max / a_max (rounding only).
LIMIT_REL_TOL = 1e-9


class PlanMode(StrEnum):
    """Duration rule of :func:`plan` (see the module docstring); compares equal to its string."""

    PAPER = "paper"
    """The paper's manifold limits (eq. ``eq:kinematic_constraints_relation_vmax``), conservative."""
    EXACT = "exact"
    """The decoded joint step and the joint limits themselves (eq. ``eq:rho_infty``)."""


_MODES = tuple(m.value for m in PlanMode)


def heptic(tau):
    """Heptic path primitive and its derivatives w.r.t. tau, clipped outside [0, 1].

    ::

        s(tau)   = -20 tau^7 + 70 tau^6 - 84 tau^5 + 35 tau^4
        s'(tau)  = 140 tau^3 (1 - tau)^3
        s''(tau) = 420 tau^2 (1 - tau)^2 (1 - 2 tau)

    (paper section V-A, the primitive used in eqs. ``eq:trajectory`` and ``eq:trajectory_clarke``;
    C^3: s', s'' and s''' vanish at both ends). tau is clipped to [0, 1], so s = 0 before and
    s = 1 after the motion, with zero derivatives. Divide by T and T^2 for time derivatives.

    Parameters
    ----------
    tau : array_like, any shape
        Normalised time t/T (dimensionless).

    Returns
    -------
    s, ds, dds : numpy.ndarray, shape of tau
        Path parameter in [0, 1] and its first and second derivative w.r.t. tau.

    Examples
    --------
    >>> [float(v) for v in heptic(0.5)]
    [0.5, 2.1875, 0.0]
    """
    t = np.asarray(tau, dtype=np.float64)
    if not np.isfinite(t).all():
        _raise_nonfinite("tau", t)
    t = np.minimum(np.maximum(t, 0.0), 1.0)
    t2 = t * t
    om = 1.0 - t
    om2 = om * om
    s = t2 * t2 * (35.0 + t * (-84.0 + t * (70.0 - 20.0 * t)))
    ds = 140.0 * t2 * t * om2 * om
    dds = 420.0 * t2 * om2 * (1.0 - 2.0 * t)
    return s, ds, dds


def duration(delta, v_max, a_max, t_user=0.0):
    """Shortest heptic duration for a step, paper eq. ``eq:duration``.

    ``T = max{ 35 delta / (16 v_max), sqrt(84 delta / (5 sqrt(5) a_max)), t_user }``

    Parameters
    ----------
    delta : array_like, shape (...)
        Step size in m, >= 0 (``||Delta rho||_inf``, eq. ``eq:rho_infty``, in joint space, or
        ``||Delta rho_bar||_inf``, eq. ``eq:rhoclarke_Linf``, on the manifold).
    v_max : float or array_like, broadcastable
        Velocity limit in m/s, > 0.
    a_max : float or array_like, broadcastable
        Acceleration limit in m/s^2, > 0.
    t_user : float or array_like, broadcastable
        User minimum duration in s, >= 0.

    Returns
    -------
    numpy.ndarray or numpy.float64, shape broadcast(...)
        Duration T in s (0 for a zero step with t_user = 0).

    Examples
    --------
    >>> round(float(duration(0.016, 0.01, 0.01)), 9)   # velocity-bound: 35*0.016/(16*0.01)
    3.5
    """
    delta = validate_scalar("delta", delta, minimum=0.0)
    v_max = validate_scalar("v_max", v_max, minimum=0.0, strict=True)
    a_max = validate_scalar("a_max", a_max, minimum=0.0, strict=True)
    t_user = validate_scalar("t_user", t_user, minimum=0.0)
    t_v = HEPTIC_PEAK_VELOCITY * delta / v_max
    t_a = np.sqrt(HEPTIC_PEAK_ACCELERATION * delta / a_max)
    return np.maximum(np.maximum(t_v, t_a), t_user)


def _limit_factor(n) -> float:
    """sqrt(2/n) for an int n (paper); 1/decoder_norm for a JointLayout (generalised)."""
    if isinstance(n, JointLayout):
        return 1.0 / n.decoder_norm
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 3:
        raise ValueError(f"n = {n!r}; bound: an int >= 3 or a JointLayout")
    return math.sqrt(2.0 / n)


def _direction_ratio(step):
    """``||step||_inf`` (m) and ``||step||_inf / ||step||_2`` of Clarke steps, shape (..., 2) -> (...,).

    The direction term of eqs. ``eq:kinematic_constraints_relation_vmax``/``_amax``; for a zero
    step (direction undefined) the direction-independent bound ``1/sqrt 2`` (see
    :func:`manifold_limits`).
    """
    norm_inf = np.max(np.abs(step), axis=-1)
    norm_2 = np.hypot(step[..., 0], step[..., 1])
    ratio = np.where(norm_2 > 0.0, norm_inf / np.where(norm_2 > 0.0, norm_2, 1.0), 1.0 / math.sqrt(2.0))
    return norm_inf, ratio


def manifold_limits(rho_bar_start, rho_bar_goal, n, v_max, a_max):
    """Kinematic limits on the manifold that keep the decoded joints within v_max and a_max.

    Paper eqs. ``eq:kinematic_constraints_relation_vmax`` and
    ``eq:kinematic_constraints_relation_amax``::

        v_bar = sqrt(2/n) * ||Delta rho_bar||_inf / ||Delta rho_bar||_2 * v_max
        a_bar = sqrt(2/n) * ||Delta rho_bar||_inf / ||Delta rho_bar||_2 * a_max

    The factor ``sqrt(2/n)`` comes from eq. ``eq:rho_clarke_modulus_rho``
    (``||Delta rho||_inf <= ||Delta rho||_2 = sqrt(n/2) |Delta rho_bar|``). A lower bound of the
    exact ratio ``v_max ||Delta rho_bar||_inf / ||Delta rho||_inf``, hence conservative. For a zero step (direction undefined) the direction-independent bound
    ``||x||_inf/||x||_2 >= 1/sqrt 2`` is used, i.e. ``v_bar = v_max/sqrt(n)``.

    Generalisation (derived, for arbitrary layouts): pass a :class:`~common.clarke.JointLayout`
    as ``n`` to replace ``sqrt(2/n)`` by ``1/||M_P^-1||_2`` (``layout.decoder_norm``), which
    equals ``sqrt(2/n)`` for symmetric layouts and stays conservative for every layout, since
    ``||M_P^-1 x||_inf <= ||M_P^-1||_2 ||x||_2``.

    Parameters
    ----------
    rho_bar_start, rho_bar_goal : array_like, shape (..., 2)
        Clarke coordinates ``[re, im]`` in m.
    n : int or JointLayout
        Number of joints (>= 3) of a symmetric layout, or the layout itself.
    v_max : float
        Joint velocity limit in m/s, > 0.
    a_max : float
        Joint acceleration limit in m/s^2, > 0.

    Returns
    -------
    v_bar, a_bar : numpy.ndarray, shape (...,)
        Limits for the Clarke coordinates in m/s and m/s^2.

    Examples
    --------
    >>> v_bar, a_bar = manifold_limits([0.0, 0.0], [0.01, 0.0], 8, 0.01, 0.01)
    >>> round(float(v_bar), 12)   # sqrt(2/8) * 1 * 0.01
    0.005
    """
    start = validate_clarke(rho_bar_start, "rho_bar_start")
    goal = validate_clarke(rho_bar_goal, "rho_bar_goal")
    factor = _limit_factor(n)
    v_max = validate_scalar("v_max", v_max, minimum=0.0, strict=True)
    a_max = validate_scalar("a_max", a_max, minimum=0.0, strict=True)
    scale = factor * _direction_ratio(goal - start)[1]
    return scale * v_max, scale * a_max


class PointToPoint:
    """Heptic straight-line trajectory from start to goal in duration T, starting at t0.

    ``x(t) = start + (goal - start) s((t - t0)/T)`` (paper eqs. ``eq:trajectory`` for joint
    vectors, ``eq:trajectory_clarke`` for Clarke 2-vectors). Before t0 it holds start, after
    ``t_end = t0 + T`` it holds goal, with zero velocity and acceleration. T = 0 is allowed only
    for start == goal (a hold).

    Parameters
    ----------
    start, goal : array_like, shape (dim,)
        Start and goal positions (Clarke ``[re, im]`` or joint values) in m; same shape.
    T : float
        Duration in s, >= 0.
    t0 : float
        Start time in s.

    Attributes
    ----------
    start, goal : numpy.ndarray, shape (dim,), read-only
    T, t0, t_end : float

    Raises
    ------
    ValueError
        Shapes differ or are not 1-D, NaN/inf, T < 0, or T = 0 with start != goal.

    Examples
    --------
    >>> traj = PointToPoint([0.0, 0.0], [0.01, 0.0], T=2.0)
    >>> pos, vel, acc = traj.sample(1.0)
    >>> pos.tolist(), round(float(vel[0]), 9)   # half-way, peak speed 35/16 * 0.01 / 2
    ([0.005, 0.0], 0.0109375)
    """

    __slots__ = ("start", "goal", "T", "t0", "t_end", "_delta", "_inv_T", "_start_f", "_delta_f")

    def __init__(self, start, goal, T, t0=0.0):
        start = np.array(start, dtype=np.float64)
        goal = np.array(goal, dtype=np.float64)
        if start.ndim != 1 or start.size == 0:
            raise _shape_error("start", start, "(dim,) with dim >= 1")
        if goal.shape != start.shape:
            raise _shape_error("goal", goal, f"{start.shape} (the shape of start)")
        for name, x in (("start", start), ("goal", goal)):
            if not np.isfinite(x).all():
                _raise_nonfinite(name, x)
        T = float(validate_scalar("T", T, minimum=0.0))
        t0 = float(validate_scalar("t0", t0))
        delta = goal - start
        if T == 0.0 and np.any(delta != 0.0):
            raise ValueError(f"T = 0.0 with start != goal (max |goal - start| = "
                             f"{float(np.max(np.abs(delta)))!r}); bound: T > 0 for a move")
        start.setflags(write=False)
        goal.setflags(write=False)
        delta.setflags(write=False)
        self.start, self.goal, self.T, self.t0 = start, goal, T, t0
        self.t_end = t0 + T
        self._delta = delta
        self._inv_T = 1.0 / T if T > 0.0 else 0.0
        self._start_f, self._delta_f = tuple(start.tolist()), tuple(delta.tolist())  # for sample_floats

    def __repr__(self) -> str:
        return (f"PointToPoint(start={self.start.tolist()}, goal={self.goal.tolist()}, "
                f"T={self.T!r}, t0={self.t0!r})")

    def sample(self, t):
        """Position, velocity and acceleration at time(s) t.

        Parameters
        ----------
        t : float or array_like, shape (...)
            Time(s) in s (any value; clipped to the motion).

        Returns
        -------
        pos, vel, acc : numpy.ndarray, shape (..., dim)
            In m, m/s and m/s^2.
        """
        inv_t = self._inv_T
        delta = self._delta
        if isinstance(t, (float, int)) and not isinstance(t, bool):  # scalar hot path
            s, ds, dds = self._profile(t)
        else:
            tau = (np.asarray(t, dtype=np.float64) - self.t0) * inv_t
            s, ds, dds = heptic(tau)  # validates finiteness
            s, ds, dds = s[..., None], ds[..., None], dds[..., None]
        return self.start + delta * s, delta * (ds * inv_t), delta * (dds * (inv_t * inv_t))

    def sample_floats(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """:meth:`sample` at one time t (s) as tuples of Python floats (m, m/s, m/s^2): the
        per-tick path of the trajectory service, without numpy. The same operations in the same
        order as :meth:`sample`, so the same values to the bit."""
        s, ds, dds = self._profile(t)
        inv_t = self._inv_T
        v, a = ds * inv_t, dds * (inv_t * inv_t)
        dl = self._delta_f
        return (tuple([x + d * s for x, d in zip(self._start_f, dl)]), tuple([d * v for d in dl]),
                tuple([d * a for d in dl]))

    def _profile(self, t: float) -> tuple[float, float, float]:
        """``s, s', s''`` of the heptic at the normalised time of a finite scalar t (s), clipped to [0, 1]."""
        if not math.isfinite(t):
            raise ValueError(f"t = {t!r} is not finite (bound: a finite float)")
        tau = min(max((t - self.t0) * self._inv_T, 0.0), 1.0)
        t2 = tau * tau
        om = 1.0 - tau
        return (t2 * t2 * (35.0 + tau * (-84.0 + tau * (70.0 - 20.0 * tau))), 140.0 * t2 * tau * om * om * om,
                420.0 * t2 * om * om * (1.0 - 2.0 * tau))


def _check_plan_inputs(starts, goals, layouts):
    s = validate_clarke(starts, "starts")
    g = validate_clarke(goals, "goals")
    if s.ndim != 2 or s.shape[0] < 1:
        raise _shape_error("starts", s, "(K, 2) with K >= 1 segments")
    if g.shape != s.shape:
        raise _shape_error("goals", g, f"{s.shape} (the shape of starts)")
    layouts = list(layouts)
    if len(layouts) != s.shape[0]:
        raise ValueError(f"layouts has {len(layouts)} entries; expected K = {s.shape[0]} "
                         f"(one JointLayout per segment)")
    for k, layout in enumerate(layouts):
        if not isinstance(layout, JointLayout):
            raise ValueError(f"layouts[{k}] is a {type(layout).__name__}; expected a JointLayout")
    return s, g, layouts


def segment_durations(starts, goals, layouts, v_max, a_max, t_user=0.0, mode=PlanMode.PAPER):
    """Own (unsynchronised) duration of each segment's move; see :func:`plan` for the modes.

    Parameters
    ----------
    starts, goals : array_like, shape (K, 2)
        Clarke coordinates ``[re, im]`` of the K segments in m.
    layouts : sequence of K JointLayout
        Each segment's layout (the decoder used in ``"exact"`` mode, the limit factor in
        ``"paper"`` mode).
    v_max, a_max : float or array_like, shape (K,)
        Joint limits in m/s and m/s^2, > 0.
    t_user : float
        Minimum duration in s, >= 0.
    mode : PlanMode or its string, "paper" or "exact"

    Returns
    -------
    numpy.ndarray, shape (K,)
        Durations in s.
    """
    s, g, layouts = _check_plan_inputs(starts, goals, layouts)
    if mode not in _MODES:
        raise ValueError(f"mode = {mode!r}; expected one of {_MODES}")
    v_max = validate_scalar("v_max", v_max, minimum=0.0, strict=True)
    a_max = validate_scalar("a_max", a_max, minimum=0.0, strict=True)
    step = g - s
    if mode == PlanMode.PAPER:
        norm_inf, ratio = _direction_ratio(step)
        scale = np.array([_limit_factor(layout) for layout in layouts]) * ratio
        return duration(norm_inf, scale * v_max, scale * a_max, t_user)
    delta = np.array([np.max(np.abs(step[k].dot(layout.decoder.T)))
                      for k, layout in enumerate(layouts)])
    return duration(delta, v_max, a_max, t_user)


def plan(starts, goals, layouts, v_max, a_max, t_user=0.0, mode=PlanMode.PAPER, t0=0.0):
    """Synchronised heptic trajectories on the manifold for the K segments of a robot.

    Each segment's own duration comes from :func:`segment_durations` (``"paper"``: the paper's
    manifold limits, eqs. ``eq:duration``, ``eq:rhoclarke_Linf``,
    ``eq:kinematic_constraints_relation_vmax``/``_amax``; ``"exact"``: decode the step and use
    the joint-space eq. ``eq:duration`` with eq. ``eq:rho_infty``, never longer than ``"paper"``).
    All segments then use the longest duration ``T_sync`` (paper section VII), which keeps every
    segment within its joint limits.

    Parameters
    ----------
    starts, goals : array_like, shape (K, 2)
        Clarke coordinates ``[re, im]`` in m, segment 0 (base) first.
    layouts : sequence of K JointLayout
        One layout per segment.
    v_max, a_max : float or array_like, shape (K,)
        Joint velocity (m/s) and acceleration (m/s^2) limits, > 0.
    t_user : float
        Minimum duration in s, >= 0.
    mode : PlanMode or its string, "paper" or "exact"
        Duration rule, see the module docstring.
    t0 : float
        Start time of the trajectories in s.

    Returns
    -------
    T_sync : float
        Common duration in s.
    trajectories : list of K PointToPoint
        Clarke-coordinate trajectories, all with ``T == T_sync`` and ``t0 == t0``.

    Examples
    --------
    >>> layouts = [JointLayout.symmetric(5, 0.01)] * 2
    >>> T_p, _ = plan([[0, 0], [0, 0]], [[0.01, 0], [0, 0.005]], layouts, 0.01, 0.01)
    >>> T_e, trajs = plan([[0, 0], [0, 0]], [[0.01, 0], [0, 0.005]], layouts, 0.01, 0.01,
    ...                   mode="exact")
    >>> T_e <= T_p, [tr.T == T_e for tr in trajs]
    (True, [True, True])
    """
    own = segment_durations(starts, goals, layouts, v_max, a_max, t_user, mode)
    t_sync = float(np.max(own))
    s = np.asarray(starts, dtype=np.float64)
    g = np.asarray(goals, dtype=np.float64)
    return t_sync, [PointToPoint(s[k], g[k], t_sync, t0) for k in range(s.shape[0])]


def max_joint_rates(trajectory: PointToPoint, layout: JointLayout | None = None):
    """Analytic peak |velocity| and |acceleration| of each joint along a trajectory.

    ``|Delta rho_i| 35/(16 T)`` and ``|Delta rho_i| 84/(5 sqrt(5) T^2)`` (paper section V-C),
    with ``Delta rho = M_P^-1 (goal - start)`` for a Clarke trajectory and a layout, or
    ``goal - start`` itself when ``layout`` is None (a joint-space trajectory).

    Parameters
    ----------
    trajectory : PointToPoint
    layout : JointLayout, optional
        Decoder for a Clarke-coordinate trajectory.

    Returns
    -------
    v_peak, a_peak : numpy.ndarray, shape (n,) (or (dim,) without a layout)
        In m/s and m/s^2; zeros for a hold (T = 0).
    """
    if not isinstance(trajectory, PointToPoint):
        raise ValueError(f"trajectory is a {type(trajectory).__name__}; expected a PointToPoint")
    step = trajectory.goal - trajectory.start
    if layout is not None:
        if not isinstance(layout, JointLayout):
            raise ValueError(f"layout is a {type(layout).__name__}; expected a JointLayout")
        step = layout.decode(step)
    inv_t = trajectory._inv_T
    mag = np.abs(step)
    return mag * (HEPTIC_PEAK_VELOCITY * inv_t), mag * (HEPTIC_PEAK_ACCELERATION * inv_t * inv_t)


# ---------------------------------------------------------------------------------------------
# Online replanning from a moving state (synchronised, on the manifold, within the joint limits)
# ---------------------------------------------------------------------------------------------

#: Heptic Hermite basis on tau in [0, 1], ascending powers: the polynomial of degree 7 whose value
#: and first three derivatives are given at tau = 0 and tau = 1 is
#: ``x0 + (x1 - x0) H + x0' B1 + x0'' B2 + x0''' B3`` when x1', x1'', x1''' are 0 (rest at the end).
#: ``H`` is the paper's s(tau); ``Bj`` has j-th derivative 1 at tau = 0 and every other boundary
#: value 0.
_HERMITE7 = np.array([
    [0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0],            # H  = s(tau)
    [0.0, 1.0, 0.0, 0.0, -20.0, 45.0, -36.0, 10.0],            # B1
    [0.0, 0.0, 0.5, 0.0, -5.0, 10.0, -7.5, 2.0],               # B2
    [0.0, 0.0, 0.0, 1.0 / 6.0, -2.0 / 3.0, 1.0, -2.0 / 3.0, 1.0 / 6.0],  # B3
])
#: Quintic Hermite basis of the braking velocity on sigma in [0, 1]: ``V = v0 E0 + v0' E1 + v0'' E2``
#: with V, V', V'' zero at sigma = 1. Their integrals over [0, 1] are 1/2, 1/10, 1/120.
_HERMITE5 = np.array([
    [1.0, 0.0, 0.0, -10.0, 15.0, -6.0],                        # E0
    [0.0, 1.0, 0.0, -6.0, 8.0, -3.0],                          # E1
    [0.0, 0.0, 0.5, -1.5, 1.5, -0.5],                          # E2
])
#: tau grid (uniform, endpoints included) on which the duration search evaluates the limits.
SEARCH_POINTS = 65
#: tau grid on which a candidate trajectory is verified before it is returned (the README's
#: guarantee: the limits hold on a 2001-point grid; the tests check a finer one too).
VERIFY_POINTS = 2001
#: The duration the search finds is verified stretched by these factors in turn (a peak between two
#: of the SEARCH_POINTS is up to ~1e-4 higher than the grid shows), then the next candidate.
VERIFY_STRETCH = (1.0 + 3e-4, 1.0 + 3e-3, 1.0 + 2e-2)
#: Geometric candidate durations per search, spanning [T_hi / SEARCH_SPAN, T_hi].
SEARCH_CANDIDATES = 32
SEARCH_SPAN = 64.0
#: Refinement between the last infeasible and the first feasible candidate: SEARCH_LEVELS grids
#: of SEARCH_REFINE geometric points each (resolution ``ratio^(1/(SEARCH_REFINE-1)^SEARCH_LEVELS)``,
#: 0.06 % of T with the defaults).
SEARCH_REFINE = 16
SEARCH_LEVELS = 2


def _deriv_basis(basis: np.ndarray, order: int) -> np.ndarray:
    """Ascending-power coefficients of the ``order``-th derivative of each basis row."""
    out = basis
    for _ in range(order):
        out = out[:, 1:] * np.arange(1, out.shape[1])
    return out


def _powers(x: np.ndarray, degree: int) -> np.ndarray:
    """Vandermonde matrix ``x^p``, p = 0..degree, shape (degree+1, len(x))."""
    return x[None, :] ** np.arange(degree + 1)[:, None]


class _Grids:
    """Basis values on the search and verification grids, computed once on first use."""

    _cache: dict[int, tuple[np.ndarray, ...]] = {}

    @classmethod
    def get(cls, points: int) -> tuple[np.ndarray, ...]:
        g = cls._cache.get(points)
        if g is None:
            tau = np.linspace(0.0, 1.0, points)
            h7 = [_deriv_basis(_HERMITE7, m) @ _powers(tau, 7 - m) for m in (1, 2)]
            e5 = [_deriv_basis(_HERMITE5, m) @ _powers(tau, 5 - m) for m in (0, 1)]
            g = cls._cache[points] = (tau, h7[0], h7[1], e5[0], e5[1])
        return g


def _refined_max(y: np.ndarray) -> np.ndarray:
    """Max over the last axis of samples ``y (..., N)`` of smooth curves on a uniform grid.

    At an interior grid maximum the parabola through it and its two neighbours gives the peak
    between the samples (error O(h^3), about 1e-12 relative on VERIFY_POINTS), so a peak that falls
    between two grid points is not missed.
    """
    N = y.shape[-1]
    i = np.clip(y.argmax(axis=-1), 1, N - 2)[..., None]
    y0, y1, y2 = (np.take_along_axis(y, i + o, axis=-1)[..., 0] for o in (-1, 0, 1))
    curv = y0 - 2.0 * y1 + y2
    safe = np.where(curv < 0.0, curv, -1.0)
    offset = (y0 - y2) / (2.0 * safe)          # vertex position from the middle point, in grid steps
    inside = (curv < 0.0) & (np.abs(offset) <= 1.0)  # a peak at an end of the grid is a sample itself
    vertex = np.where(inside, y1 - (y0 - y2) ** 2 / (8.0 * safe), y1)
    return np.maximum(y.max(axis=-1), vertex)


class Motion:
    """One segment's move from a moving state to rest at a goal: piecewise polynomial in t.

    Two profiles (see :func:`replan`):

    direct (``T_brake == 0``)
        One heptic polynomial over ``[t0, t0 + T]`` with the eight boundary conditions of the
        paper's primitive generalised: position, velocity, acceleration and jerk at t0 are the
        current state, at ``t0 + T`` the goal at rest (velocity, acceleration, jerk zero).
        In ``tau = (t - t0)/T``::

            x(tau) = x0 + (goal - x0) s(tau) + T v0 B1(tau) + T^2 a0 B2(tau) + T^3 j0 B3(tau)

        with ``s`` the paper's heptic and ``B1..B3`` the Hermite basis of ``_HERMITE7``. For a
        state at rest it is exactly the paper's ``eq:trajectory_clarke``.
    brake, then heptic (``T_brake > 0``)
        Over ``[t0, t0 + T_brake]`` the velocity is the quintic that starts at (v0, a0, j0) and
        ends at rest (``_HERMITE5``), which stops at
        ``x_s = x0 + T_b (v0/2 + T_b a0/10 + T_b^2 j0/120)``; then the paper's rest-to-rest heptic
        from ``x_s`` to the goal over the remaining ``T - T_brake`` (nothing when it is 0: a stop).
        With ``T_ramp > 0`` the brake has two parts: over ``T_ramp`` a quintic in velocity takes
        the acceleration and jerk to zero at ``v1 = v0 + T_r (a0/2 + T_r j0/12)`` (from a state at
        the velocity limit with the acceleration still pointing out, the one-part brake overshoots
        for every T_b; a short ramp does not), then ``v1 E0`` brings it to rest over
        ``T_brake - T_ramp``.

    Either way position, velocity, acceleration and jerk are continuous everywhere (C^3). Before
    t0 it holds ``start``, after ``t_end = t0 + T`` the goal, at rest.

    Parameters
    ----------
    start, goal : array_like, shape (dim,)
        Position at t0 and goal (m).
    T : float
        Duration (s), > 0 unless start == goal at rest.
    t0 : float
        Start time (s).
    rho_dot, rho_ddot, rho_dddot : array_like, shape (dim,), optional
        Velocity (m/s), acceleration (m/s^2), jerk (m/s^3) at t0; zero by default.
    T_brake : float
        Duration of the braking phase (s), 0 for the direct profile, <= T.
    T_ramp : float
        First part of a two-part brake (s), 0 for a one-part brake, < T_brake.

    Attributes
    ----------
    start, goal, rho_dot, rho_ddot, rho_dddot : numpy.ndarray, shape (dim,), read-only
    T, t0, t_end, T_brake, T_ramp : float
    stop_point : numpy.ndarray, shape (dim,)
        Where the braking phase ends (= start for the direct profile).

    Examples
    --------
    >>> m = Motion([0.0, 0.0], [0.01, 0.0], T=2.0, rho_dot=[0.002, 0.001])
    >>> [np.round(x, 12).tolist() for x in m.state(0.0)[:2]], m.sample(2.0)[0].tolist()
    ([[0.0, 0.0], [0.002, 0.001]], [0.01, 0.0])
    """

    __slots__ = ("start", "goal", "rho_dot", "rho_ddot", "rho_dddot", "T", "t0", "t_end", "T_brake",
                 "T_ramp", "stop_point", "_pieces")

    def __init__(self, start, goal, T, t0=0.0, rho_dot=None, rho_ddot=None, rho_dddot=None, T_brake=0.0,
                 T_ramp=0.0):
        start = np.array(start, dtype=np.float64)
        if start.ndim != 1 or start.size == 0:
            raise _shape_error("start", start, "(dim,) with dim >= 1")
        vecs = {}
        for name, x in (("goal", goal), ("rho_dot", rho_dot), ("rho_ddot", rho_ddot), ("rho_dddot", rho_dddot)):
            x = np.zeros_like(start) if x is None else np.array(x, dtype=np.float64)
            if x.shape != start.shape:
                raise _shape_error(name, x, f"{start.shape} (the shape of start)")
            vecs[name] = x
        for name, x in (("start", start), *vecs.items()):
            if not np.isfinite(x).all():
                _raise_nonfinite(name, x)
        T = float(validate_scalar("T", T, minimum=0.0))
        t0 = float(validate_scalar("t0", t0))
        T_brake = float(validate_scalar("T_brake", T_brake, minimum=0.0))
        T_ramp = float(validate_scalar("T_ramp", T_ramp, minimum=0.0))
        if T_brake > T:
            raise ValueError(f"T_brake = {T_brake!r} exceeds T = {T!r}; bound: T_brake <= T")
        if T_ramp > 0.0 and T_ramp >= T_brake:
            raise ValueError(f"T_ramp = {T_ramp!r} with T_brake = {T_brake!r}; bound: T_ramp < T_brake")
        goal, v0, a0, j0 = vecs["goal"], vecs["rho_dot"], vecs["rho_ddot"], vecs["rho_dddot"]
        moving = bool(np.any(v0 != 0.0) or np.any(a0 != 0.0) or np.any(j0 != 0.0))
        if T == 0.0 and (moving or np.any(goal != start)):
            raise ValueError("T = 0.0 with a move or a moving start; bound: T > 0 unless start == goal at rest")
        pieces = []  # (t_begin, duration, coefficients in (t - t_begin) seconds, ascending, (deg+1, dim))
        if T_brake > 0.0:
            if T_ramp > 0.0:
                v1 = _ramp_velocity(v0, a0, j0, T_ramp)
                x1 = _velocity_piece(pieces, t0, T_ramp, start, v0, a0, j0, v1)
                zero = np.zeros_like(start)
                _velocity_piece(pieces, t0 + T_ramp, T_brake - T_ramp, x1, v1, zero, zero, zero)
            else:
                _velocity_piece(pieces, t0, T_brake, start, v0, a0, j0, np.zeros_like(start))
            stop = _stop_point(start, v0, a0, j0, T_brake, T_ramp)
            rest = T - T_brake
            if rest > 0.0:
                coef = _HERMITE7[0][:, None] * (goal - stop)[None, :]
                coef[0] += stop
                pieces.append((t0 + T_brake, rest, coef / rest ** np.arange(8)[:, None]))
            else:
                goal = stop  # a stop: the goal is where the brake ends
        else:
            stop = start
            if T > 0.0:
                coef = (_HERMITE7[0][:, None] * (goal - start)[None, :]
                        + _HERMITE7[1][:, None] * (T * v0)[None, :]
                        + _HERMITE7[2][:, None] * (T * T * a0)[None, :]
                        + _HERMITE7[3][:, None] * (T ** 3 * j0)[None, :])
                coef[0] += start
                pieces.append((t0, T, coef / T ** np.arange(8)[:, None]))
        derived = []
        for tb, dur, c in pieces:
            cs = [c]
            for _ in range(3):
                cs.append(cs[-1][1:] * np.arange(1, cs[-1].shape[0])[:, None])
            derived.append((tb, tb + dur, cs))
        for x in (start, goal, v0, a0, j0, stop):
            x.setflags(write=False)
        self.start, self.goal, self.rho_dot, self.rho_ddot, self.rho_dddot = start, goal, v0, a0, j0
        self.T, self.t0, self.t_end, self.T_brake, self.stop_point = T, t0, t0 + T, T_brake, stop
        self.T_ramp = T_ramp
        self._pieces = derived

    def __repr__(self) -> str:
        return (f"Motion(start={self.start.tolist()}, goal={self.goal.tolist()}, T={self.T!r}, t0={self.t0!r}, "
                f"rho_dot={self.rho_dot.tolist()}, rho_ddot={self.rho_ddot.tolist()}, "
                f"rho_dddot={self.rho_dddot.tolist()}, T_brake={self.T_brake!r}, "
                f"T_ramp={self.T_ramp!r})")

    def state(self, t):
        """Position, velocity, acceleration and jerk at time(s) t.

        Parameters
        ----------
        t : float or array_like, shape (...)
            Time(s) in s.

        Returns
        -------
        pos, vel, acc, jerk : numpy.ndarray, shape (..., dim)
            In m, m/s, m/s^2 and m/s^3.
        """
        tt = np.asarray(t, dtype=np.float64)
        if not np.isfinite(tt).all():
            _raise_nonfinite("t", tt)
        dim = self.start.shape[0]
        shape = tt.shape + (dim,)
        out = [np.broadcast_to(self.start, shape).copy()] + [np.zeros(shape) for _ in range(3)]
        if tt.ndim == 0:
            self._fill_scalar(float(tt), out)
            return tuple(out)
        after = tt >= self.t_end
        out[0][after] = self.goal
        for tb, te, cs in self._pieces:
            mask = (tt >= tb) & (tt < te)
            if not mask.any():
                continue
            x = tt[mask] - tb
            for m, c in enumerate(cs):
                r = np.broadcast_to(c[-1], x.shape + (dim,)).copy()
                for row in c[-2::-1]:
                    r = r * x[:, None] + row
                out[m][mask] = r
        return tuple(out)

    def _fill_scalar(self, t: float, out: list) -> None:
        if t >= self.t_end:
            out[0][...] = self.goal
            return
        for tb, te, cs in self._pieces:
            if tb <= t < te:
                x = t - tb
                for m, c in enumerate(cs):
                    r = c[-1].copy()
                    for row in c[-2::-1]:
                        r = r * x + row
                    out[m][...] = r
                return

    def sample(self, t):
        """Position, velocity and acceleration at time(s) t, as :meth:`PointToPoint.sample`."""
        pos, vel, acc, _ = self.state(t)
        return pos, vel, acc

    def sample_floats(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """:meth:`sample` at one time t (s) as tuples of Python floats, as :meth:`PointToPoint.sample_floats`."""
        pos, vel, acc = self.sample(float(t))
        return tuple(pos.tolist()), tuple(vel.tolist()), tuple(acc.tolist())


def _ramp_velocity(v0, a0, j0, Tr):
    """Velocity at the end of the ramp of a two-part brake: ``v0 + Tr (a0/2 + Tr j0/12)`` (m/s)."""
    return v0 + Tr * (0.5 * a0 + (Tr / 12.0) * j0)


def _velocity_piece(pieces: list, tb: float, dur: float, x0, v0, a0, j0, v1):
    """Append the piece whose velocity is the quintic from (v0, a0, j0) to (v1, 0, 0) over ``dur``.

    ``V(sigma) = v0 E0 + v1 (1 - E0) + dur a0 E1 + dur^2 j0 E2``; position ``x0 + dur int V``.
    Returns the position at its end, ``x0 + dur ((v0 + v1)/2 + dur a0/10 + dur^2 j0/120)``.
    """
    vel = (v0[None, :] * _HERMITE5[0][:, None] + (dur * a0)[None, :] * _HERMITE5[1][:, None]
           + (dur * dur * j0)[None, :] * _HERMITE5[2][:, None])
    vel = vel + v1[None, :] * (np.eye(6)[0] - _HERMITE5[0])[:, None]
    pos = np.vstack([x0[None, :], dur * vel / np.arange(1, 7)[:, None]])
    pieces.append((tb, dur, pos / dur ** np.arange(7)[:, None]))
    return x0 + dur * (0.5 * (v0 + v1) + (dur / 10.0) * a0 + (dur * dur / 120.0) * j0)


def _stop_point(p, v, a, j, Tb, Tr=0.0):
    """Where the brake from (p, v, a, j) stops (see :class:`Motion`); arrays (..., dim), Tb, Tr (...)."""
    Tb = np.asarray(Tb, dtype=np.float64)[..., None] if np.ndim(Tb) else Tb
    Tr = np.asarray(Tr, dtype=np.float64)[..., None] if np.ndim(Tr) else Tr
    first = np.where(Tr > 0.0, Tr, Tb)
    v1 = np.where(Tr > 0.0, _ramp_velocity(v, a, j, Tr), 0.0)
    return p + first * (0.5 * (v + v1) + (first / 10.0) * a + (first * first / 120.0) * j) \
        + (Tb - Tr) * np.where(Tr > 0.0, 0.5 * v1, 0.0)


def _heptic_jerk(tau: float) -> float:
    """s'''(tau) = 840 tau (1 - tau)(1 - 5 tau + 5 tau^2), 0 outside (0, 1)."""
    if tau <= 0.0 or tau >= 1.0:
        return 0.0
    return 840.0 * tau * (1.0 - tau) * (1.0 - 5.0 * tau + 5.0 * tau * tau)


def motion_state(trajectory, t: float):
    """Position, velocity, acceleration and jerk of a :class:`PointToPoint` or :class:`Motion` at t.

    Parameters
    ----------
    trajectory : PointToPoint or Motion
    t : float
        Time in s.

    Returns
    -------
    pos, vel, acc, jerk : numpy.ndarray, shape (dim,)
        m, m/s, m/s^2, m/s^3.
    """
    if isinstance(trajectory, Motion):
        return trajectory.state(float(t))
    if not isinstance(trajectory, PointToPoint):
        raise ValueError(f"trajectory is a {type(trajectory).__name__}; expected a PointToPoint or Motion")
    pos, vel, acc = trajectory.sample(float(t))
    inv_t = trajectory._inv_T
    jerk = trajectory._delta * (_heptic_jerk((float(t) - trajectory.t0) * inv_t) * inv_t ** 3)
    return pos, vel, acc, jerk


class _Segments:
    """The per-segment data a replanning search needs, as arrays over K segments.

    The limits are measured in joint space per mode: ``"exact"`` decodes, ``||M_P^-1 x||_inf``;
    ``"paper"`` uses the paper's bound ``||M_P^-1||_2 ||x||_2`` (``sqrt(n/2) ||x||_2`` for a
    symmetric layout), which for a straight line is eqs.
    ``eq:kinematic_constraints_relation_vmax``/``_amax`` and never below the decoded value. Every
    profile's velocity and acceleration are sums ``sum_i c_i(T) b_i(tau)`` of fixed basis
    polynomials, so the state is mapped to joint space once (``"exact"``: the decoded rows, zero
    padded to the largest n; ``"paper"``: the two Clarke components) and a whole batch of candidate
    durations costs one matrix product with the basis values on the tau grid.
    """

    def __init__(self, positions, goals, velocities, accelerations, jerks, layouts, v_max, a_max, mode):
        s, g, layouts = _check_plan_inputs(positions, goals, layouts)
        if mode not in _MODES:
            raise ValueError(f"mode = {mode!r}; expected one of {_MODES}")
        K = s.shape[0]
        state = []
        for name, x in (("velocities", velocities), ("accelerations", accelerations), ("jerks", jerks)):
            x = np.zeros_like(s) if x is None else np.array(x, dtype=np.float64)
            if x.shape != s.shape:
                raise _shape_error(name, x, f"{s.shape} (the shape of positions)")
            if not np.isfinite(x).all():
                _raise_nonfinite(name, x)
            state.append(x)
        self.K, self.mode, self.layouts = K, mode, layouts
        self.p, self.g = s, g
        self.v, self.a, self.j = state
        self.v_max = np.broadcast_to(validate_scalar("v_max", v_max, minimum=0.0, strict=True), (K,)).astype(float)
        self.a_max = np.broadcast_to(validate_scalar("a_max", a_max, minimum=0.0, strict=True), (K,)).astype(float)
        self.moving = np.any((self.v != 0.0) | (self.a != 0.0) | (self.j != 0.0), axis=-1)
        if mode == "exact":
            n_max = max(layout.n for layout in layouts)
            decoders = np.zeros((K, n_max, 2))
            for k, layout in enumerate(layouts):
                decoders[k, :layout.n] = layout.decoder
            self._map = lambda x: np.einsum("kjc,kc->kj", decoders, x)   # (K, 2) -> (K, n_max)
        else:
            self._map = lambda x: x
        self.norms = np.array([layout.decoder_norm for layout in layouts])
        self.step, self.jv, self.ja, self.jj = (self._map(x) for x in (g - s, self.v, self.a, self.j))

    def joint_norm(self, x: np.ndarray) -> np.ndarray:
        """Joint magnitude of one Clarke vector per segment, (K, 2) -> (K,) (per mode)."""
        y = self._map(x)
        return np.abs(y).max(axis=-1) if self.mode == "exact" else np.hypot(y[:, 0], y[:, 1]) * self.norms

    def _peak(self, coef: np.ndarray, basis: np.ndarray, refine: bool) -> np.ndarray:
        """Peak joint magnitude of ``sum_i coef[..., i] basis[i]``: coef (..., K, c, B), basis (B, N)."""
        y = coef @ basis                                        # (..., K, c, N)
        if self.mode == "exact":
            y = np.abs(y)
            return (_refined_max(y) if refine else y.max(axis=-1)).max(axis=-1)
        y = np.hypot(y[..., 0, :], y[..., 1, :])
        return (_refined_max(y) if refine else y.max(axis=-1)) * self.norms

    def _ratio(self, cv, bv, ca, ba, points: int) -> np.ndarray:
        refine = points == VERIFY_POINTS  # the peaks between samples count on the verification grid
        return np.maximum(self._peak(cv, bv, refine) / self.v_max, self._peak(ca, ba, refine) / self.a_max)

    def direct(self, T: np.ndarray, points: int = SEARCH_POINTS) -> np.ndarray:
        """Limit ratio (peak / limit, worst of velocity and acceleration) of the direct heptic for
        durations T (..., K) s, each segment its own; returns (..., K)."""
        _, d1, d2, _, _ = _Grids.get(points)  # basis rows H, B1, B2, B3: first and second derivative
        T = T[..., None, None]                # (..., K, 1, 1)
        terms = (self.step[..., None], self.jv[..., None], self.ja[..., None], self.jj[..., None])
        cv = np.concatenate(np.broadcast_arrays(terms[0] / T, terms[1] + 0 * T, terms[2] * T, terms[3] * T * T),
                            axis=-1)
        ca = np.concatenate(np.broadcast_arrays(terms[0] / (T * T), terms[1] / T, terms[2] + 0 * T, terms[3] * T),
                            axis=-1)
        return self._ratio(cv, d1, ca, d2, points)

    def brake(self, Tb: np.ndarray, points: int = SEARCH_POINTS) -> np.ndarray:
        """Limit ratio of the one-part braking quintic for durations Tb (..., K) s."""
        _, _, _, e0, e1 = _Grids.get(points)   # rows E0, E1, E2 and their derivatives
        Tb = Tb[..., None, None]
        v, a, j = self.jv[..., None], self.ja[..., None], self.jj[..., None]
        cv = np.concatenate(np.broadcast_arrays(v + 0 * Tb, a * Tb, j * Tb * Tb), axis=-1)
        ca = np.concatenate(np.broadcast_arrays(v / Tb, a + 0 * Tb, j * Tb), axis=-1)
        return self._ratio(cv, e0, ca, e1, points)

    def ramp(self, Tr: np.ndarray, points: int = SEARCH_POINTS):
        """Limit ratio of the ramp of a two-part brake for durations Tr (..., K), and the time the
        second part then needs, ``15/8 |v1|_joint / a_max`` (its peak deceleration is a_max).

        Returns (ratio (..., K), T_second (..., K) s); the ratio includes ``|v1|_joint / v_max``.
        """
        _, _, _, e0, e1 = _Grids.get(points)
        Trr = Tr[..., None, None]
        v, a, j = self.jv[..., None], self.ja[..., None], self.jj[..., None]
        v1 = _ramp_velocity(v, a, j, Trr)                      # (..., K, c, 1)
        ones = np.ones((1, e0.shape[1]))
        cv = np.concatenate(np.broadcast_arrays(v - v1, a * Trr, j * Trr * Trr, v1), axis=-1)
        ca = np.concatenate(np.broadcast_arrays((v - v1) / Trr, a + 0 * Trr, j * Trr), axis=-1)
        ratio = self._ratio(cv, np.vstack([e0, ones]), ca, e1, points)
        v1n = (np.abs(v1[..., 0]).max(axis=-1) if self.mode == "exact"
               else np.hypot(v1[..., 0, 0], v1[..., 1, 0]) * self.norms)
        return np.maximum(ratio, v1n / self.v_max), (15.0 / 8.0) * v1n / self.a_max

    def rest_durations(self, starts: np.ndarray, t_user: float = 0.0) -> np.ndarray:
        """Closed-form rest-to-rest heptic durations from ``starts`` to the goals (eq. ``eq:duration``)."""
        return segment_durations(starts, self.g, self.layouts, self.v_max, self.a_max, t_user, self.mode)


def _first_feasible(candidates: np.ndarray, ok: np.ndarray, check, levels: int = SEARCH_LEVELS
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Per column: the smallest feasible value, refined on finer grids below the first feasible candidate.

    Between the last infeasible and the first feasible candidate, SEARCH_REFINE geometric points
    are checked at once, SEARCH_LEVELS times (each level narrows the bracket to one interval).

    candidates: (M,) increasing; ok: (M, K) feasibility; check(T (R, K)) -> (R, K) bool.
    Returns (T (K,), found (K,) bool); T is inf where no candidate is feasible.
    """
    M, K = ok.shape
    found = ok.any(axis=0)
    first = np.where(found, ok.argmax(axis=0), M - 1)
    hi = np.where(found, candidates[first], np.inf)
    refine = found & (first > 0)
    if refine.any():
        lo = np.where(refine, candidates[np.maximum(first - 1, 0)], 1.0)
        top = np.where(refine, hi, 2.0)
        steps = np.linspace(0.0, 1.0, SEARCH_REFINE)[:, None]
        for _ in range(levels):
            grid = lo * (top / lo) ** steps                  # (R, K), grid[-1] = top is feasible
            good = check(grid)
            good[-1] = True
            idx = good.argmax(axis=0)
            cols = np.arange(K)
            top = grid[idx, cols]
            lo = np.where(idx > 0, grid[np.maximum(idx - 1, 0), cols], lo)
        hi = np.where(refine, top, hi)
    return hi, found


def _fastest_brakes(seg: _Segments) -> tuple[np.ndarray, np.ndarray]:
    """Shortest braking time per segment whose brake stays within the limits (verified).

    A one-part brake (the quintic over T_b) where one meets the limits, else a two-part brake
    (ramp over T_r, then ``v1 E0``) with the shortest total; see :class:`Motion`.

    Returns (T_b (K,) s, 0 for a segment at rest; T_r (K,) s, 0 for a one-part brake; ok (K,)
    bool, False where no brake of the search range meets the limits: then the least violating one
    is returned).
    """
    Tb = np.zeros(seg.K)
    Tr = np.zeros(seg.K)
    ok = np.ones(seg.K, dtype=bool)
    if not seg.moving.any():
        return Tb, Tr, ok
    # scale: time to stop the current velocity at a_max, or to undo the current acceleration
    speed = seg.joint_norm(seg.v) / seg.a_max
    accel = np.sqrt(seg.joint_norm(seg.a) / seg.a_max * seg.v_max / seg.a_max)
    scale = np.maximum(np.maximum(speed, accel), 1e-6 * seg.v_max / seg.a_max)
    candidates = np.geomspace(1.0 / SEARCH_SPAN, 4.0, SEARCH_CANDIDATES)  # x scale
    ratios = seg.brake(candidates[:, None] * scale[None, :])               # (M, K)
    feasible = ratios <= 1.0 + LIMIT_REL_TOL
    best, found = _first_feasible(candidates, feasible, lambda f: seg.brake(f * scale[None, :]) <= 1.0 + LIMIT_REL_TOL)
    pending = seg.moving & found
    for stretch in VERIFY_STRETCH:  # verify all segments at once; a failure is stretched a little
        if not pending.any():
            break
        T_try = np.where(pending, best * stretch, 1.0) * scale
        good = pending & (seg.brake(T_try, VERIFY_POINTS) <= 1.0 + LIMIT_REL_TOL)
        Tb[good] = T_try[good]
        pending &= ~good
    ramp_candidates = np.geomspace(1e-6, 1.0, SEARCH_CANDIDATES)          # x scale
    for k in np.flatnonzero(seg.moving & (Tb == 0.0)):
        for nxt in candidates[found[k] & (candidates > best[k] * VERIFY_STRETCH[-1])]:
            T_try = np.full(seg.K, nxt * scale[k])
            if seg.brake(T_try, VERIFY_POINTS)[k] <= 1.0 + LIMIT_REL_TOL:
                Tb[k] = nxt * scale[k]
                break
        if Tb[k] > 0.0:
            continue
        ramps = ramp_candidates[:, None] * scale[None, :]
        r_ratio, second = seg.ramp(ramps)
        total = ramps[:, k] + second[:, k] * (1.0 + 1e-12)
        order = np.argsort(np.where(r_ratio[:, k] <= 1.0 + LIMIT_REL_TOL, total, np.inf))
        for m in order:
            if not r_ratio[m, k] <= 1.0 + LIMIT_REL_TOL:
                break
            verify, _ = seg.ramp(np.full(seg.K, ramps[m, k]), VERIFY_POINTS)
            if verify[k] <= 1.0 + LIMIT_REL_TOL:
                Tr[k], Tb[k] = ramps[m, k], total[m]
                break
        if Tb[k] == 0.0:  # nothing meets the limits: the least violating one-part brake
            Tb[k], ok[k] = candidates[int(np.argmin(ratios[:, k]))] * scale[k], False
    return Tb, Tr, ok




class Replan(tuple):
    """Result of :func:`replan` / :func:`stop`: ``(T, motions, T_own, T_brake, T_ramp, within_limits)``.

    Attributes
    ----------
    T : float
        Common duration (s): every segment is at rest at its goal at ``t0 + T``.
    motions : list of K Motion
    T_own : numpy.ndarray, shape (K,)
        Each segment's own shortest duration under the profile (s), unsynchronised (to ~1 %).
    T_brake : numpy.ndarray, shape (K,)
        Braking phase of each segment's motion (s), 0 where the direct heptic is used.
    T_ramp : numpy.ndarray, shape (K,)
        Ramp of a two-part brake (s), else 0.
    within_limits : bool
        True unless some segment's state admits no brake of the search range within the limits
        (then the least violating one is used); the tests search for such states and find none
        among the states the system reaches.
    """

    __slots__ = ()

    def __new__(cls, T, motions, T_own, T_brake, T_ramp, within_limits):
        return super().__new__(cls, (T, motions, T_own, T_brake, T_ramp, within_limits))

    T = property(lambda self: self[0])
    motions = property(lambda self: self[1])
    T_own = property(lambda self: self[2])
    T_brake = property(lambda self: self[3])
    T_ramp = property(lambda self: self[4])
    within_limits = property(lambda self: self[5])


def replan(positions, goals, layouts, v_max, a_max, velocities=None, accelerations=None, jerks=None,
           t_user=0.0, mode="paper", t0=0.0) -> Replan:
    """Synchronised moves of K segments from their current (moving) state to rest at new goals.

    Each segment k starts at its current position, velocity, acceleration and jerk (so position,
    velocity, acceleration and jerk are continuous at t0) and ends at rest at its goal at
    ``t0 + T``, the same T for all segments; the decoded joint velocity and acceleration of every
    segment stay within v_max and a_max for the segment's real layout, in both modes (``"exact"``:
    ``||M_P^-1 x'||_inf <= v_max``; ``"paper"``: the paper's conservative mapping generalised
    to curved paths, ``||M_P^-1||_2 ||x'||_2 <= v_max``, which is eqs.
    ``eq:kinematic_constraints_relation_vmax``/``_amax`` for a straight line; likewise for x'').
    Clarke coordinates decode to joint values on the manifold whatever the path, so leaving the
    straight line keeps every setpoint valid.

    The profile of each segment (:class:`Motion`) is the paper's heptic with its boundary
    conditions generalised to a non-zero initial state (direct), or, where that cannot meet the
    limits at the common T (a polynomial from a fast state must first undo its velocity and
    overshoots), a braking quintic in velocity (the fastest brake that meets the limits) followed
    by the paper's rest-to-rest heptic to the goal.

    The search over T: the direct heptic's peaks are no longer the closed form of eq.
    ``eq:duration`` (its velocity mixes the step ``Delta/T`` with ``v0``, ``a0 T``, ``j0 T^2``),
    and its feasible durations need not be an interval: too short overshoots with the step, too
    long with the initial acceleration. The fallback (brake, then heptic) is feasible for every
    ``T >= T2_k = T_brake,k + T_heptic(stop point -> goal)``, so every segment is feasible at
    ``T_hi = max(T2_k, t_user)``. The search evaluates the limits of all segments at
    SEARCH_CANDIDATES geometric durations in ``[T_hi/SEARCH_SPAN, T_hi]`` at once (vectorised over
    SEARCH_POINTS values of tau), takes the first duration at
    which every segment has a feasible profile, refines below it (SEARCH_LEVELS finer grids), and
    verifies the result on VERIFY_POINTS (stretched by VERIFY_STRETCH, then the next candidate,
    if that fails; ``T_hi`` always passes). The fastest brake is found the same way. For K segments all at rest this is exactly
    :func:`plan` (the closed form).

    Parameters
    ----------
    positions, goals : array_like, shape (K, 2)
        Current Clarke coordinates and goals ``[re, im]`` in m.
    layouts : sequence of K JointLayout
    v_max, a_max : float or array_like, shape (K,)
        Joint limits in m/s and m/s^2, > 0.
    velocities, accelerations, jerks : array_like, shape (K, 2), optional
        Current Clarke velocity (m/s), acceleration (m/s^2) and jerk (m/s^3); zero by default.
        Within the limits (a state the system can reach).
    t_user : float
        Minimum duration in s, >= 0.
    mode : {"paper", "exact"}
    t0 : float
        Start time in s (the switch).

    Returns
    -------
    Replan
        ``(T, motions, T_own, T_brake, T_ramp, within_limits)``.

    Examples
    --------
    >>> layouts = [JointLayout.symmetric(5, 0.01)] * 2
    >>> r = replan([[0.002, 0.0], [0.0, 0.0]], [[0.0, 0.01], [0.005, 0.0]], layouts, 0.01, 0.01,
    ...            velocities=[[0.004, 0.0], [0.0, 0.0]])
    >>> [m.t_end == r.T for m in r.motions], r.within_limits
    ([True, True], True)
    """
    seg = _Segments(positions, goals, velocities, accelerations, jerks, layouts, v_max, a_max, mode)
    t_user = float(validate_scalar("t_user", t_user, minimum=0.0))
    t0 = float(validate_scalar("t0", t0))
    if not seg.moving.any():                            # from rest: the closed form, as plan()
        own = seg.rest_durations(seg.p, t_user)
        T = float(np.max(own))
        motions = [Motion(seg.p[k], seg.g[k], T, t0) for k in range(seg.K)]
        return Replan(T, motions, own, np.zeros(seg.K), np.zeros(seg.K), True)
    Tb, Tr, brake_ok = _fastest_brakes(seg)
    stops = _stop_point(seg.p, seg.v, seg.a, seg.j, Tb, Tr)
    T2 = Tb + seg.rest_durations(stops)                 # the fallback is feasible for T >= T2
    T_hi = float(max(np.max(T2), t_user))
    # the closed-form bounds are candidates too, so a bound that binds is met exactly
    candidates = np.unique(np.concatenate([np.geomspace(T_hi / SEARCH_SPAN, T_hi, SEARCH_CANDIDATES),
                                           T2[T2 >= T_hi / SEARCH_SPAN], [max(t_user, T_hi / SEARCH_SPAN)]]))

    def feasible(T):  # T (..., K) -> (..., K) bool: some profile of segment k meets the limits at T
        direct = seg.moving & (seg.direct(T) <= 1.0 + LIMIT_REL_TOL)
        return direct | (T >= T2)

    own_ok = feasible(np.broadcast_to(candidates[:, None], (candidates.size, seg.K)))
    own, _ = _first_feasible(candidates, own_ok, feasible, levels=1)  # informational: ~1 % resolution
    own = np.maximum(np.minimum(own, T2), t_user)
    all_ok = own_ok.all(axis=1, keepdims=True) & (candidates[:, None] >= t_user)
    sync, _ = _first_feasible(candidates, all_ok, lambda T: feasible(np.broadcast_to(T, (T.shape[0], seg.K)))
                              .all(axis=1, keepdims=True) & (T >= t_user))
    T_first = max(float(sync[0]), t_user)
    tries = sorted({min(T_first * x, T_hi) for x in VERIFY_STRETCH}
                   | set(candidates[candidates > T_first * VERIFY_STRETCH[-1]].tolist()))
    for T in tries:  # T_hi is the last: there every segment has its fallback
        T_vec = np.full(seg.K, T)
        direct = seg.moving & (seg.direct(T_vec) <= 1.0 + LIMIT_REL_TOL)
        direct &= seg.direct(T_vec, VERIFY_POINTS) <= 1.0 + LIMIT_REL_TOL
        if np.all(direct | (T >= T2)):
            break
    else:
        T, direct = T_hi, np.zeros(seg.K, dtype=bool)
    brakes = np.where(direct | ~seg.moving, 0.0, Tb)
    ramps = np.where(brakes > 0.0, Tr, 0.0)
    motions = [Motion(seg.p[k], seg.g[k], T, t0, seg.v[k], seg.a[k], seg.j[k], T_brake=brakes[k],
                      T_ramp=ramps[k]) for k in range(seg.K)]
    within = bool(np.all(brake_ok | (brakes == 0.0)))
    return Replan(float(T), motions, np.minimum(own, T), brakes, ramps, within)


def stop(positions, layouts, v_max, a_max, velocities=None, accelerations=None, jerks=None,
         mode="paper", t0=0.0) -> Replan:
    """Bring every segment to rest as fast as the limits allow (each with its fastest brake).

    Each moving segment brakes with the shortest braking quintic (:class:`Motion`, ``T_brake``)
    that keeps its joints within v_max / a_max (mode as in :func:`replan`) and stays at its stop
    point; ``T`` is the longest brake, so the plan ends when the last segment is at rest.

    Parameters
    ----------
    positions : array_like, shape (K, 2)
        Current Clarke coordinates in m.
    layouts, v_max, a_max, velocities, accelerations, jerks, mode, t0
        As in :func:`replan`.

    Returns
    -------
    Replan
        Goals are the stop points (``motion.goal``); ``T_own == T_brake``.

    Examples
    --------
    >>> r = stop([[0.0, 0.0]], [JointLayout.symmetric(5, 0.01)], 0.01, 0.01, velocities=[[0.002, 0.0]])
    >>> bool(r.T == r.T_brake[0] > 0), float(r.motions[0].sample(r.T)[1][0])
    (True, 0.0)
    """
    seg = _Segments(positions, positions, velocities, accelerations, jerks, layouts, v_max, a_max, mode)
    t0 = float(validate_scalar("t0", t0))
    Tb, Tr, ok = _fastest_brakes(seg)
    T = float(np.max(Tb))
    stops = _stop_point(seg.p, seg.v, seg.a, seg.j, Tb, Tr)
    motions = [Motion(seg.p[k], stops[k], T, t0, seg.v[k], seg.a[k], seg.j[k], T_brake=Tb[k], T_ramp=Tr[k])
               if seg.moving[k] else Motion(seg.p[k], seg.p[k], T, t0) for k in range(seg.K)]
    return Replan(T, motions, Tb.copy(), Tb, Tr, bool(ok.all()))
