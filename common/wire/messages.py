"""Wire messages of clarkeflow (schema version 1): msgpack maps, validated on decode.

Every message carries the header ``v`` (schema version, int), ``seq`` (int), ``t`` (sim time, s)
and ``stamp_ns`` (wall clock, ns). Vectors are lists of floats: ``[re, im]`` for Clarke
coordinates (m), ``[q_1 .. q_n]`` for joint values (m, positive = shortening). Extra fields are
allowed on the wire and ignored on decode, so newer senders stay readable.

``decode(cls, payload)`` raises :class:`MessageError` (a ``ValueError``) whose text names the field,
the index, the value and the bound; services publish that text as the ``reason`` of an ``Error``.
The README's message table is tested against :data:`MESSAGE_TYPES`.

Fields with a fixed set of values are ``StrEnum``s: :class:`State` (Status ``state``),
:class:`SetpointSource` (Setpoint and Source ``source``), :class:`~common.trajectory.PlanMode`
(Plan ``mode``, defined with the planning math and re-exported here) and :class:`ClockMode` (the
sim's ``lockstep``/``realtime``). Decoding returns the member; a member compares equal to its
string and travels as a plain string.

Messages are slotted dataclasses that nobody mutates once made (a handler that needs another
message builds one). They are not ``frozen``: a frozen dataclass sets each field through
``object.__setattr__``, which made building a per-tick message four times as costly (8,400
against 2,000 user-space instructions for a Clarke), and the chain builds about 40 a tick.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field, fields
from enum import StrEnum
from typing import Any, ClassVar, TypeVar

import msgpack

from common.trajectory import Motion, PlanMode, PointToPoint

SCHEMA_VERSION = 1
MAX_PAYLOAD_BYTES = 1 << 20
MAX_JOINTS = 1024
MAX_SEQ = 2**53 - 1
"""Largest ``seq`` (every seq is exact as a float and far beyond any run: 2^53 ticks at 1 kHz are
285,000 years); a larger one is rejected, so no absurd seq can make the real ones look stale."""
MAX_MAGNITUDE = 1e6
"""Largest magnitude of any float field but times (SI units: no joint value, Clarke coordinate,
rate or duration of a continuum robot comes near it); checked before any arithmetic, so 1e300
inputs are one Error each and never an overflow."""
MAX_TIME_S = 1e10
"""Largest sim time ``t`` (s), about 300 years."""
MAX_PREVIEW = 100
"""Most rows of a Setpoint's ``preview`` (ticks ahead in one message)."""

T = TypeVar("T", bound="Message")


class State(StrEnum):
    """Lifecycle state of a service, the ``state`` of its Status."""

    STARTING = "starting"
    """Session open, not yet working (every Node starts here)."""
    CATCHING_UP = "catching-up"
    """Reading the latched state (plan, goals) a late or restarted service continues from."""
    WAITING = "waiting"
    """Working, but held up by others: the sim waiting for commands, the planner for the trajectory."""
    RUNNING = "running"
    DONE = "done"
    """The planner: its last move has ended and settled; a run ends on it."""
    HALTED = "halted"
    """Up but refusing to act: a restarted sim, whose plant state died with the previous process."""
    FAILED = "failed"
    """The launcher: a process it supervises exited for good."""
    STOPPED = "stopped"
    """The final Status of a clean exit (a peer that stopped is not dead)."""


class ClockMode(StrEnum):
    """How the sim's clock runs (README, Time): ``lockstep`` or ``realtime``."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class SetpointSource(StrEnum):
    """Which setpoint a controller follows: the ``source`` of Setpoint and Source messages."""

    TRAJECTORY = "trajectory"
    EXTERNAL = "external"


class MessageError(ValueError):
    """A payload that is not a valid message of the expected type."""


def now_ns() -> int:
    """Wall clock in ns (the ``stamp_ns`` of outgoing messages)."""
    return time.time_ns()


def _finite(name: str, value: Any, bound: float = MAX_MAGNITUDE) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MessageError(f"{name}: expected a number, got {type(value).__name__} {value!r:.40}")
    if isinstance(value, float) and not math.isfinite(value):
        raise MessageError(f"{name}: must be finite, got {value}")
    if not -bound <= value <= bound:  # compared, not computed with: a 1e300 cannot overflow here
        raise MessageError(f"{name}: {value!r:.40} exceeds the bound {bound:g} in magnitude")
    return float(value)


def _vector(name: str, value: Any, length: int | None = None) -> tuple[float, ...]:
    if not isinstance(value, (list, tuple)):
        raise MessageError(f"{name}: expected a list of floats, got {type(value).__name__}")
    if length is not None and len(value) != length:
        raise MessageError(f"{name}: expected {length} values, got {len(value)}")
    if len(value) > MAX_JOINTS:
        raise MessageError(f"{name}: {len(value)} values exceed the bound {MAX_JOINTS}")
    # Fast path (what every well-formed message takes); anything else goes through the element-wise
    # check, which names the first bad index; the result is the same either way.
    if _plain_floats(value):
        return tuple(value)
    return tuple(_finite(f"{name}[{i}]", x) for i, x in enumerate(value))


def _plain_floats(value: list | tuple) -> bool:
    """True if every entry is a plain float within +-MAX_MAGNITUDE (a NaN fails the comparison, an
    empty vector passes). A loop: for the chain's 5 to 40 joints it takes a third to a half of the
    instructions of ``map(type)``, ``sum``, ``min`` and ``max`` over the list."""
    for x in value:
        if type(x) is not float or not -MAX_MAGNITUDE <= x <= MAX_MAGNITUDE:
            return False
    return True


def _pair(value: Any) -> bool:
    """True if ``value`` is a list of two plain floats within +-MAX_MAGNITUDE (a NaN fails the
    comparisons): the well-formed Clarke vector of the decode fast path (anything else takes the
    checked path)."""
    if type(value) is not list or len(value) != 2:
        return False
    x, y = value
    return (type(x) is float and type(y) is float
            and -MAX_MAGNITUDE <= x <= MAX_MAGNITUDE and -MAX_MAGNITUDE <= y <= MAX_MAGNITUDE)


def _header_ok(m: Any) -> bool:
    """True if ``m`` is a map with a well-formed header: ``v`` = the schema version, an int ``seq``
    in [0, MAX_SEQ], a float ``t`` within +-MAX_TIME_S and an int ``stamp_ns`` (the fast path)."""
    if type(m) is not dict:
        return False
    v, seq, t, stamp = m.get("v"), m.get("seq"), m.get("t"), m.get("stamp_ns", 0)
    return (type(v) is int and v == SCHEMA_VERSION and type(seq) is int and 0 <= seq <= MAX_SEQ
            and type(t) is float and -MAX_TIME_S <= t <= MAX_TIME_S and type(stamp) is int)


def _int(name: str, value: Any, minimum: int | None = None, maximum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise MessageError(f"{name}: expected an int, got {type(value).__name__} {value!r:.40}")
    if minimum is not None and value < minimum:
        raise MessageError(f"{name}: {value} is below the bound {minimum}")
    if maximum is not None and value > maximum:
        raise MessageError(f"{name}: {value} exceeds the bound {maximum}")
    return value


def _str(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise MessageError(f"{name}: expected a string, got {type(value).__name__}")
    return value


E = TypeVar("E", bound=StrEnum)


def _choice(name: str, value: Any, enum: type[E]) -> E:
    """The member of ``enum`` whose value is ``value``; the error lists the allowed values."""
    member = enum._value2member_map_.get(_str(name, value))
    if member is None:
        raise MessageError(f"{name}: {value!r} is not one of {[m.value for m in enum]}")
    return member


@dataclass(slots=True)
class Message:
    """Header shared by every message."""

    seq: int = 0
    t: float = 0.0
    stamp_ns: int = 0

    TYPE: ClassVar[str] = "Message"

    def to_wire(self) -> dict[str, Any]:
        wire = {"v": SCHEMA_VERSION}
        for name in _field_names(type(self)):
            wire[name] = _plain(getattr(self, name))
        return wire

    @classmethod
    def _body(cls, m: dict[str, Any]) -> dict[str, Any]:  # overridden per type
        return {}

    @classmethod
    def _fast(cls: type[T], m: Any) -> T | None:
        """The message of a well-formed map of the chain's per-tick types, without the
        field-by-field checks; None when anything differs from the common case (extra optional
        fields, ints for floats, any invalid value), which then takes :meth:`from_wire` and its
        error messages. Overridden by Tick, Clarke, Setpoint and Joints; the result equals
        :meth:`from_wire`'s (tested)."""
        return None

    @classmethod
    def from_wire(cls: type[T], m: Any) -> T:
        if not isinstance(m, dict):
            raise MessageError(f"{cls.TYPE}: expected a msgpack map, got {type(m).__name__}")
        if "v" not in m:
            raise MessageError(f"{cls.TYPE}: missing field 'v' (schema version)")
        if type(m["v"]) is not int or m["v"] != SCHEMA_VERSION:  # 1.0 and True are not versions
            raise MessageError(f"{cls.TYPE}: schema version v={m['v']!r}, expected {SCHEMA_VERSION}")
        required = _REQUIRED.get(cls)
        if required is None:
            required = _REQUIRED[cls] = cls.required()
        for name in required:
            if name not in m:
                raise MessageError(f"{cls.TYPE}: missing field {name!r}")
        header = dict(
            seq=_int("seq", m["seq"], 0, MAX_SEQ),
            t=_finite("t", m["t"], MAX_TIME_S),
            stamp_ns=_int("stamp_ns", m.get("stamp_ns", 0)),
        )
        return cls(**header, **cls._body(m))

    @classmethod
    def required(cls) -> tuple[str, ...]:
        """Field names a valid message must carry (``stamp_ns`` is optional on input)."""
        return tuple(f.name for f in fields(cls) if f.name != "stamp_ns" and not _optional(f))


_REQUIRED: dict[type, tuple[str, ...]] = {}
"""``cls.required()`` per message class, computed once (it only depends on the class)."""
_FIELD_NAMES: dict[type, tuple[str, ...]] = {}


def _field_names(cls: type) -> tuple[str, ...]:
    """The dataclass field names of ``cls`` in order, computed once per class."""
    names = _FIELD_NAMES.get(cls)
    if names is None:
        names = _FIELD_NAMES[cls] = tuple(f.name for f in fields(cls))
    return names


def _optional(f: Any) -> bool:
    return f.metadata.get("optional", False)


def _opt(default: Any = None) -> Any:
    return field(default=default, metadata={"optional": True})


def _plain(value: Any) -> Any:
    kind = type(value)
    if kind is float or kind is int or kind is str or value is None:
        return value  # the common cases first (a tuple of floats next), before the general checks
    if kind is tuple:
        for x in value:
            if type(x) is not float:
                break
        else:
            return list(value)
    if isinstance(value, str):
        return str(value)  # a StrEnum member (State, SetpointSource, ...): its plain value
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return value.tolist()  # numpy scalar or array -> Python float / list of floats
    return value


@dataclass(slots=True)
class Tick(Message):
    """Sim clock: tick ``seq`` at sim time ``t`` (s), step ``dt`` (s); ``lockstep`` mode flag."""

    dt: float = 0.01
    lockstep: bool = _opt(False)
    TYPE: ClassVar[str] = "Tick"

    def to_wire(self) -> dict[str, Any]:  # Message.to_wire's map, spelt out (once per tick)
        return {"v": SCHEMA_VERSION, "seq": self.seq, "t": self.t, "stamp_ns": self.stamp_ns,
                "dt": self.dt, "lockstep": self.lockstep}

    @classmethod
    def _body(cls, m):
        dt = _finite("dt", m["dt"])
        if dt <= 0:
            raise MessageError(f"dt: {dt} must be > 0")
        lockstep = m.get("lockstep", False)
        if not isinstance(lockstep, bool):
            raise MessageError(f"lockstep: expected a bool, got {type(lockstep).__name__} {lockstep!r:.40}")
        return {"dt": dt, "lockstep": lockstep}

    @classmethod
    def _fast(cls, m):
        if not _header_ok(m):
            return None
        dt, lockstep = m.get("dt"), m.get("lockstep", False)
        if type(dt) is not float or not 0.0 < dt <= MAX_MAGNITUDE or type(lockstep) is not bool:
            return None
        return cls(m["seq"], m["t"], m.get("stamp_ns", 0), dt, lockstep)


@dataclass(slots=True)
class Clarke(Message):
    """Clarke coordinates ``rho = [re, im]`` (m).

    On a goal key, optional ``stop = true`` asks for a stop instead of a move: the goal set brings
    every segment to rest as fast as the limits allow (``rho`` is then not used). Left off the
    wire when false.
    """

    rho: tuple[float, float] = (0.0, 0.0)
    stop: bool = _opt(False)
    TYPE: ClassVar[str] = "Clarke"

    def to_wire(self) -> dict[str, Any]:
        wire = {"v": SCHEMA_VERSION, "seq": self.seq, "t": self.t, "stamp_ns": self.stamp_ns,
                "rho": _plain(self.rho)}
        if self.stop:
            wire["stop"] = True
        return wire

    @classmethod
    def _body(cls, m):
        stop = m.get("stop", False)
        if not isinstance(stop, bool):
            raise MessageError(f"stop: expected a bool, got {type(stop).__name__} {stop!r:.40}")
        return {"rho": _vector("rho", m["rho"], 2), "stop": stop}

    @classmethod
    def _fast(cls, m):
        if not _header_ok(m) or "stop" in m:
            return None
        rho = m.get("rho")
        if not _pair(rho):
            return None
        return cls(m["seq"], m["t"], m.get("stamp_ns", 0), tuple(rho))


@dataclass(slots=True)
class Setpoint(Message):
    """Desired Clarke position (m), velocity (m/s), acceleration (m/s^2), and where it comes from.

    Optional ``preview``: the setpoints of the ticks that follow, ``seq + 1``, ``seq + 2``, ...,
    one row ``[t, rho_re, rho_im, rho_dot_re, rho_dot_im, rho_ddot_re, rho_ddot_im]`` each (sim
    time in s, increasing), at most :data:`MAX_PREVIEW` rows; left off the wire when empty. A
    trajectory generator with ``[trajectory] preview_ticks = P > 1`` sends one message every P
    ticks and commits to its rows; :meth:`ticks` expands it to one Setpoint per tick.
    """

    rho: tuple[float, float] = (0.0, 0.0)
    rho_dot: tuple[float, float] = (0.0, 0.0)
    rho_ddot: tuple[float, float] = (0.0, 0.0)
    source: SetpointSource = SetpointSource.TRAJECTORY
    preview: tuple[tuple[float, ...], ...] = _opt(())
    TYPE: ClassVar[str] = "Setpoint"

    def to_wire(self) -> dict[str, Any]:  # Message.to_wire's map, spelt out (the chain's per-tick type)
        wire = {"v": SCHEMA_VERSION, "seq": self.seq, "t": self.t, "stamp_ns": self.stamp_ns,
                "rho": _plain(self.rho), "rho_dot": _plain(self.rho_dot), "rho_ddot": _plain(self.rho_ddot),
                "source": _plain(self.source)}
        if self.preview:
            wire["preview"] = [_plain(row) for row in self.preview]
        return wire

    @classmethod
    def of_ticks(cls, setpoints: list[Setpoint]) -> Setpoint:
        """The inverse of :meth:`ticks`: the first of consecutive ticks' setpoints, the rest as its preview."""
        first = setpoints[0]
        return cls(first.seq, first.t, first.stamp_ns, first.rho, first.rho_dot, first.rho_ddot, first.source,
                   tuple(preview_row(s.t, s.rho, s.rho_dot, s.rho_ddot) for s in setpoints[1:]))

    def ticks(self) -> list[Setpoint]:
        """This setpoint (without its preview) and one Setpoint per preview row, for ticks seq, seq + 1, ...
        (just this one without a preview)."""
        if not self.preview:
            return [self]
        first = Setpoint(self.seq, self.t, self.stamp_ns, self.rho, self.rho_dot, self.rho_ddot, self.source)
        return [first] + [Setpoint(self.seq + i, row[0], self.stamp_ns, row[1:3], row[3:5], row[5:7], self.source)
                          for i, row in enumerate(self.preview, 1)]

    @classmethod
    def _body(cls, m):
        rows = m.get("preview")  # absent or nil: no preview
        return {
            "rho": _vector("rho", m["rho"], 2),
            "rho_dot": _vector("rho_dot", m["rho_dot"], 2),
            "rho_ddot": _vector("rho_ddot", m["rho_ddot"], 2),
            "source": _choice("source", m["source"], SetpointSource),
            "preview": () if rows is None else _preview(rows, _finite("t", m["t"], MAX_TIME_S),
                                                          _int("seq", m["seq"], 0, MAX_SEQ)),
        }

    @classmethod
    def _fast(cls, m):
        if not _header_ok(m):
            return None
        rho, rho_dot, rho_ddot = m.get("rho"), m.get("rho_dot"), m.get("rho_ddot")
        source = m.get("source")
        member = SetpointSource._value2member_map_.get(source) if type(source) is str else None
        if member is None or not (_pair(rho) and _pair(rho_dot) and _pair(rho_ddot)):
            return None
        rows = m.get("preview")
        if rows is None:
            preview = ()
        elif _preview_ok(rows, m["t"]) and m["seq"] + len(rows) <= MAX_SEQ:
            preview = tuple(map(tuple, rows))
        else:
            return None
        return cls(m["seq"], m["t"], m.get("stamp_ns", 0), tuple(rho), tuple(rho_dot), tuple(rho_ddot), member,
                   preview)


def preview_row(t: float, rho: tuple[float, float], rho_dot: tuple[float, float],
                rho_ddot: tuple[float, float]) -> tuple[float, ...]:
    """One row of a Setpoint's ``preview``: ``(t, rho_re, rho_im, rho_dot_re, rho_dot_im, rho_ddot_re, rho_ddot_im)``."""
    return (t, *rho, *rho_dot, *rho_ddot)


def _preview_ok(rows: Any, t: float) -> bool:
    """True if ``rows`` is a well-formed preview after sim time ``t`` (the fast path)."""
    if type(rows) is not list or len(rows) > MAX_PREVIEW:
        return False
    for row in rows:
        if type(row) is not list or len(row) != 7:
            return False
        t_row = row[0]
        if type(t_row) is not float or not t < t_row <= MAX_TIME_S or not _plain_floats(row[1:]):
            return False
        t = t_row
    return True


def _preview(rows: Any, t: float, seq: int) -> tuple[tuple[float, ...], ...]:
    """A Setpoint's ``preview`` checked row by row: a time (s, increasing after ``t``) and six
    finite floats each; the rows' ticks (after ``seq``) stay within MAX_SEQ."""
    if not isinstance(rows, list):
        raise MessageError(f"preview: expected a list of rows, got {type(rows).__name__}")
    if len(rows) > MAX_PREVIEW:
        raise MessageError(f"preview: {len(rows)} rows exceed the bound {MAX_PREVIEW}")
    if seq + len(rows) > MAX_SEQ:
        raise MessageError(f"preview: {len(rows)} rows after seq {seq} exceed the bound {MAX_SEQ}")
    out = []
    for i, row in enumerate(rows):
        if not isinstance(row, (list, tuple)) or len(row) != 7:
            raise MessageError(f"preview[{i}]: expected a row of 7 numbers [t, rho, rho_dot, rho_ddot]")
        t_row = _finite(f"preview[{i}][0]", row[0], MAX_TIME_S)
        if not t < t_row:
            raise MessageError(f"preview[{i}][0]: t = {t_row!r} must be after the previous time {t!r}")
        out.append((t_row, *_vector(f"preview[{i}][1:]", row[1:], 6)))
        t = t_row
    return tuple(out)


@dataclass(slots=True)
class Joints(Message):
    """Joint values ``q`` (m, one per joint); optional sender layout ``{psi: [rad], d: [m]}``.

    Optional ``q_dot`` (m/s) lets an external sender give velocities instead of having them
    estimated.
    """

    q: tuple[float, ...] = ()
    layout: dict[str, tuple[float, ...]] | None = _opt(None)
    q_dot: tuple[float, ...] | None = _opt(None)
    TYPE: ClassVar[str] = "Joints"

    def to_wire(self) -> dict[str, Any]:
        wire = {"v": SCHEMA_VERSION, "seq": self.seq, "t": self.t, "stamp_ns": self.stamp_ns,
                "q": _plain(self.q)}
        if self.layout is not None:
            wire["layout"] = _plain(self.layout)
        if self.q_dot is not None:
            wire["q_dot"] = _plain(self.q_dot)
        return wire

    @classmethod
    def _body(cls, m):
        q = _vector("q", m["q"])
        if len(q) < 3:
            raise MessageError(f"q: {len(q)} joints, a segment needs at least 3")
        layout = m.get("layout")
        if layout is not None:
            if not isinstance(layout, dict) or "psi" not in layout or "d" not in layout:
                raise MessageError("layout: expected a map {psi: [n floats], d: [n floats]}")
            layout = {
                "psi": _vector("layout.psi", layout["psi"], len(q)),
                "d": _vector("layout.d", layout["d"], len(q)),
            }
        q_dot = m.get("q_dot")
        if q_dot is not None:
            q_dot = _vector("q_dot", q_dot, len(q))
        return {"q": q, "layout": layout, "q_dot": q_dot}

    @classmethod
    def _fast(cls, m):
        if not _header_ok(m) or "layout" in m or "q_dot" in m:
            return None
        q = m.get("q")
        if type(q) is not list or not 3 <= len(q) <= MAX_JOINTS or not _plain_floats(q):
            return None
        return cls(m["seq"], m["t"], m.get("stamp_ns", 0), tuple(q))


_ZERO2 = (0.0, 0.0)
_REPLAN_FIELDS = ("start_rho_dot", "start_rho_ddot", "start_rho_dddot", "T_brake", "T_ramp")


@dataclass(slots=True)
class PlanSegment:
    """One segment of a Plan: Clarke start and goal (m) and the segment's own duration (s).

    A plan made from a moving state (replanning) also carries the state at ``t0``:
    ``start_rho_dot`` (m/s), ``start_rho_ddot`` (m/s^2), ``start_rho_dddot`` (m/s^3), and its
    profile, ``T_brake`` (s, 0 = the direct heptic) and ``T_ramp`` (s, 0 = a one-part brake); see
    :class:`common.trajectory.Motion`. All zero (and left off the wire) for a plan from rest.
    """

    start: tuple[float, float]
    goal: tuple[float, float]
    T_own: float
    start_rho_dot: tuple[float, float] = _ZERO2
    start_rho_ddot: tuple[float, float] = _ZERO2
    start_rho_dddot: tuple[float, float] = _ZERO2
    T_brake: float = 0.0
    T_ramp: float = 0.0

    def to_wire(self) -> dict[str, Any]:
        wire: dict[str, Any] = {"start": list(self.start), "goal": list(self.goal), "T_own": self.T_own}
        if any(getattr(self, name) not in (_ZERO2, 0.0) for name in _REPLAN_FIELDS):
            for name in _REPLAN_FIELDS:
                value = getattr(self, name)
                wire[name] = list(value) if isinstance(value, tuple) else value
        return wire


@dataclass(slots=True)
class Plan(Message):
    """A synchronised move: starts at sim time ``t0`` (s), lasts ``T`` (s) for every segment.

    ``replaces`` is the seq of the plan this one replaced mid-move (0: none, it started at rest).
    """

    t0: float = 0.0
    T: float = 0.0
    mode: PlanMode = PlanMode.PAPER
    segments: tuple[PlanSegment, ...] = ()
    goal_seq: int = _opt(0)
    replaces: int = _opt(0)
    TYPE: ClassVar[str] = "Plan"

    def to_wire(self) -> dict[str, Any]:
        wire = {"v": SCHEMA_VERSION, "seq": self.seq, "t": self.t, "stamp_ns": self.stamp_ns,
                "t0": self.t0, "T": self.T, "mode": self.mode, "goal_seq": self.goal_seq}
        if self.replaces:
            wire["replaces"] = self.replaces
        wire["segments"] = [s.to_wire() for s in self.segments]
        return _plain(wire)

    @property
    def t_end(self) -> float:
        return self.t0 + self.T

    @classmethod
    def _body(cls, m):
        segs = m["segments"]
        if not isinstance(segs, list) or not segs:
            raise MessageError("segments: expected a non-empty list")
        out = []
        for k, s in enumerate(segs):
            if not isinstance(s, dict):
                raise MessageError(f"segments[{k}]: expected a map")
            for name in ("start", "goal", "T_own"):
                if name not in s:
                    raise MessageError(f"segments[{k}]: missing field {name!r}")
            state = {name: _vector(f"segments[{k}].{name}", s.get(name, _ZERO2), 2)
                     for name in _REPLAN_FIELDS[:3]}
            for name in _REPLAN_FIELDS[3:]:
                state[name] = _finite(f"segments[{k}].{name}", s.get(name, 0.0))
                if state[name] < 0:
                    raise MessageError(f"segments[{k}].{name}: {state[name]} must be >= 0")
            out.append(PlanSegment(
                start=_vector(f"segments[{k}].start", s["start"], 2),
                goal=_vector(f"segments[{k}].goal", s["goal"], 2),
                T_own=_finite(f"segments[{k}].T_own", s["T_own"]), **state,
            ))
        T_ = _finite("T", m["T"])
        if T_ < 0:
            raise MessageError(f"T: {T_} must be >= 0")
        for k, seg in enumerate(out):
            if seg.T_brake > T_ or (seg.T_ramp > 0 and seg.T_ramp >= seg.T_brake):
                raise MessageError(f"segments[{k}]: T_ramp = {seg.T_ramp}, T_brake = {seg.T_brake}; "
                                   f"bound: 0 <= T_ramp < T_brake <= T = {T_} (T_ramp = 0 allowed)")
        return {"t0": _finite("t0", m["t0"]), "T": T_, "mode": _choice("mode", m["mode"], PlanMode),
                "segments": tuple(out), "goal_seq": _int("goal_seq", m.get("goal_seq", 0), 0),
                "replaces": _int("replaces", m.get("replaces", 0), 0)}


@dataclass(slots=True)
class Source(Message):
    """Setpoint source selection for one segment (:class:`SetpointSource`)."""

    source: SetpointSource = SetpointSource.TRAJECTORY
    TYPE: ClassVar[str] = "Source"

    @classmethod
    def _body(cls, m):
        return {"source": _choice("source", m["source"], SetpointSource)}

    @classmethod
    def required(cls) -> tuple[str, ...]:
        return ("source",)  # a bare {"v":1,"source":..} from a user's script is accepted

    @classmethod
    def from_wire(cls, m: Any) -> "Source":
        if isinstance(m, dict):
            m = {"seq": 0, "t": 0.0, **m}
        return super(Source, cls).from_wire(m)


@dataclass(slots=True)
class Status(Message):
    """Heartbeat of one service (1-10 Hz): lifecycle ``state``, loop ``rate_hz``, ``missed``."""

    service: str = ""
    segment: int | None = None
    state: State = State.STARTING
    rate_hz: float = 0.0
    missed: int = 0
    last_error: str = ""
    detail: dict[str, Any] = field(default_factory=dict, metadata={"optional": True})
    TYPE: ClassVar[str] = "Status"

    @classmethod
    def _body(cls, m):
        segment = m["segment"]
        if segment is not None:
            segment = _int("segment", segment, 0)
        detail = m.get("detail", {})
        if not isinstance(detail, dict):
            raise MessageError("detail: expected a map")
        return {"service": _str("service", m["service"]), "segment": segment,
                "state": _choice("state", m["state"], State), "rate_hz": _finite("rate_hz", m["rate_hz"]),
                "missed": _int("missed", m["missed"], 0),
                "last_error": _str("last_error", m["last_error"]), "detail": detail}


@dataclass(slots=True)
class Error(Message):
    """One rejected input: the key it came on and why.

    ``seq`` counts the reporting service's errors; ``input_seq`` is the rejected message's own
    ``seq`` when it could be read, else -1.
    """

    key: str = ""
    reason: str = ""
    input_seq: int = _opt(-1)
    TYPE: ClassVar[str] = "Error"

    @classmethod
    def _body(cls, m):
        input_seq = m.get("input_seq", -1)
        return {"key": _str("key", m["key"]), "reason": _str("reason", m["reason"]),
                "input_seq": _int("input_seq", input_seq, -1)}


MESSAGE_TYPES: dict[str, type[Message]] = {
    c.TYPE: c for c in (Tick, Clarke, Setpoint, Joints, Plan, Source, Status, Error)
}


def trajectory_of(p: Plan, s: PlanSegment) -> "PointToPoint | Motion":
    """The trajectory of one segment of a Plan: a PointToPoint from rest, else the Motion it names."""
    moving = any(s.start_rho_dot) or any(s.start_rho_ddot) or any(s.start_rho_dddot)
    if not moving and s.T_brake == 0.0:
        if p.T > 0.0:
            return PointToPoint(s.start, s.goal, p.T, t0=p.t0)
        return PointToPoint(s.goal, s.goal, 0.0, t0=p.t0)
    return Motion(s.start, s.goal, p.T, p.t0, s.start_rho_dot, s.start_rho_ddot, s.start_rho_dddot,
                  T_brake=s.T_brake, T_ramp=s.T_ramp)


def vec2(rho: Any) -> tuple[float, float]:
    """A Clarke 2-vector ``[re, im]`` (m) as the plain float pair messages carry (a numpy array's
    through ``tolist``: unpacking it element by element made two numpy scalars first)."""
    tolist = getattr(rho, "tolist", None)
    re, im = rho if tolist is None else tolist()
    return (float(re), float(im))


_packers = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's packer: ``msgpack.packb`` builds a new one per call, which cost a third of
    packing a per-tick message (a packer keeps no state between ``pack`` calls, also after an error)."""
    try:
        return _packers.packer
    except AttributeError:
        _packers.packer = msgpack.Packer(use_bin_type=True)
        return _packers.packer


def encode(msg: Message, extra: dict[str, Any] | None = None) -> bytes:
    """msgpack bytes of ``msg`` (a plain map with the schema version ``v``), plus ``extra`` fields
    (plain values; the contract's fields win over an extra of the same name)."""
    wire = msg.to_wire()
    if extra:
        for name, value in extra.items():  # a loop: half the instructions of update() with a generator
            if name not in wire:
                wire[name] = value
    return _packer().pack(wire)


def decode(cls: type[T], payload: bytes | bytearray | memoryview) -> T:
    """Decode and validate ``payload`` as a ``cls`` message; raise :class:`MessageError`."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"{cls.TYPE}: payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        m = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as e:
        raise MessageError(f"{cls.TYPE}: not msgpack ({type(e).__name__}: {e})") from None
    except Exception as e:  # msgpack raises a few more (UnpackValueError, OutOfData, ...)
        raise MessageError(f"{cls.TYPE}: not msgpack ({type(e).__name__})") from None
    fast = cls._fast(m)
    return fast if fast is not None else cls.from_wire(m)
