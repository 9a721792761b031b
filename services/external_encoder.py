"""``clarkeflow encoder --segment k --external``: joint streams of another robot design -> setpoints.

The paper's encoder-decoder architecture as a user-facing input. An external framework streams
the joint values of *its* robot design (robot A) as ``Joints`` messages on
``clarke/<robot>/seg/<k>/joints/external``; this service turns them into ``Setpoint`` messages
for segment k of our robot (robot B) on ``seg/<k>/external/setpoint``. The controller uses them
once the segment's ``source`` is ``"external"``. Liveliness/Status/Errors name it ``external/<k>``.

Per message (:meth:`ExternalEncoderCore.step`, pure, no Zenoh):

1. **Layout of robot A**: the message's ``layout: {psi: [rad], d: [m]}`` if it carries one (the
   sender's design, cached while it does not change), else ``[external] psi``/``d`` of the
   config; neither: rejected. A rank-deficient layout (all joints on one line through the centre)
   is rejected with the reason from :class:`common.clarke.JointLayout`. ``q`` must have one value
   per joint of that layout (the message decoder already rejects a declared layout of another
   length, NaN/inf, garbage).
2. **Sender time** ``t`` (s, the sender's own clock, any origin) must increase. A message with a
   lower ``seq`` *and* a lower ``t`` than the previous one starts a new stream (the sender
   restarted: the velocity history is dropped); any other non-increasing ``t`` is rejected.
3. **Manifold**: joint values farther than ``[external] tolerance_m`` from robot A's manifold are
   projected (least squares; the encoder ``M_P,A`` is the pseudo-inverse) and reported **once per
   episode** on ``@errors``; the episode ends with the first input back within the tolerance.
4. **Encoder-decoder with rescaling** (clarke_math.md section 4):
   ``rho_bar_B = (d_ref,B / d_ref,A) M_P,A q`` preserves the bending angle phi and the bending
   plane theta (both designs share the base frame: psi = 0 on the same x axis). An input bending
   more than ``[external] phi_max`` is rejected.
5. **Velocity and acceleration**: a least-squares quadratic fit of ``rho_bar_B`` over the sender
   times of the last ``[external] velocity_window_s`` (linear with two samples, zero with one),
   evaluated at the newest sample; if the sender gives ``q_dot`` (m/s), its encoding is the
   velocity and a linear fit of those velocities the acceleration.
6. **Newest only**: every input enters the velocity fit, but of several inputs drained at once
   (a backlog after a stall) only the newest is published: the controller acts on the newest.
7. **Timestamps**: the setpoint's ``t`` is the sim time of the newest ``clock`` tick seen (0 before
   the first), ``seq`` counts this service's setpoints, ``stamp_ns`` is the wall clock at
   publication. Extra fields trace the input: ``input_seq``, ``input_t`` (sender time),
   ``input_stamp_ns``, ``projected``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from common.sampling import feasibility_error
from common.wire import messages as msg
from common.runtime.node import Node
from common.runtime.scheduling import Scheduling
from common.wire.outcome import Outcome
from common.wire.config import BusSettings
from common.clarke import JointLayout
from common.wire.config import Config

MAX_HISTORY = 64
"""At most this many samples enter the velocity fit (a fast sender's window is capped)."""


# --------------------------------------------------------------------------- velocity estimate

class VelocityEstimator:
    """Velocity and acceleration of a sampled Clarke stream (m/s, m/s^2) from its sender times.

    Parameters
    ----------
    window_s : float
        Samples with ``t_newest - t_i <= window_s`` enter the fit, s, > 0.

    Examples
    --------
    >>> est = VelocityEstimator(0.05)
    >>> for i in range(5):
    ...     t = 0.01 * i
    ...     v, a = est.add(t, np.array([0.001 + 0.002 * t + 0.5 * 0.004 * t * t, 0.0]))
    >>> np.round(v, 12).tolist(), np.round(a, 9).tolist()
    ([0.00216, 0.0], [0.004, 0.0])
    """

    def __init__(self, window_s: float) -> None:
        if not window_s > 0:
            raise ValueError(f"velocity_window_s = {window_s!r}; bound: > 0")
        self.window_s = float(window_s)
        self.reset()

    def reset(self) -> None:
        self.t: list[float] = []
        self.rho: list[np.ndarray] = []
        self.rho_dot: list[np.ndarray] = []

    def _trim(self) -> None:
        t_new = self.t[-1]
        while len(self.t) > MAX_HISTORY or (len(self.t) > 1 and t_new - self.t[0] > self.window_s):
            del self.t[0], self.rho[0], self.rho_dot[0]

    def add(self, t: float, rho: np.ndarray, rho_dot: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Add the sample at sender time ``t`` (s, increasing); return ``(rho_dot, rho_ddot)``.

        Parameters
        ----------
        t : float
            Sender time, s; strictly greater than the previous sample's.
        rho : numpy.ndarray, shape (2,)
            Clarke coordinates of the sample, m.
        rho_dot : numpy.ndarray, shape (2,), optional
            The sender's own velocity (m/s): used as is; the acceleration is then the slope of a
            linear fit of these velocities.
        """
        self.t.append(float(t))
        self.rho.append(np.asarray(rho, dtype=float))
        self.rho_dot.append(np.zeros(2) if rho_dot is None else np.asarray(rho_dot, dtype=float))
        self._trim()
        n = len(self.t)
        tau = np.asarray(self.t) - self.t[-1]  # <= 0, s
        if rho_dot is not None:
            if n < 2:
                return self.rho_dot[-1].copy(), np.zeros(2)
            coef = np.polyfit(tau / self.window_s, np.asarray(self.rho_dot), 1)
            return self.rho_dot[-1].copy(), coef[0] / self.window_s
        if n == 1:
            return np.zeros(2), np.zeros(2)
        if n == 2:
            return (self.rho[1] - self.rho[0]) / (self.t[1] - self.t[0]), np.zeros(2)
        x = tau / self.window_s  # scaled to O(1) for conditioning
        coef = np.polyfit(x, np.asarray(self.rho), 2)  # rows: x^2, x, 1
        return coef[1] / self.window_s, 2.0 * coef[0] / self.window_s ** 2


# --------------------------------------------------------------------------- the pure core

def layout_from_config(config: Config) -> JointLayout | None:
    """Robot A's layout from ``[external] psi/d`` (None if psi is empty); raises ValueError."""
    ext = config.external
    psi = [float(x) for x in ext.psi]
    if not psi:
        if ext.d:
            raise ValueError("[external] d is set but psi is empty: give both or neither")
        return None
    d = [float(x) for x in ext.d]
    if len(d) == 1:
        d = d * len(psi)
    if len(d) != len(psi):
        raise ValueError(f"[external] d has {len(d)} values; expected 1 or {len(psi)} (one per psi)")
    return JointLayout(psi, d, ext.d_ref or None)


class ExternalEncoderCore:
    """Joint values of robot A -> Clarke setpoints of robot B (see the module docstring).

    Parameters
    ----------
    layout_b : JointLayout
        Our segment's layout (robot B).
    tolerance_m : float
        Off-manifold residual of robot A's joints tolerated before projecting and reporting, m.
    phi_max : float
        Largest admissible bending angle, rad.
    window_s : float
        Velocity fit window, s.
    d_ref : float, optional
        Reference distance of robot A's layouts (m); None: the layout's default. It cancels in
        the rescaled latent (``M_P,A`` scales with d_ref,A), so only consistency matters.
    config_layout : JointLayout, optional
        Robot A's layout for messages that carry none.
    """

    def __init__(self, layout_b: JointLayout, *, tolerance_m: float, phi_max: float, window_s: float,
                 d_ref: float | None = None, config_layout: JointLayout | None = None) -> None:
        self.layout_b = layout_b
        self.tolerance_m = float(tolerance_m)
        self.phi_max = float(phi_max)
        self.d_ref = d_ref or None
        self.config_layout = config_layout
        self.estimator = VelocityEstimator(window_s)
        self._cache_key: tuple | None = None
        self._cache: JointLayout | None = None
        self.layout_source = "config" if config_layout is not None else "message"
        self.off_manifold = False
        self.last_seq = -1
        self.last_t = -math.inf
        self.out_seq = 0
        self.accepted = 0
        self.rejected = 0
        self.episodes = 0

    def _layout(self, joints: msg.Joints) -> JointLayout | str:
        if joints.layout is not None:
            key = (joints.layout["psi"], joints.layout["d"])
            if key != self._cache_key:
                try:
                    layout = JointLayout(joints.layout["psi"], joints.layout["d"], self.d_ref)
                except ValueError as e:
                    return f"layout: {e}"
                self._cache_key, self._cache = key, layout
            self.layout_source = "message"
            return self._cache
        if self.config_layout is None:
            return ("layout: the message carries no layout and none is configured "
                    "([external] psi/d); send layout: {psi: [rad], d: [m]}")
        self.layout_source = "config"
        return self.config_layout

    def _reject(self, out: Outcome, seq: int, reason: str) -> Outcome:
        self.rejected += 1
        return out.reject(reason, seq)

    def step(self, joints: msg.Joints, t_clock: float = 0.0, stamp_ns: int = 0) -> Outcome:
        """Encode one decoded ``Joints`` message of robot A.

        Parameters
        ----------
        joints : messages.Joints
            Already decoded (NaN/inf, garbage and a declared layout of the wrong length are
            rejected by the message decoder).
        t_clock : float
            Sim time of the newest clock tick (s), the output's ``t``.
        stamp_ns : int
            Wall clock for the output's ``stamp_ns``.

        Returns
        -------
        Outcome
            ``setpoint`` None when the input is rejected (``errors`` says why); an off-manifold
            input gives a setpoint *and*, at the start of its episode, one error.
        """
        out = Outcome()
        layout_a = self._layout(joints)
        if isinstance(layout_a, str):
            return self._reject(out, joints.seq, layout_a)
        q = np.asarray(joints.q, dtype=float)
        if q.shape != (layout_a.n,):
            return self._reject(out, joints.seq, f"q: expected {layout_a.n} joint values for the {self.layout_source} "
                                     f"layout, got {q.size}")
        new_stream = False
        if not joints.t > self.last_t:
            if joints.seq < self.last_seq:
                new_stream = True
            else:
                return self._reject(out, joints.seq, f"t: {joints.t!r} s (seq {joints.seq}) is not after the previous "
                                         f"input's t = {self.last_t!r} s (seq {self.last_seq})")
        r = float(layout_a.residual(q))
        projected = r > self.tolerance_m
        if projected and not self.off_manifold:
            self.episodes += 1
            out.reject(f"q: off robot A's manifold by {r:.3e} m (tolerance {self.tolerance_m:.1e} m): "
                       f"projected (least squares); reported once until the input is back on it", joints.seq)
        elif not projected and self.off_manifold:
            out.note(f"external input back on robot A's manifold (residual {r:.1e} m)")
        self.off_manifold = projected
        scale = self.layout_b.d_ref / layout_a.d_ref
        rho = layout_a.encode(q) * scale
        why = feasibility_error(rho, self.layout_b.d_ref, self.phi_max)
        if why:
            return self._reject(out, joints.seq, f"q: {why} ([external] phi_max)")
        if new_stream:
            self.estimator.reset()
            out.note(f"new external stream (seq {joints.seq} after {self.last_seq}, t {joints.t:g} s "
                     f"after {self.last_t:g} s): velocity history reset")
        rho_dot_in = None
        if joints.q_dot is not None:
            rho_dot_in = layout_a.encode(np.asarray(joints.q_dot, dtype=float)) * scale
        v, a = self.estimator.add(joints.t, rho, rho_dot_in)
        self.last_seq, self.last_t = joints.seq, joints.t
        self.out_seq += 1
        self.accepted += 1
        return out.put("external/setpoint",
                       msg.Setpoint(seq=self.out_seq, t=float(t_clock), stamp_ns=int(stamp_ns), rho=msg.vec2(rho),
                                    rho_dot=msg.vec2(v), rho_ddot=msg.vec2(a), source=msg.SetpointSource.EXTERNAL),
                       {"input_seq": joints.seq, "input_t": joints.t, "input_stamp_ns": joints.stamp_ns,
                        "projected": projected})

    def detail(self) -> dict[str, Any]:
        """Status detail: where robot A's layout comes from, counts, the projection state."""
        return {"layout": self.layout_source, "accepted": self.accepted, "rejected": self.rejected,
                "projecting": self.off_manifold, "off_manifold_episodes": self.episodes}


# --------------------------------------------------------------------------- the service

def run(node: Node, core: ExternalEncoderCore, k: int) -> None:
    """The loop: clock ticks set the output time; every external Joints message is one step. A
    backlog (after a stall) is fitted whole, but only its newest setpoint is sent."""
    keys = node.keys
    outputs = {"external/setpoint": node.publisher(keys.external_setpoint(k), msg.Setpoint)}
    clock = [0.0]
    newest: list[Outcome] = []

    def on_tick(tick: msg.Tick, key: str) -> None:
        clock[0] = node.sim_time = tick.t
        node.clock_mode(tick.lockstep)

    def on_joints(joints: msg.Joints, key: str) -> None:
        out = core.step(joints, clock[0], msg.now_ns())
        node.apply(Outcome(rejects=out.rejects, notes=out.notes), key, outputs)
        if out.publish:
            newest[:] = [out]
            node.rate.mark()

    node.subscribe(keys.clock, msg.Tick, on_tick)
    node.subscribe(keys.joints_external(k), msg.Joints, on_joints, depth=64, trigger=True)
    node.detail.update(core.detail())
    node.ready()
    node.set_state(msg.State.RUNNING)
    while node.running:
        node.spin()
        if newest:
            node.apply(Outcome(publish=newest.pop().publish), keys.joints_external(k), outputs)
        node.detail.update(core.detail())


def run_from_args(args, config: Config, settings: BusSettings) -> int:
    """Entry from ``clarkeflow encoder --external`` (parsed arguments, loaded config)."""
    k = args.segment
    try:
        config_layout = layout_from_config(config)
    except ValueError as e:
        print(f"clarkeflow encoder --external: invalid external layout in {config.path}: {e}", flush=True)
        return 2
    ext = config.external
    core = ExternalEncoderCore(config.segments[k].layout(), tolerance_m=ext.tolerance_m, phi_max=ext.phi_max,
                               window_s=ext.velocity_window_s, d_ref=ext.d_ref or None,
                               config_layout=config_layout)
    with Node("external", settings, segment=k, watch_peers=(f"controller/{k}",),
              scheduling=Scheduling.from_config(config, "chain")) as node:
        where = (f"[external] psi/d (n = {config_layout.n}) unless a message carries its own"
                 if config_layout is not None else "each message's layout")
        node.log(f"encoding external joint streams for segment {k}; robot A's layout: {where}")
        run(node, core, k)
    return 0
