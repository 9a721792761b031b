"""The system configuration (``deploy/*.toml``): robot, simulation, limits and per-service settings.

Loaded once per process with :func:`load_config` into a :class:`Config`, whose tables are frozen,
typed dataclasses (``config.controller.kp`` is a ``float`` of :class:`ControllerConfig`). Loading
is strict: an unknown table or key, a wrong type or an impossible value raises
:class:`ConfigError` naming the file, the table, the key, the value and the bound. Each table's
keys, types, defaults, bounds and meanings are the fields of its dataclass (:data:`SCHEMA` maps
table names to them), which the README's reference table is generated from and tested against
(``python -m common.wire.config`` prints it).

Units: SI throughout (m, s, rad); joint values positive = shortening (README, Conventions).
"""

from __future__ import annotations

import math
import tomllib
import typing
from dataclasses import Field, dataclass, field, fields
from enum import StrEnum
from functools import cache
from pathlib import Path
from typing import Any, Callable

from common.clarke import JointLayout
from common.trajectory import PlanMode
from common.wire.keys import DEFAULT_ROBOT

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where services and ``clarkeflow router`` meet by default."""
HEARTBEAT_TIMEOUT_S = 1.0
"""A live service without a Status heartbeat for this long (s) is frozen (common.runtime.health);
services send four heartbeats per timeout (:func:`common.runtime.node.status_rate_hz`)."""
MIN_HEARTBEAT_TIMEOUT_S = 0.4
"""The shortest heartbeat timeout, s: four heartbeats at the contract's fastest Status rate (10 Hz).
A shorter one would declare a beating peer frozen."""


@dataclass(frozen=True)
class BusSettings:
    """Where a session goes: Zenoh mode, endpoints to connect to and listen on, robot name."""

    mode: str = "peer"
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    listen: tuple[str, ...] = ()
    robot: str = DEFAULT_ROBOT
    config_file: str | None = None
    heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S
    explicit: frozenset[str] = frozenset()
    """Which of ``mode``, ``connect``, ``listen`` were given on the command line: only those
    override a Zenoh config file; the others just fill in what the file leaves unset."""
    secure_dir: str | None = None
    """Secure mode: the keystore directory (``clarkeflow secure init``); the session is a client
    over mutual TLS with the certificate of ``identity`` (README, "Secure mode")."""
    identity: str | None = None
    """Secure mode: the certificate (common name) the session connects with."""


class ConfigError(ValueError):
    """An invalid configuration file or value."""


# ------------------------------------------------------------------------------------------ keys

@dataclass(frozen=True)
class Bound:
    """The admissible values of a key: a test, and what an error says the value must be."""

    test: Callable[[Any], bool]
    text: str
    """Completes "must be ...", e.g. ``"> 0"``."""


POSITIVE = Bound(lambda x: x > 0, "> 0")
NON_NEGATIVE = Bound(lambda x: x >= 0, ">= 0")
JOINTS = Bound(lambda n: n >= 3, ">= 3 (joints of a segment)")
ENDPOINT = Bound(lambda e: "/" in e, "an endpoint like 'tcp/127.0.0.1:7447'")
ZENOH_MODE = Bound(lambda m: m in ("peer", "client", "router"), "one of ['peer', 'client', 'router']")


def key(default: Any, doc: str, bound: Bound | None = None) -> Any:
    """A table key: its default, its description (the README's) and its bound (for a list: of each item)."""
    return field(default=default, metadata={"doc": doc, "bound": bound})


@dataclass(frozen=True)
class RobotConfig:
    """``[robot]``: the robot's name and the design every segment has unless ``[segments.<k>]`` says otherwise."""

    name: str = key(DEFAULT_ROBOT, "robot name, the <robot> of every key")
    segments: int = key(4, "number of segments K", POSITIVE)
    n: int = key(5, "joints per segment (default for every segment)", JOINTS)
    d: float = key(0.01, "joint distance from the centre line, m", POSITIVE)
    l: float = key(0.07, "segment length, m", POSITIVE)
    psi_offset: float = key(0.0, "angle of joint 1, rad (psi_i = offset + 2 pi (i-1)/n)")


@dataclass(frozen=True)
class ZenohConfig:
    """``[zenoh]``: how the services' sessions meet (see :class:`BusSettings`)."""

    mode: str = key("peer", "session mode of the services", ZENOH_MODE)
    connect: tuple[str, ...] = key((DEFAULT_ENDPOINT,), "endpoints every service connects to", ENDPOINT)
    listen: tuple[str, ...] = key((), "endpoints every service listens on ([] = ephemeral loopback for peers)",
                                  ENDPOINT)
    router_listen: tuple[str, ...] = key((DEFAULT_ENDPOINT,), "endpoints `clarkeflow router` listens on", ENDPOINT)
    heartbeat_timeout_s: float = key(HEARTBEAT_TIMEOUT_S, "a live peer without a Status heartbeat for this long is "
                                     "frozen (its Status goes out four times per timeout), s",
                                     Bound(lambda s: s >= MIN_HEARTBEAT_TIMEOUT_S, f">= {MIN_HEARTBEAT_TIMEOUT_S}"))


@dataclass(frozen=True)
class SimConfig:
    """``[sim]``: the hardware-abstraction layer's clock, actuators and measurement noise."""

    dt: float = key(0.01, "sampling time, s", POSITIVE)
    tau: float = key(0.2, "PT1 time constant of every actuator, s", POSITIVE)
    noise: float = key(1e-4, "amplitude of the uniform measurement noise, m", NON_NEGATIVE)
    seed: int = key(0, "seed of the measurement noise", NON_NEGATIVE)
    resend_s: float = key(0.25, "lockstep: re-publish a tick not answered within this, s", POSITIVE)
    command_timeout_s: float = key(0.5, "no fresh command for this long: hold and report, s", POSITIVE)
    resume_after_s: float = key(0.05, "realtime: a hold at least this long ends with a rate-limited resume, s",
                                POSITIVE)
    warmup_ticks: int = key(50, "realtime: ticks stepped when every command is in (not on deadlines) before "
                                "the wall clock starts", NON_NEGATIVE)


@dataclass(frozen=True)
class RealtimeConfig:
    """``[realtime]``: CPU scheduling of the processes in realtime runs (:mod:`common.runtime.scheduling`)."""

    policy: str = key("fifo", "CPU scheduling of the control chain: fifo, rr (real-time, needs root/CAP_SYS_NICE) "
                              "or other", Bound(lambda m: m in ("fifo", "rr", "other"), "one of ['fifo', 'rr', 'other']"))
    priority: int = key(50, "real-time priority of the control chain (fifo/rr), 1-99",
                        Bound(lambda p: 1 <= p <= 99, "in 1..99"))
    cpus: tuple[int, ...] = key((), "CPUs the control chain is pinned to ([] = any)", NON_NEGATIVE)
    mlockall: bool = key(False, "lock the control chain's memory (no page faults mid-tick)")
    observer_nice: int = key(10, "nice value of observers (logger, recorder, planner), 0-19",
                             Bound(lambda n: 0 <= n <= 19, "in 0..19"))


@dataclass(frozen=True)
class LimitsConfig:
    """``[limits]``: the joint limits every planned and limited setpoint respects."""

    v_max: float = key(0.01, "joint velocity limit, m/s", POSITIVE)
    a_max: float = key(0.01, "joint acceleration limit, m/s^2", POSITIVE)


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: the control law (paper section VI) and the controller's timing."""

    kp: float = key(10.0, "proportional gain K_P = kp I", NON_NEGATIVE)
    kd: float = key(0.0, "derivative gain K_D = kd I", NON_NEGATIVE)
    tau_ff: float = key(0.2, "pre-compensation time constant (the actuators' tau), s", NON_NEGATIVE)
    r_max: float = key(0.0, "radial saturation of the Clarke command, m (0 = off)", NON_NEGATIVE)
    setpoint_wait_s: float = key(0.004, "realtime: wait this long for the tick's setpoint, then extrapolate, s",
                                 NON_NEGATIVE)
    stale_s: float = key(0.5, "an input older than this (sim time) is stale: hold, s", POSITIVE)
    external_timeout_s: float = key(0.5, "external stream silent this long (wall): hold, s", POSITIVE)
    external_extrapolate_s: float = key(
        0.2, "extrapolate the newest external setpoint by its age up to this; later: brake, s", NON_NEGATIVE)


@dataclass(frozen=True)
class TrajectoryConfig:
    """``[trajectory]``: the trajectory generator's duration rule, replanning and setpoint preview."""

    mode: PlanMode = key(PlanMode.PAPER, "manifold limits: paper or exact")
    t_user: float = key(0.0, "minimum duration of a move, s", NON_NEGATIVE)
    on_new_goal: str = key("replan", "a newer goal set mid-move: replan from the moving state at once, or queue it "
                                     "until the move ends", Bound(lambda m: m in ("replan", "queue"),
                                                                   "one of ['replan', 'queue']"))
    preview_ticks: int = key(5, "ticks of setpoints per message (1 = one message per tick): the generator "
                                "commits to them, so a goal set that arrives after its start tick was "
                                "committed starts up to preview_ticks - 1 ticks late",
                             Bound(lambda p: 1 <= p <= 101, "1-101"))


@dataclass(frozen=True)
class PlannerConfig:
    """``[planner]``: the goal sampler's workspace (paper section IV) and the move sequence."""

    phi_max: float = key(2 * math.pi / 3, "largest bending angle sampled, rad", POSITIVE)
    theta_max: float = key(math.pi, "bending planes sampled in [-theta_max, theta_max), rad", POSITIVE)
    seed: int = key(1, "seed of the goal sampler", NON_NEGATIVE)
    moves: int = key(1, "point-to-point moves (0 = forever)", NON_NEGATIVE)
    settle_s: float = key(1.0, "sim time to wait after a move ends before the next, s", NON_NEGATIVE)
    uniform_area: bool = key(False, "sample the disc uniformly in area (not the paper's default)")


@dataclass(frozen=True)
class ExternalConfig:
    """``[external]``: the external-input encoder (joint streams of another robot design)."""

    tolerance_m: float = key(1e-4, "off-manifold residual tolerated before projecting, m", POSITIVE)
    d_ref: float = key(0.0, "reference distance of external layouts, m (0 = from the layout)", NON_NEGATIVE)
    switch_time_s: float = key(0.0, "minimum blend time when switching source, s (0 = from limits)",
                               NON_NEGATIVE)
    psi: tuple[float, ...] = key((), "joint angles of the external design, rad ([] = every message carries its "
                                     "layout)")
    d: tuple[float, ...] = key((), "joint distance(s) of the external design, m: one value or one per psi")
    phi_max: float = key(2 * math.pi / 3, "external inputs bending further are rejected, rad", POSITIVE)
    velocity_window_s: float = key(
        0.05, "setpoint velocity/acceleration: least-squares fit over this much of the stream, s", POSITIVE)


SCHEMA: dict[str, type] = {
    "robot": RobotConfig,
    "zenoh": ZenohConfig,
    "sim": SimConfig,
    "realtime": RealtimeConfig,
    "limits": LimitsConfig,
    "controller": ControllerConfig,
    "trajectory": TrajectoryConfig,
    "planner": PlannerConfig,
    "external": ExternalConfig,
}
"""Table name -> its dataclass, in the README's order; each is a field of :class:`Config`."""

SEGMENT_KEYS: dict[str, tuple[type, str]] = {
    "n": (int, "joints of this segment"),
    "psi": (list, "joint angles, rad (overrides n and psi_offset)"),
    "d": (float, "joint distance(s), m: one number or one per joint"),
    "l": (float, "segment length, m"),
    "start": (list, "start configuration [re, im] in Clarke coordinates, m"),
}
"""The keys a ``[segments.<k>]`` table may override (type, description); see :class:`SegmentConfig`."""


@cache
def table_keys(table: type) -> tuple[tuple[Field, Any], ...]:
    """The keys of a table dataclass, in order: ``(field, type)``, the type resolved from its annotation."""
    hints = typing.get_type_hints(table)
    return tuple((f, hints[f.name]) for f in fields(table))


# --------------------------------------------------------------------------------------- config

@dataclass(frozen=True)
class SegmentConfig:
    """One segment's design: joint angles ``psi`` (rad), distances ``d`` (m), length ``l`` (m)."""

    index: int
    psi: tuple[float, ...]
    d: tuple[float, ...]
    l: float
    start: tuple[float, float] = (0.0, 0.0)

    @property
    def n(self) -> int:
        return len(self.psi)

    def layout(self) -> JointLayout:
        """The segment's :class:`common.clarke.JointLayout`."""
        return JointLayout(self.psi, self.d)


@dataclass(frozen=True)
class Config:
    """A whole validated configuration: one typed table per TOML table, and the K segments."""

    path: str
    robot: RobotConfig
    zenoh: ZenohConfig
    sim: SimConfig
    realtime: RealtimeConfig
    limits: LimitsConfig
    controller: ControllerConfig
    trajectory: TrajectoryConfig
    planner: PlannerConfig
    external: ExternalConfig
    segments: tuple[SegmentConfig, ...]
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)
    """The parsed TOML document, for :meth:`with_values`."""

    @property
    def K(self) -> int:
        return len(self.segments)

    def bus(self) -> BusSettings:
        """The session settings the ``[zenoh]`` table and the robot name give."""
        z = self.zenoh
        return BusSettings(mode=z.mode, connect=z.connect, listen=z.listen, robot=self.robot.name,
                           heartbeat_timeout_s=z.heartbeat_timeout_s)

    def layouts(self) -> list[JointLayout]:
        """Every segment's layout, segment 0 (base) first."""
        return [s.layout() for s in self.segments]

    def with_values(self, **tables: dict[str, Any]) -> "Config":
        """A copy with some table values replaced (validated like the file).

        Example: ``config.with_values(sim={"seed": 3}, segments={"0": {"n": 3}})``.
        """
        raw = {k: dict(v) for k, v in self.raw.items()}
        for t, values in tables.items():
            raw.setdefault(t, {}).update(values)
        return parse_config(raw, self.path)


# ----------------------------------------------------------------------------------- validation

def _value(where: str, name: str, value: Any, typ: Any, bound: Bound | None = None) -> Any:
    """``value`` checked against the type ``typ`` (float, int, str, bool, a StrEnum or
    ``tuple[item, ...]`` from a TOML list) and ``bound``; returned as that type."""
    if typing.get_origin(typ) is tuple:
        (item, _) = typing.get_args(typ)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} {name}: expected a list of {item.__name__}, got "
                              f"{type(value).__name__} {value!r}")
        return tuple(_value(where, f"{name}[{i}]", v, item, bound) for i, v in enumerate(value))
    if isinstance(typ, type) and issubclass(typ, StrEnum):
        member = typ._value2member_map_.get(_value(where, name, value, str))
        if member is None:
            raise ConfigError(f"{where} {name}: impossible value {value!r} (must be one of "
                              f"{[m.value for m in typ]})")
        return member
    if typ is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
        if ok and not math.isfinite(value):
            raise ConfigError(f"{where} {name}: must be finite, got {value}")
    elif typ is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, typ)
    if not ok:
        raise ConfigError(f"{where} {name}: expected {typ.__name__}, got {type(value).__name__} {value!r}")
    if bound is not None and not bound.test(value):
        raise ConfigError(f"{where} {name}: impossible value {value!r} (must be {bound.text})")
    return value


def _table(path: str, name: str, table: type, given: Any) -> Any:
    """One validated table: the given keys over the defaults."""
    if not isinstance(given, dict):
        raise ConfigError(f"{path}: [{name}] must be a table, got {type(given).__name__}")
    spec = table_keys(table)
    known = [f.name for f, _ in spec]
    extra = set(given) - set(known)
    if extra:
        raise ConfigError(f"{path}: [{name}] unknown key(s) {sorted(extra)}; known: {sorted(known)}")
    return table(**{f.name: _value(f"{path}: [{name}]", f.name, given.get(f.name, f.default), typ,
                                   f.metadata["bound"]) for f, typ in spec})


def parse_config(raw: dict[str, Any], path: str = "<config>") -> Config:
    """Validate a parsed TOML document; see :data:`SCHEMA` and :data:`SEGMENT_KEYS`."""
    unknown = set(raw) - set(SCHEMA) - {"segments"}
    if unknown:
        raise ConfigError(f"{path}: unknown table(s) {sorted(unknown)}; known: {sorted(SCHEMA) + ['segments']}")
    tables = {name: _table(path, name, table, raw.get(name, {})) for name, table in SCHEMA.items()}
    segments = _parse_segments(raw.get("segments", {}), tables["robot"], path)
    return Config(path=path, segments=segments, raw=raw, **tables)


def _parse_segments(given: Any, robot: RobotConfig, path: str) -> tuple[SegmentConfig, ...]:
    K = robot.segments
    if not isinstance(given, dict):
        raise ConfigError(f"{path}: [segments] must be a table of [segments.<k>] tables")
    for k in given:
        if not (k.isdigit() and int(k) < K):
            raise ConfigError(f"{path}: [segments.{k}] is not a segment index in 0..{K - 1}")
    out = []
    for k in range(K):
        where = f"{path}: [segments.{k}]"
        seg = given.get(str(k), {})
        if not isinstance(seg, dict):
            raise ConfigError(f"{where} must be a table")
        extra = set(seg) - set(SEGMENT_KEYS)
        if extra:
            raise ConfigError(f"{where} unknown key(s) {sorted(extra)}; known: {sorted(SEGMENT_KEYS)}")
        if "psi" in seg:
            psi = _value(where, "psi", seg["psi"], tuple[float, ...])
            if "n" in seg and seg["n"] != len(psi):
                raise ConfigError(f"{where} n = {seg['n']} disagrees with {len(psi)} psi values")
        else:
            n = _value(where, "n", seg.get("n", robot.n), int, JOINTS)
            psi = tuple(robot.psi_offset + 2 * math.pi * i / n for i in range(n))
        if len(psi) < 3:
            raise ConfigError(f"{where} psi: {len(psi)} joints, a segment needs at least 3")
        d_value = seg.get("d", robot.d)
        if isinstance(d_value, list):
            d = _value(where, "d", d_value, tuple[float, ...])
            if len(d) != len(psi):
                raise ConfigError(f"{where} d: expected {len(psi)} values, got {len(d)} (one per joint)")
        else:
            d = (_value(where, "d", d_value, float),) * len(psi)
        if any(x <= 0 for x in d):
            raise ConfigError(f"{where} d: every distance must be > 0, got {list(d)}")
        l = _value(where, "l", seg.get("l", robot.l), float, POSITIVE)
        start = _value(where, "start", seg.get("start", [0.0, 0.0]), tuple[float, ...])
        if len(start) != 2:
            raise ConfigError(f"{where} start: expected 2 values, got {len(start)} ([re, im])")
        sc = SegmentConfig(index=k, psi=psi, d=d, l=l, start=(start[0], start[1]))
        try:
            sc.layout()
        except ValueError as e:
            raise ConfigError(f"{where}: invalid joint layout: {e}") from None
        out.append(sc)
    return tuple(out)


def read_toml(path: str | Path, what: str = "config file") -> dict[str, Any]:
    """The parsed TOML document at ``path``; a :class:`ConfigError` naming the file (and ``what``
    it should be) if it is missing or not valid TOML. The one TOML reader of the project."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such {what}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML configuration file."""
    return parse_config(read_toml(path), str(Path(path)))


def default_config_path() -> Path:
    """``deploy/demo.toml`` of this checkout."""
    return Path(__file__).resolve().parents[2] / "deploy" / "demo.toml"


__all__ = ["Config", "ConfigError", "SCHEMA", "SEGMENT_KEYS", "SegmentConfig", "RobotConfig", "ZenohConfig",
           "SimConfig", "RealtimeConfig", "LimitsConfig", "ControllerConfig", "TrajectoryConfig", "PlannerConfig", "ExternalConfig",
           "BusSettings", "Bound", "key", "table_keys", "load_config", "parse_config", "read_toml",
           "default_config_path", "reference_table"]


def _type_name(typ: Any) -> str:
    """How the README names a key's TOML type."""
    if typing.get_origin(typ) is tuple:
        return "list"
    return "str" if issubclass(typ, StrEnum) else typ.__name__


def reference_table() -> str:
    """The README's configuration reference, generated from :data:`SCHEMA` (``python -m common.wire.config``)."""
    named = {2 * math.pi / 3: "2π/3", math.pi: "π"}
    rows = ["| Table | Key | Type | Default | Description |", "|---|---|---|---|---|"]
    for name, table in SCHEMA.items():
        for f, typ in table_keys(table):
            default = f.default
            if isinstance(default, bool):
                shown = str(default).lower()
            elif isinstance(default, float):
                shown = named.get(default, f"{default:g}")
            elif isinstance(default, str):
                shown = f'"{default}"'
            elif isinstance(default, tuple):
                shown = str(list(default)).replace("'", '"')
            else:
                shown = str(default)
            rows.append(f"| `[{name}]` | `{f.name}` | {_type_name(typ)} | `{shown}` | {f.metadata['doc']} |")
    for name, (typ, doc) in SEGMENT_KEYS.items():
        rows.append(f"| `[segments.<k>]` | `{name}` | {typ.__name__} | from `[robot]` | {doc} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(reference_table())
