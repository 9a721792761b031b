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

    __slots__ = ("start", "goal", "T", "t0", "t_end", "_delta", "_inv_T")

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
            if not math.isfinite(t):
                raise ValueError(f"t = {t!r} is not finite (bound: a finite float)")
            tau = min(max((t - self.t0) * inv_t, 0.0), 1.0)
            t2 = tau * tau
            om = 1.0 - tau
            s = t2 * t2 * (35.0 + tau * (-84.0 + tau * (70.0 - 20.0 * tau)))
            ds = 140.0 * t2 * tau * om * om * om
            dds = 420.0 * t2 * om * om * (1.0 - 2.0 * tau)
        else:
            tau = (np.asarray(t, dtype=np.float64) - self.t0) * inv_t
            s, ds, dds = heptic(tau)  # validates finiteness
            s, ds, dds = s[..., None], ds[..., None], dds[..., None]
        return self.start + delta * s, delta * (ds * inv_t), delta * (dds * (inv_t * inv_t))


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
    modes = tuple(m.value for m in PlanMode)
    if mode not in modes:
        raise ValueError(f"mode = {mode!r}; expected one of {modes}")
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
