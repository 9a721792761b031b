"""Joint-exact second-order rate limiter for Clarke setpoints (the paper's source switch).

A controller's setpoint can become discontinuous: it switches its source (trajectory <->
external), a source starts or stops being held, or an external stream jumps or is faster than the
robot. :class:`SetpointLimiter` sits between the source and the control law. While the source is
a feasible continuation of what was last commanded it passes the source through **unchanged**
(``locked``); otherwise it steers its own state toward the source with a discrete time-optimal
tracking law and locks on again once it has caught up.

Limits are enforced **in joint space, exactly**: with the segment's decoder rows
``r_i = row_i(M_P^-1)`` (shape (n, 2)) the decoded joint velocity is ``r_i . rho_bar_dot``, so the
limiter keeps ``||M_P^-1 rho_bar_dot||_inf <= v_max`` and ``||M_P^-1 Delta rho_bar_dot||_inf <=
a_max dt`` on every tick (radial scaling into the feasible polygon keeps the direction). The
joint norm ``joint_norm(x) = max_i |r_i . x|`` is a norm for every valid (rank-2) layout, so the
triangle inequality holds and a budget can be split between the target's own acceleration and
the approach.

Tracking law (derived; Han's discrete time-optimal "fhan" in vector form, see
``tests/test_switching.py`` for the checks). In the frame moving with the target, the gap before
the step is ``g = (p_target - p_prev) - v_target dt``. The approach speed toward it is the largest
speed from which the limiter still stops on the target with braking ``A`` per tick under the
semi-implicit update ``v += dv; p += v dt``::

    s(|g|) = min(|g| / dt, (sqrt((A dt)^2 + 8 A |g|) - A dt) / 2)

(the braking curve ``|g| = A dt^2 m (m + 1) / 2`` at speed ``m A dt``; the first branch lands on
the target in one step), and the commanded velocity is ``v_target + s g/|g|``, clipped to
``v_max`` and to ``a_max dt`` of change. ``A`` is the acceleration left after the target's own
acceleration, in the direction of ``g``. A constant-velocity feasible target is reached exactly,
without overshoot, in finite time.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["SetpointLimiter", "GUARD_REL_TOL", "LOCK_M"]

GUARD_REL_TOL = 1e-6
"""Relative slack on v_max / a_max when checking that a source is a feasible continuation."""

LOCK_M = 1e-9
"""The limiter locks on (passes the source through) once within this distance (m) of it."""

BRAKE_FLOOR = 0.1
"""Smallest fraction of the acceleration budget kept for the approach when the target itself
accelerates hard (an infeasible target is then tracked with the clips doing the rest)."""


def _hyp(x: float, y: float) -> float:
    return math.hypot(x, y)


def _xy(v) -> tuple[float, float]:
    """A 2-vector (array or sequence) as two Python floats. The limiter computes on Python floats:
    the same IEEE operations as on numpy scalars, at a fraction of their cost per operation."""
    if type(v) is np.ndarray:
        x, y = v.tolist()
        return x, y
    return float(v[0]), float(v[1])


class SetpointLimiter:
    """Second-order, joint-exact rate limiter from the commanded setpoint to a moving source.

    Parameters
    ----------
    decoder : array_like, shape (n, 2)
        The segment's decoder ``M_P^-1`` (``layout.decoder``).
    v_max : float
        Joint velocity limit, m/s, > 0.
    a_max : float
        Joint acceleration limit, m/s^2, > 0.
    dt : float
        Tick, s, > 0.
    pos : array_like, shape (2,)
        Initial Clarke position (m), at rest.

    Attributes
    ----------
    pos, vel : tuple[float, float]
        The last output (m, m/s), as float pairs (what :meth:`step` returns).
    locked : bool
        True while the output equals the source (pass-through).
    limited : bool
        True if the last step clipped the velocity or the acceleration.

    Examples
    --------
    >>> lim = SetpointLimiter([[1.0, 0.0], [-0.5, 0.866], [-0.5, -0.866]], 0.01, 0.01, 0.01)
    >>> lim.start()                              # hand over to a source 1 mm away
    >>> for _ in range(200):
    ...     pos, vel, acc = lim.step((0.001, 0.0), (0.0, 0.0))
    >>> lim.locked, pos
    (True, (0.001, 0.0))
    """

    def __init__(self, decoder, v_max: float, a_max: float, dt: float, pos=(0.0, 0.0)) -> None:
        if not (v_max > 0 and a_max > 0 and dt > 0):
            raise ValueError(f"SetpointLimiter: v_max = {v_max!r}, a_max = {a_max!r}, dt = {dt!r}; "
                             f"bound: all > 0")
        rows = np.asarray(decoder, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != 2:
            raise ValueError(f"decoder has shape {rows.shape}; expected (n, 2)")
        self._rows = [(float(a), float(b)) for a, b in rows]
        self.v_max, self.a_max, self.dt = float(v_max), float(a_max), float(dt)
        self.pos = _xy(pos)
        self.vel = (0.0, 0.0)
        self.locked = True
        self.limited = False
        self._a_hand = self.a_max
        self._min_time_s = 0.0

    # ------------------------------------------------------------------ helpers
    def joint_norm(self, x: float, y: float) -> float:
        """``max_i |r_i . (x, y)|``: the largest decoded joint magnitude of the Clarke vector (x, y).

        In the unit of x and y (m, m/s or m/s^2); the decoder rows ``r_i`` are the constructor's.
        """
        norm = 0.0
        for a, b in self._rows:  # a loop, not max() over a generator: this runs several times a tick
            v = abs(a * x + b * y)
            if v > norm:
                norm = v
        return norm

    def stopping_point(self) -> tuple[float, float]:
        """Where the output comes to rest braking at a_max along its velocity (m, Clarke).

        ``pos + vel * joint_norm(vel) / (2 a_max)``: the continuous stopping distance
        ``|v|^2 / (2 A)`` with the direction's Clarke acceleration ``A = a_max / joint_norm(v_hat)``.
        """
        (px, py), (vx, vy) = self.pos, self.vel
        k = self.joint_norm(vx, vy) / (2.0 * self.a_max)
        return px + vx * k, py + vy * k

    def feasible(self, target_pos, target_vel) -> bool:
        """True if (target_pos, target_vel) may follow the last output within v_max and a_max."""
        return self._feasible(*_xy(target_pos), *_xy(target_vel))

    def _feasible(self, px: float, py: float, vx: float, vy: float) -> bool:
        """:meth:`feasible` of a target given as floats (m, m/s)."""
        tol = 1.0 + GUARD_REL_TOL
        p0x, p0y = self.pos
        v0x, v0y = self.vel
        v_lim, p_lim, a_lim = self.v_max * tol, self.v_max * self.dt * tol, self._a_hand * self.dt * tol
        dx, dy, dvx, dvy = px - p0x, py - p0y, vx - v0x, vy - v0y
        for a, b in self._rows:  # joint_norm(v) <= v_lim and joint_norm(dp) <= p_lim and ..., in one pass
            if abs(a * vx + b * vy) > v_lim or abs(a * dx + b * dy) > p_lim or abs(a * dvx + b * dvy) > a_lim:
                return False
        return True

    # ------------------------------------------------------------------ control
    def reset(self, pos, vel=(0.0, 0.0)) -> None:
        """Put the output at ``pos``/``vel`` (m, m/s) and lock (no limiting until the source jumps)."""
        self.pos = _xy(pos)
        self.vel = _xy(vel)
        self.locked = True
        self._a_hand = self.a_max

    def start(self, min_time_s: float = 0.0) -> None:
        """Begin a hand-over from the current output (the source changed).

        Parameters
        ----------
        min_time_s : float
            ``[external] switch_time_s``: if > 0, the hand-over acceleration is lowered to
            ``max(4 |gap| / T^2, 0.1 a_max, 2 joint_norm(a_target))`` (at most a_max), so that a
            rest-to-rest hand-over over the first step's gap takes about T or longer.
        """
        self.locked = False
        self._a_hand = self.a_max
        self._min_time_s = float(min_time_s)

    def step(self, target_pos, target_vel, target_acc=(0.0, 0.0)) -> tuple[tuple[float, float], ...]:
        """One tick toward the source; returns the output ``(pos, vel, acc)`` (m, m/s, m/s^2).

        Parameters
        ----------
        target_pos, target_vel, target_acc : array_like, shape (2,)
            The source's setpoint for this tick (Clarke, m, m/s, m/s^2).

        Returns
        -------
        pos, vel, acc : tuple[float, float]
            Float pairs. While locked they equal the source; otherwise ``pos = pos_prev + vel dt``,
            ``joint_norm(vel) <= v_max`` and ``joint_norm(acc) <= a_max``.
        """
        tp, tv, ta = _xy(target_pos), _xy(target_vel), _xy(target_acc)
        self.limited = False
        if self.locked:
            if self._feasible(*tp, *tv):
                self.pos, self.vel = tp, tv
                return tp, tv, ta
            self.locked = False
            self._a_hand = self.a_max
            self._min_time_s = 0.0
        dt = self.dt
        p0x, p0y = self.pos
        v0x, v0y = self.vel
        tpx, tpy = tp
        tvx, tvy = tv
        a_t = self.joint_norm(*ta)
        gx = tpx - p0x - tvx * dt
        gy = tpy - p0y - tvy * dt
        g = _hyp(gx, gy)
        if self._min_time_s > 0.0:  # first step of a slowed hand-over: size the acceleration
            T = self._min_time_s
            self._a_hand = min(self.a_max, max(4.0 * g / (T * T), BRAKE_FLOOR * self.a_max, 2.0 * a_t))
            self._min_time_s = 0.0
        a_hand = self._a_hand
        ux, uy = tvx, tvy
        if g > 0.0:
            nx, ny = gx / g, gy / g
            budget = max(a_hand - a_t, BRAKE_FLOOR * a_hand)
            A = budget / self.joint_norm(nx, ny)  # Clarke acceleration available along the gap
            s = min(g / dt, 0.5 * (math.sqrt((A * dt) ** 2 + 8.0 * A * g) - A * dt))
            ux += nx * s
            uy += ny * s
        speed = self.joint_norm(ux, uy)
        if speed > self.v_max:
            ux, uy = ux * (self.v_max / speed), uy * (self.v_max / speed)
            self.limited = True
        dvx, dvy = ux - v0x, uy - v0y
        dv = self.joint_norm(dvx, dvy)
        if dv > a_hand * dt:
            dvx, dvy = dvx * (a_hand * dt / dv), dvy * (a_hand * dt / dv)
            self.limited = True
        vx, vy = v0x + dvx, v0y + dvy
        px, py = p0x + vx * dt, p0y + vy * dt
        acc = (dvx / dt, dvy / dt)
        if _hyp(tpx - px, tpy - py) <= LOCK_M and self._feasible(tpx, tpy, tvx, tvy):
            self.locked = True  # caught up: the source itself is a feasible next output
            self._a_hand = self.a_max
            self.pos, self.vel = tp, tv
            return tp, tv, ta
        self.pos = (px, py)
        self.vel = (vx, vy)
        return self.pos, self.vel, acc
