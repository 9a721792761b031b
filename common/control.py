"""Controller on the manifold: P (or PD) with pre-compensation on Clarke coordinates.

Reading of the paper (section VI and the demonstration, section VII): "two independent P
controllers with pre-compensation [Morin & Samson] acting on the difference between the measured
and desired Clarke coordinates". We read *pre-compensation* as a feed-forward of the desired
trajectory that inverts the known actuator lag: each actuator is a first-order lag (PT1)
``tau x' = u - x``, whose exact inverse along a desired path ``x_d`` is ``u = x_d + tau x_d'``.
Adding proportional feedback on the error gives

    u = rho_d + tau_ff rho_dot_d + K_P (rho_d - rho_m) [+ K_D (rho_dot_d - rho_dot_m)]

With ``tau_ff`` equal to the actuators' time constant the continuous-time tracking error obeys
``tau e' = -(I + K_P) e``: it decays with rate (1 + k_p)/tau from any initial error and does not
build up along the trajectory (a plain P controller lags by ``tau v / (1 + k_p)``). With the
exact zero-order-hold PT1 a residual lag of about ``dt/2 * v`` remains. The output is a Clarke
vector, so its decoded joint command lies on the manifold whatever the noise ("always feasible").

The controller is stateless apart from its gains: a restarted controller produces the same
command from the same inputs, so it resumes without a jump. Array rule: see :mod:`common.clarke`.
"""

from __future__ import annotations

import numpy as np

from .clarke import _check_finite, _raise_nonfinite, _shape_error, validate_scalar

__all__ = ["ClarkeController"]


def _gain(name: str, value):
    """Return (scalar gain or None, 2x2 matrix or None)."""
    g = np.asarray(value, dtype=np.float64)
    if g.shape == ():
        return float(validate_scalar(name, g, minimum=0.0)), None
    if g.shape != (2, 2):
        raise _shape_error(name, g, "() (scalar, >= 0) or (2, 2) (full gain matrix)")
    if not np.isfinite(g).all():
        _raise_nonfinite(name, g)
    g = g.copy()
    g.setflags(write=False)
    return None, g


class ClarkeController:
    """P/PD controller with pre-compensation on Clarke coordinates.

    ``u = rho_d + tau_ff * rho_dot_d + K_P (rho_d - rho_m) + K_D (rho_dot_d - rho_dot_m)``,
    then radial saturation ``u <- u * min(1, r_max/|u|)`` (keeps the bending direction theta).
    See the module docstring for the reading of the paper's "P controller with pre-compensation".

    Parameters
    ----------
    kp : float or array_like, shape (2, 2)
        Proportional gain (dimensionless): scalar ``k_p >= 0`` (``K_P = k_p I``, Table I: 10) or a
        full 2x2 matrix acting on ``[re, im]``.
    kd : float or array_like, shape (2, 2)
        Derivative gain in s (scalar >= 0 or 2x2). Used only when ``rho_dot_m`` is given.
    tau_ff : float
        Feed-forward time constant in s, >= 0; set it to the actuators' PT1 time constant
        (Table I demonstration: 0.2 s) to pre-compensate the lag, 0 for a plain P controller.
    r_max : float, optional
        Largest command modulus ``|u|`` in m (> 0), i.e. ``d_ref * phi_max`` of the command.

    Examples
    --------
    >>> ctrl = ClarkeController(kp=10.0, tau_ff=0.2)
    >>> ctrl.update([0.01, 0.0], [0.005, 0.0], [0.009, 0.0]).round(12).tolist()
    [0.021, 0.0]
    """

    __slots__ = ("kp", "kd", "tau_ff", "r_max", "_kp_s", "_kp_m", "_kd_s", "_kd_m")

    def __init__(self, kp, kd=0.0, tau_ff=0.0, r_max=None):
        self._kp_s, self._kp_m = _gain("kp", kp)
        self._kd_s, self._kd_m = _gain("kd", kd)
        self.kp = self._kp_s if self._kp_m is None else self._kp_m
        self.kd = self._kd_s if self._kd_m is None else self._kd_m
        self.tau_ff = float(validate_scalar("tau_ff", tau_ff, minimum=0.0))
        self.r_max = (None if r_max is None
                      else float(validate_scalar("r_max", r_max, minimum=0.0, strict=True)))

    def __repr__(self) -> str:
        kp = self.kp if self._kp_m is None else self._kp_m.tolist()
        kd = self.kd if self._kd_m is None else self._kd_m.tolist()
        return (f"ClarkeController(kp={kp!r}, kd={kd!r}, tau_ff={self.tau_ff!r}, "
                f"r_max={self.r_max!r})")

    def update_one(self, rho_d: tuple[float, float], rho_dot_d: tuple[float, float],
                   rho_m: tuple[float, float]) -> tuple[float, float]:
        """:meth:`update` for one step without a measured velocity, without the checks: the
        per-tick path of a service whose inputs are Clarke float pairs (m, m/s) known to be
        finite (decoded messages); the command u (m) as a float pair.

        The same operations in the same order as :meth:`_law`, on Python floats (a fifth of the
        instructions of numpy's ufuncs on 2-vectors), so the same command to the bit; the norm of
        the saturation is numpy's ``hypot``, as there (``math.hypot`` may round differently)."""
        rdx, rdy = rho_d
        vdx, vdy = rho_dot_d
        rmx, rmy = rho_m
        ex, ey = rdx - rmx, rdy - rmy
        tau = self.tau_ff
        if self._kp_m is None:
            kp = self._kp_s
            ux, uy = rdx + tau * vdx + kp * ex, rdy + tau * vdy + kp * ey
        else:
            (k00, k01), (k10, k11) = self._kp_m.tolist()
            ux, uy = rdx + tau * vdx + (ex * k00 + ey * k01), rdy + tau * vdy + (ex * k10 + ey * k11)
        if self.r_max is not None:
            scale = self.r_max / max(float(np.hypot(ux, uy)), self.r_max)
            ux, uy = ux * scale, uy * scale
        return ux, uy

    def update(self, rho_d, rho_dot_d, rho_m, rho_dot_m=None):
        """Compute the Clarke command for one (or a batch of) control step(s).

        Parameters
        ----------
        rho_d : array_like, shape (..., 2)
            Desired Clarke coordinates ``[re, im]`` in m.
        rho_dot_d : array_like, shape (..., 2)
            Desired Clarke velocity in m/s.
        rho_m : array_like, shape (..., 2)
            Measured Clarke coordinates in m (e.g. ``layout.encode(measured joints)``).
        rho_dot_m : array_like, shape (..., 2), optional
            Measured Clarke velocity in m/s. None: no velocity measurement, the derivative term
            is omitted (the paper does not use measured velocities because of the noise).

        Returns
        -------
        numpy.ndarray, shape broadcast(...) + (2,)
            Command ``u`` in Clarke coordinates (m); decode it with the segment's layout.

        Raises
        ------
        ValueError
            A last axis not of length 2, shapes that do not broadcast, or NaN/inf.
        """
        rd = np.asarray(rho_d, dtype=np.float64)
        vd = np.asarray(rho_dot_d, dtype=np.float64)
        rm = np.asarray(rho_m, dtype=np.float64)
        vm = None if rho_dot_m is None else np.asarray(rho_dot_m, dtype=np.float64)
        for name, x in (("rho_d", rd), ("rho_dot_d", vd), ("rho_m", rm), ("rho_dot_m", vm)):
            if x is not None:
                if x.shape[-1:] != (2,):
                    raise _shape_error(name, x, "(..., 2) (last axis = [re, im])")
                _check_finite(name, x)
        try:
            return self._law(rd, vd, rm, vm)
        except ValueError:
            shapes = [np.shape(x) for x in (rd, vd, rm, vm) if x is not None]
            raise ValueError(f"rho_d, rho_dot_d, rho_m[, rho_dot_m] with shapes {shapes} do not "
                             f"broadcast") from None

    def _law(self, rd: np.ndarray, vd: np.ndarray, rm: np.ndarray, vm: np.ndarray | None) -> np.ndarray:
        """The control law and the radial saturation on validated float64 arrays (:meth:`update`;
        :meth:`update_one` spells it out on floats)."""
        err = rd - rm
        if self._kp_m is None:
            u = rd + self.tau_ff * vd + self._kp_s * err
        else:
            k = self._kp_m
            u = rd + self.tau_ff * vd + (err[..., 0:1] * k[:, 0] + err[..., 1:2] * k[:, 1])
        if vm is not None:
            derr = vd - vm
            if self._kd_m is None:
                u = u + self._kd_s * derr
            else:
                k = self._kd_m
                u = u + (derr[..., 0:1] * k[:, 0] + derr[..., 1:2] * k[:, 1])
        if self.r_max is not None:
            norm = np.hypot(u[..., 0], u[..., 1])
            u = u * (self.r_max / np.maximum(norm, self.r_max))[..., None]
        return u
