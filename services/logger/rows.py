"""What the logger records, as columns: decoded messages in, per-entity column batches out.

Pure: numpy and the wire layer (:mod:`common.wire`: message types, key parsing, the config), no
Rerun and no Zenoh (``tests/test_layers.py`` checks it), so it is unit-tested on synthetic
messages. The logger feeds every decoded message to :meth:`LogModel.add` and calls
:meth:`LogModel.take` every ~100 ms; :mod:`services.logger.service` turns each :class:`Columns`
into one ``send_columns`` call.

Entity paths are relative to the recording root ``<robot>`` and mirror the key tree
(``clarke/<robot>/seg/<k>/measured`` -> ``<robot>/seg/<k>/measured``); derived quantities are
children of the stream they are derived from. ``@status``/``@errors`` become ``status``/``errors``
(Rerun escapes ``@``), and the missed-deadline counters get their own subtree ``missed`` so a view
can plot them apart from the loop rates. See :func:`entity_tree` for the full list.

Time: every row is indexed by the ``tick`` (sequence) and ``sim_time`` (duration, s) timelines
taken from the message: ``tick = seq`` for the tick-indexed streams (clock, setpoint, measured,
command, joints/command, joints/measured), ``tick = round(t / dt)`` for the others (goals, plan,
status, errors, external streams), ``sim_time = t``. The logger's own clock is never used.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from common.wire import messages as msg
from common.wire.keys import key_kind
from common.wire.config import Config
from common.wire.messages import trajectory_of

TICK_INDEXED = ("clock", "setpoint", "measured", "command", "joints/command", "joints/measured")
SEGMENT_KINDS = ("setpoint", "measured", "command", "joints/command", "joints/measured", "joints/external",
                 "external/setpoint", "goal", "source")
PLAN_EVERY = 5
"""A plan is sampled on every PLAN_EVERY-th tick of its move and at its end (a heptic polynomial: a
curve sampled at 20 Hz looks the same; at every tick the plans were ~12 % of a recording's bytes)."""
MAX_PLAN_SAMPLES = 20_000
"""... and at most this many samples (then evenly spaced).

Plans are drawn as they ran: a plan's samples are emitted up to the newest clock tick (all of them
at the final take), and a newer plan that replaces it mid-move (``Plan.replaces``) cuts off the
samples from its own first tick on, so the plot never holds two plans at one tick."""
THETA_NOISE_FACTOR = 3.0
"""theta is logged as NaN while phi < THETA_NOISE_FACTOR * [sim] noise / d_ref (straight: undefined)."""
DERIVED_EVERY = 5
"""Quantities the logger derives from a stream (setpoint velocity and acceleration, bending angles,
joint-space setpoints, the open-loop model) are written on every DERIVED_EVERY-th tick (20 Hz at
100 Hz); the streams themselves keep every tick. The derived setpoint curves are smooth (heptic
plans: drawn at 20 Hz they look the same), and they were half of the rows of a recording, each row
paying Rerun's row id and both timelines."""
PENDING_TICKS = 400
"""Ticks a half-complete pairing (error, robot pose) waits for its other half before it is dropped."""


@dataclass
class Columns:
    """One batch for one entity: ``kind`` is ``scalars``, ``text``, ``state`` or ``robot``.

    ``data``: ``scalars`` -> {"scalars": (N, w) array}; ``text`` -> {"text": [...], "level": [...]};
    ``state`` -> {"state": [...]}; ``robot`` -> {"rho": (N, K, 2) array} (drawn by the writer).
    """

    entity: str
    kind: str
    ticks: np.ndarray
    times: np.ndarray
    data: dict[str, Any]

    def __len__(self) -> int:
        return len(self.ticks)

    def after(self, floor: int) -> "Columns":
        """The rows whose tick is above ``floor`` (a restarted logger skips what its predecessor wrote)."""
        keep = self.ticks > floor
        if keep.all():
            return self
        index = np.flatnonzero(keep)
        data = {name: (v[keep] if isinstance(v, np.ndarray) else [v[i] for i in index]) for name, v in self.data.items()}
        return Columns(self.entity, self.kind, self.ticks[keep], self.times[keep], data)


@dataclass
class _Buf:
    kind: str
    ticks: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)
    levels: list[str] = field(default_factory=list)

    def add(self, tick: int, t: float, value: Any, level: str = "") -> None:
        self.ticks.append(tick)
        self.times.append(t)
        self.values.append(value)
        if self.kind == "text":
            self.levels.append(level)


class _Poses:
    """Per-tick robot configurations (K segments): a row is emitted once every segment of its tick is in.

    Ticks older than the newest complete one are emitted with the missing segments carried forward
    from the previous row (a lost message must not stall the drawing).
    """

    def __init__(self, start: np.ndarray, every: int = 1) -> None:
        self.K = start.shape[0]
        self.every = max(1, int(every))
        self.last = start.copy()
        self.pending: dict[int, tuple[float, list]] = {}
        self.emitted = -1

    def add(self, k: int, tick: int, t: float, rho) -> None:
        if tick <= self.emitted:
            return
        entry = self.pending.get(tick)
        if entry is None:
            entry = self.pending[tick] = (t, [None] * self.K)
        entry[1][k] = rho

    def take(self, final: bool) -> tuple[list[int], list[float], np.ndarray]:
        if not self.pending:
            return [], [], np.empty((0, self.K, 2))
        order = sorted(self.pending)
        if final:
            upto = order[-1]
        else:
            complete = [tk for tk in order if all(r is not None for r in self.pending[tk][1])]
            if not complete:
                if order[-1] - order[0] > PENDING_TICKS:  # nothing ever completes: do not grow forever
                    upto = order[-1] - PENDING_TICKS
                else:
                    return [], [], np.empty((0, self.K, 2))
            else:
                upto = complete[-1]
        ticks, times, rows = [], [], []
        for tk in order:
            if tk > upto:
                break
            t, parts = self.pending.pop(tk)
            row = self.last.copy()
            for k, r in enumerate(parts):
                if r is not None:
                    row[k] = r
            self.last = row
            if tk % self.every == 0 or (final and not self.pending):
                ticks.append(tk)
                times.append(t)
                rows.append(row)
        self.emitted = max(self.emitted, upto)
        if not ticks:
            return [], [], np.empty((0, self.K, 2))
        return ticks, times, np.array(rows)


class LogModel:
    """Turns decoded messages into column batches (see the module docstring).

    Parameters
    ----------
    config : the system configuration (layouts, dt, tau, segment starts).
    robot : the root of every entity path (``<robot>``).
    robot_every : draw the 3D robot on every n-th tick only (1 = every tick; the plots keep every
        tick). The 3D drawing is ~80% of the recording's size: long runs may want 2-10.
    derived_every : write the derived quantities on every n-th tick only (:data:`DERIVED_EVERY`;
        1 = every tick).
    """

    def __init__(self, config: Config, robot: str | None = None, robot_every: int = 1,
                 derived_every: int = DERIVED_EVERY) -> None:
        self.derived_every = max(1, int(derived_every))
        self.root = robot or config.robot.name
        self.config = config
        self.K = config.K
        self.dt = config.sim.dt
        self.layouts = config.layouts()
        self.d_ref = [lay.d_ref for lay in self.layouts]
        # Below this bending angle theta is noise (arg of the measurement noise): not plotted.
        self.phi_min = [THETA_NOISE_FACTOR * config.sim.noise / d for d in self.d_ref]
        self.alpha = math.exp(-self.dt / config.sim.tau) if config.sim.tau > 0 else 0.0
        starts = np.array([s.start for s in config.segments], dtype=float)
        self._bufs: dict[tuple[str, str], _Buf] = {}
        self._sp: list[list[tuple]] = [[] for _ in range(self.K)]     # raw setpoints since the last take
        self._me: list[list[tuple]] = [[] for _ in range(self.K)]     # raw measured since the last take
        self._pair_sp: list[dict[int, tuple]] = [{} for _ in range(self.K)]
        self._pair_me: list[dict[int, tuple]] = [{} for _ in range(self.K)]
        self._open_loop: list[np.ndarray | None] = [None] * self.K
        self._open_loop_tick: list[int] = [-1] * self.K
        self._open_loop_u: list[np.ndarray | None] = [None] * self.K
        self._last_seq: dict[str, int] = {}
        self._plan_rows: tuple[np.ndarray, np.ndarray, list] | None = None  # samples not emitted yet
        self._plan_emitted = -1  # newest tick of plan samples emitted
        self._state: dict[str, str] = {}
        self._clock0: tuple[float, int] | None = None
        self.measured = _Poses(starts, robot_every)
        self.desired = _Poses(starts, robot_every)
        self.count = 0
        self.duplicates = 0
        self.ignored = 0
        self.last_tick = -1
        self.last_t = 0.0
        self.services: set[str] = set()

    # ------------------------------------------------------------------ helpers
    def tick_of(self, kind: str, m: msg.Message) -> int:
        if kind in TICK_INDEXED:
            return m.seq
        return int(round(m.t / self.dt))

    def _buf(self, entity: str, kind: str = "scalars") -> _Buf:
        b = self._bufs.get((entity, kind))
        if b is None:
            b = self._bufs[(entity, kind)] = _Buf(kind)
        return b

    def _seg(self, k: int, leaf: str = "") -> str:
        return f"seg/{k}/{leaf}" if leaf else f"seg/{k}"

    # ------------------------------------------------------------------ ingest
    def add(self, key: str, m: msg.Message) -> bool:
        """Record one decoded message that arrived on ``key``; False if it was a duplicate or unknown."""
        kind, k = key_kind(key)
        if kind in SEGMENT_KINDS and (k is None or not 0 <= k < self.K):
            self.ignored += 1  # a segment this robot does not have
            return False
        last = self._last_seq.get(key)
        # a re-sent tick repeats its seq; the trajectory re-sends the setpoints of ticks k and k+1 (it
        # publishes one tick ahead), so for setpoints an older seq is a re-send too
        if last is not None and kind not in ("source",) and (m.seq == last or (kind == "setpoint" and m.seq < last)):
            self.duplicates += 1
            return False
        self._last_seq[key] = m.seq
        tick = self.tick_of(kind, m)
        t = float(m.t)
        handled = True
        if kind == "clock":
            self._clock(m, tick)
        elif kind == "setpoint":
            for sp in m.ticks():  # with a preview, the setpoints of the ticks after it too
                self._sp[k].append((sp.seq, sp.t, sp.rho, sp.rho_dot, sp.rho_ddot))
                self._pair(k, sp.seq, sp.t, sp=sp.rho)
                self.desired.add(k, sp.seq, sp.t, sp.rho)
        elif kind == "measured":
            self._me[k].append((tick, t, m.rho))
            self._pair(k, tick, t, me=m.rho)
            self.measured.add(k, tick, t, m.rho)
        elif kind == "command":
            self._buf(self._seg(k, "command")).add(tick, t, m.rho)
        elif kind in ("joints/command", "joints/measured", "joints/external"):
            self._buf(self._seg(k, kind)).add(tick, t, m.q)
        elif kind == "external/setpoint":
            self._buf(self._seg(k, "external/setpoint")).add(tick, t, m.rho)
        elif kind == "goal":
            self._buf(self._seg(k, "goal")).add(tick, t, m.rho)
        elif kind == "source":
            self._buf(self._seg(k, "source"), "text").add(tick, t, f"setpoint source: {m.source}", "INFO")
        elif kind == "plan":
            self._plan(m, tick, t)
        elif kind == "@status":
            self._status(key, m, tick, t)
        elif kind == "@errors":
            name = self.service_path(key)
            where = f" (input seq {m.input_seq})" if m.input_seq >= 0 else ""
            self._buf(f"errors/{name}", "text").add(tick, t, f"{m.key}: {m.reason}{where}", "WARN")
        else:
            handled = False
        if handled:
            self.count += 1
        return handled

    @staticmethod
    def service_path(key: str) -> str:
        """``clarke/demo/@status/controller/1`` -> ``controller/1``."""
        parts = str(key).split("/")
        return "/".join(parts[3:])

    def _clock(self, m: msg.Tick, tick: int) -> None:
        if self._clock0 is None:
            self._clock0 = (m.t, m.stamp_ns)
        t0, s0 = self._clock0
        lag = (m.stamp_ns - s0) * 1e-9 - (m.t - t0)
        self._buf("clock").add(tick, m.t, (lag,))
        if tick >= self.last_tick:
            self.last_tick, self.last_t = tick, m.t

    def _pair(self, k: int, tick: int, t: float, sp=None, me=None) -> None:
        mine, other = (self._pair_sp[k], self._pair_me[k]) if sp is not None else (self._pair_me[k], self._pair_sp[k])
        value = sp if sp is not None else me
        if tick in other:
            _, theirs = other.pop(tick)
            rho_d, rho_m = (value, theirs) if sp is not None else (theirs, value)
            e = (rho_d[0] - rho_m[0], rho_d[1] - rho_m[1])
            self._buf(self._seg(k, "error")).add(tick, t, (e[0], e[1], math.hypot(*e)))
        else:
            mine[tick] = (t, value)
            if len(mine) > PENDING_TICKS:
                for old in sorted(mine)[: len(mine) - PENDING_TICKS]:
                    del mine[old]

    def _plan(self, p: msg.Plan, tick: int, t: float) -> None:
        goals = ", ".join(f"seg {k}: [{s.goal[0]:.5f}, {s.goal[1]:.5f}]" for k, s in enumerate(p.segments))
        how = ""
        if p.replaces:
            brakes = [k for k, s in enumerate(p.segments) if s.T_brake > 0]
            how = f", replaces plan {p.replaces} mid-move" + (f", braking first: seg {brakes}" if brakes else "")
        self._buf("plan", "text").add(
            tick, t, f"plan {p.seq} (goal set {p.goal_seq}, {p.mode}{how}): T = {p.T:.3f} s from "
                     f"t0 = {p.t0:.3f} s; goals {goals}", "INFO")
        i0 = int(round(p.t0 / self.dt))
        i1 = int(math.ceil(p.t_end / self.dt - 1e-9))
        i1 = max(i1, i0)
        ticks = np.unique(np.r_[np.arange(i0, i1 + 1, PLAN_EVERY), i1]) if i1 - i0 < MAX_PLAN_SAMPLES * PLAN_EVERY \
            else np.unique(np.linspace(i0, i1, MAX_PLAN_SAMPLES).round().astype(np.int64))
        times = ticks * self.dt
        if self._plan_rows is not None:  # the plan it replaces ran up to this plan's first tick
            self._emit_plan_rows(i0 - 1)
        keep = ticks > self._plan_emitted  # a switch tick already drawn (the replaced plan's state there
        ticks, times = ticks[keep], times[keep]  # is the new plan's start: continuous) is not drawn twice
        self._plan_rows = (ticks, times, [trajectory_of(p, s).sample(times) for s in p.segments[: self.K]])

    def _emit_plan_rows(self, upto: int | None) -> None:
        """Move the pending plan samples with tick <= ``upto`` (all: None) to the buffers; drop the
        rest when ``upto`` is below the pending plan's last tick and a newer plan took over."""
        ticks, times, samples = self._plan_rows
        n = len(ticks) if upto is None else int(np.searchsorted(ticks, upto, side="right"))
        if n:
            self._plan_emitted = max(self._plan_emitted, int(ticks[n - 1]))
        for k, (pos, vel, acc) in enumerate(samples):
            for leaf, arr in (("", pos), ("/rho_dot", vel), ("/rho_ddot", acc)):
                b = self._buf(f"plan/seg/{k}{leaf}")
                b.ticks.extend(ticks[:n].tolist())
                b.times.extend(times[:n].tolist())
                b.values.extend(arr[:n])
        self._plan_rows = (ticks[n:], times[n:], [tuple(a[n:] for a in s) for s in samples])

    def _status(self, key: str, m: msg.Status, tick: int, t: float) -> None:
        name = self.service_path(key)
        self.services.add(name)
        self._buf(f"status/{name}").add(tick, t, (m.rate_hz,))
        self._buf(f"missed/{name}").add(tick, t, (float(m.missed),))
        if self._state.get(name) != m.state:
            self._state[name] = m.state
            self._buf(f"status/{name}", "state").add(tick, t, m.state)

    # ------------------------------------------------------------------ take
    def take(self, final: bool = False, slow: bool = True) -> list[Columns]:
        """Every buffered row as column batches, emptying the buffers.

        ``final`` also emits robot poses whose tick is not complete (carrying the missing segments).
        ``slow=False`` keeps the low-rate entities (status, missed, errors, plan, goals, source) for a
        later take: they arrive at <= 10 Hz, and sending them less often means fewer, fuller chunks.
        """
        out: list[Columns] = []
        if self._plan_rows is not None and (slow or final):
            self._emit_plan_rows(None if final else self.last_tick)
        for k in range(self.K):
            out += self._take_setpoints(k)
            out += self._take_measured(k)
        for (name, _), b in self._bufs.items():
            if not b.ticks or not (slow or final or not _is_slow(name)):
                continue
            ticks, times = np.asarray(b.ticks, dtype=np.int64), np.asarray(b.times, dtype=np.float64)
            if b.kind == "scalars":
                out.append(Columns(name, "scalars", ticks, times, {"scalars": _matrix(b.values)}))
            elif b.kind == "text":
                out.append(Columns(name, "text", ticks, times, {"text": list(b.values), "level": list(b.levels)}))
            elif b.kind == "state":
                out.append(Columns(name, "state", ticks, times, {"state": list(b.values)}))
            b.ticks, b.times, b.values, b.levels = [], [], [], []
        for variant, poses in (("measured", self.measured), ("desired", self.desired)):
            ticks, times, rho = poses.take(final)
            if ticks:
                out.append(Columns(f"robot/{variant}", "robot", np.asarray(ticks, dtype=np.int64),
                                   np.asarray(times, dtype=np.float64), {"rho": rho}))
        return out

    def _take_setpoints(self, k: int) -> list[Columns]:
        rows = self._sp[k]
        if not rows:
            return []
        self._sp[k] = []
        ticks, times, rho, vel, acc = _unzip(rows)
        lay = self.layouts[k]
        q_d = lay.decode(rho)
        phi, theta = _bending(rho, self.d_ref[k], self.phi_min[k])
        base = self._seg(k, "setpoint")
        open_loop = self._open_loop_rows(k, ticks, q_d)  # the model steps on every tick
        sel = self._derived(ticks)
        derived = [
            (f"{base}/rho_dot", vel), (f"{base}/rho_ddot", acc),
            (f"{base}/bending", np.stack([phi, theta], axis=1)),
            (f"{base}/joints", q_d), (f"{base}/joints/velocity", lay.decode(vel)),
            (f"{base}/joints/acceleration", lay.decode(acc)),
            (f"{base}/joints/open_loop", open_loop),
        ]
        out = [Columns(base, "scalars", ticks, times, {"scalars": rho})]
        if sel is not None:
            ticks, times, derived = ticks[sel], times[sel], [(e, v[sel]) for e, v in derived]
        if len(ticks):
            out += [Columns(e, "scalars", ticks, times, {"scalars": v}) for e, v in derived]
        return out

    def _derived(self, ticks: np.ndarray) -> np.ndarray | None:
        """The rows of ``ticks`` whose derived quantities are written (None: all of them)."""
        return None if self.derived_every == 1 else ticks % self.derived_every == 0

    def _open_loop_rows(self, k: int, ticks: np.ndarray, q_d: np.ndarray) -> np.ndarray:
        """The open-loop PT1 model (the paper's first column): the actuators driven by q_d directly.

        ``x_{j+1} = u_j + (x_j - u_j) exp(-dt/tau)`` with ``u_j`` the desired joints of tick j; the row
        of tick j is ``x_j`` (what the sim would measure, without noise). Starts at the first q_d.
        """
        out = np.empty_like(q_d)
        x, last, u_prev = self._open_loop[k], self._open_loop_tick[k], self._open_loop_u[k]
        for i, (tk, u) in enumerate(zip(ticks, q_d)):
            if x is None:
                x = u.copy()
            elif tk > last:  # a gap of several ticks: the held input for all of them (exact ZOH)
                x = u_prev + (x - u_prev) * self.alpha ** int(tk - last)
            out[i] = x
            last, u_prev = int(tk), u
        self._open_loop[k], self._open_loop_tick[k], self._open_loop_u[k] = x, last, u_prev
        return out

    def _take_measured(self, k: int) -> list[Columns]:
        rows = self._me[k]
        if not rows:
            return []
        self._me[k] = []
        ticks, times, rho = _unzip(rows)
        sel = self._derived(ticks)
        base = self._seg(k, "measured")
        out = [Columns(base, "scalars", ticks, times, {"scalars": rho})]
        if sel is not None:
            ticks, times, rho = ticks[sel], times[sel], rho[sel]
        if len(ticks):
            phi, theta = _bending(rho, self.d_ref[k], self.phi_min[k])
            out.append(Columns(f"{base}/bending", "scalars", ticks, times, {"scalars": np.stack([phi, theta], axis=1)}))
        return out


SLOW_PREFIXES = ("status/", "missed/", "errors/", "plan")
SLOW_LEAVES = ("/goal", "/source")


def _is_slow(entity: str) -> bool:
    return entity.startswith(SLOW_PREFIXES) or entity.endswith(SLOW_LEAVES)


def _bending(rho: np.ndarray, d_ref: float, phi_min: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """phi = |rho| / d_ref, theta = arg(rho) (as common.kinematics.bending, without re-validation).

    theta is undefined for a straight segment: NaN (a gap in the plot) where ``phi < phi_min``.
    """
    phi = np.hypot(rho[:, 0], rho[:, 1]) / d_ref
    theta = np.arctan2(rho[:, 1], rho[:, 0])
    if phi_min > 0:
        theta = np.where(phi < phi_min, np.nan, theta)
    return phi, theta


def _matrix(values: list) -> np.ndarray | list:
    """(N, w) float array, or a list of 1-D arrays when the row widths differ (external joints)."""
    widths = {len(v) for v in values}
    if len(widths) == 1:
        return np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    return [np.asarray(v, dtype=np.float64) for v in values]


def entity_tree(config: Config, robot: str | None = None) -> dict[str, str]:
    """Every entity the logger writes for ``config`` (path -> what it holds); services excluded."""
    root = robot or config.robot.name
    tree = {
        f"{root}/config": "TextDocument: Table I parameters, timing and every segment's layout (static)",
        f"{root}/clock": "Scalars [wall - sim time, s] of each Tick (0 at the first tick)",
        f"{root}/plan": "TextLog: one entry per Plan",
        f"{root}/robot": "3D, metres, z up (static view coordinates)",
        f"{root}/robot/base_plate": "Cylinders3D (static)",
        f"{root}/robot/measured/backbone": "LineStrips3D: one strip per segment, measured Clarke coordinates",
        f"{root}/robot/measured/disks": "Cylinders3D: spacer disks",
        f"{root}/robot/measured/tendons": "LineStrips3D: every tendon, disk to disk",
        f"{root}/robot/desired/backbone": "LineStrips3D: backbone of the desired (setpoint) coordinates",
    }
    for k, seg in enumerate(config.segments):
        s = f"{root}/seg/{k}"
        n = seg.n
        tree.update({
            s: "AnyValues: the segment's layout n, psi, d, d_ref, l, start (static)",
            f"{s}/setpoint": "Scalars [Re, Im] desired Clarke coordinates, m",
            f"{s}/setpoint/rho_dot": "Scalars [Re, Im] desired Clarke velocity, m/s",
            f"{s}/setpoint/rho_ddot": "Scalars [Re, Im] desired Clarke acceleration, m/s^2",
            f"{s}/setpoint/bending": "Scalars [phi, theta] of the setpoint, rad",
            f"{s}/setpoint/joints": f"Scalars [{n}] desired joint values M_P^-1 rho_d, m",
            f"{s}/setpoint/joints/velocity": f"Scalars [{n}] desired joint velocity, m/s",
            f"{s}/setpoint/joints/acceleration": f"Scalars [{n}] desired joint acceleration, m/s^2",
            f"{s}/setpoint/joints/open_loop": f"Scalars [{n}] open-loop PT1 model driven by the desired joints, m",
            f"{s}/measured": "Scalars [Re, Im] measured Clarke coordinates, m",
            f"{s}/measured/bending": "Scalars [phi, theta] measured, rad (theta NaN while straight)",
            f"{s}/command": "Scalars [Re, Im] commanded Clarke coordinates (controller output), m",
            f"{s}/joints/command": f"Scalars [{n}] commanded joint values, m",
            f"{s}/joints/measured": f"Scalars [{n}] measured joint values, m",
            f"{s}/error": "Scalars [Re, Im, |e|] tracking error rho_d - rho_m of the same tick, m",
            f"{s}/goal": "Scalars [Re, Im] goal of each move (points), m",
            f"{root}/robot/measured/tip/{k}": "Transform3D + TransformAxes3D: segment-end frame",
            f"{root}/plan/seg/{k}": "Scalars [Re, Im] planned trajectory as it ran, sampled on every 5th tick "
                                    "of the plan and at its end, m",
            f"{root}/plan/seg/{k}/rho_dot": "Scalars [Re, Im] planned velocity, m/s",
            f"{root}/plan/seg/{k}/rho_ddot": "Scalars [Re, Im] planned acceleration, m/s^2",
        })
    return tree


def _unzip(rows: list[tuple]) -> list[np.ndarray]:
    """Buffered rows ``(tick, sim_time, value, ...)`` as columns: ticks int64, then float64 arrays."""
    columns = list(zip(*rows))
    return [np.asarray(columns[0], dtype=np.int64)] + [np.asarray(c, dtype=np.float64) for c in columns[1:]]
