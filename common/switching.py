"""Rate-limited hand-over of a Clarke setpoint from one source to another (the paper's switch).

When a controller switches its setpoint source (trajectory <-> external), the new source is
generally somewhere else and moving differently. :class:`SetpointBlend` carries the setpoint from
where it was to the new source with a second-order rate limiter: the setpoint velocity stays within
``v_lim`` and changes by at most ``a_lim * dt`` per tick, with a braking curve sqrt(2 a |e|) so it
arrives without overshoot, then hands over to the source unchanged.

Joint-space bound: a decoded joint velocity is rho_dot_i = row_i(M_P^-1) . rho_bar_dot, and
|row_i| = d_i / d_ref, so limiting |rho_bar_dot| <= v_max * d_ref / max_i d_i keeps every joint
within v_max (likewise for the acceleration). :func:`clarke_limits` gives these bounds.
"""

from __future__ import annotations

import numpy as np

CONVERGED_M = 1e-7
"""The blend hands over once the setpoint is within this distance (m) of the source."""


def clarke_limits(layout, v_max: float, a_max: float) -> tuple[float, float]:
    """Norm bounds (m/s, m/s^2) on Clarke velocity/acceleration that keep every joint within limits."""
    gain = float(np.max(np.linalg.norm(layout.decoder, axis=1)))
    return v_max / gain, a_max / gain


class SetpointBlend:
    """Second-order rate limiter from the current setpoint to a moving target (Clarke, m).

    Parameters
    ----------
    v_lim, a_lim : bounds on |rho_bar_dot| (m/s) and |rho_bar_ddot| (m/s^2).
    dt : tick (s).
    """

    def __init__(self, v_lim: float, a_lim: float, dt: float) -> None:
        if v_lim <= 0 or a_lim <= 0 or dt <= 0:
            raise ValueError(f"SetpointBlend: v_lim={v_lim}, a_lim={a_lim}, dt={dt} must all be > 0")
        self.v_lim, self.a_lim, self.dt = v_lim, a_lim, dt
        self.active = False
        self.pos = np.zeros(2)
        self.vel = np.zeros(2)

    def start(self, pos: np.ndarray, vel: np.ndarray) -> None:
        """Begin a hand-over from the setpoint currently in use (position m, velocity m/s)."""
        self.pos = np.array(pos, dtype=float)
        self.vel = np.array(vel, dtype=float)
        speed = np.linalg.norm(self.vel)
        if speed > self.v_lim:
            self.vel *= self.v_lim / speed
        self.active = True

    def follow(self, target_pos: np.ndarray, target_vel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One tick toward the target; returns (pos, vel, acc). Passes the target through once done."""
        target_pos = np.asarray(target_pos, dtype=float)
        target_vel = np.asarray(target_vel, dtype=float)
        if not self.active:
            return target_pos, target_vel, np.zeros(2)
        e = target_pos - self.pos
        dist = float(np.hypot(*e))
        # approach speed from the braking curve, one tick of braking margin for the discrete step
        approach = max(0.0, np.sqrt(2.0 * self.a_lim * dist) - self.a_lim * self.dt)
        approach = min(approach, dist / self.dt)
        v_des = target_vel + (e / dist * approach if dist > 0 else 0.0)
        speed = float(np.hypot(*v_des))
        if speed > self.v_lim:
            v_des = v_des * (self.v_lim / speed)
        dv = v_des - self.vel
        dv_norm = float(np.hypot(*dv))
        if dv_norm > self.a_lim * self.dt:
            dv = dv * (self.a_lim * self.dt / dv_norm)
        acc = dv / self.dt
        self.vel = self.vel + dv
        self.pos = self.pos + self.vel * self.dt
        rel_v = float(np.hypot(*(target_vel - self.vel)))
        if float(np.hypot(*(target_pos - self.pos))) < CONVERGED_M and rel_v <= self.a_lim * self.dt:
            self.active = False
            return target_pos, target_vel, acc
        return self.pos.copy(), self.vel.copy(), acc
