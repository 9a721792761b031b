"""The system configuration (``deploy/*.toml``): robot, simulation, limits and per-service settings.

Loaded once per process with :func:`load_config` and validated strictly: an unknown table or key,
a wrong type or an impossible value raises :class:`ConfigError` naming the file, the table, the
key, the value and the bound. Every field, its type, default and meaning is listed in
:data:`SCHEMA`, which the README's reference table is tested against.

Units: SI throughout (m, s, rad); joint values positive = shortening (README, Conventions).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from common.wire.keys import DEFAULT_ROBOT

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where services and ``clarkeflow router`` meet by default."""
HEARTBEAT_TIMEOUT_S = 0.5
"""A live service without a Status heartbeat for this long (s) is frozen (common.runtime.health)."""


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


class ConfigError(ValueError):
    """An invalid configuration file or value."""


def _positive(x: float) -> bool:
    return x > 0


def _non_negative(x: float) -> bool:
    return x >= 0


def _numbers(xs: list) -> bool:
    return all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in xs)


# table -> key -> (type, default, check, description). ``float`` accepts ints.
Check = Callable[[Any], bool] | None
SCHEMA: dict[str, dict[str, tuple[type, Any, Check, str]]] = {
    "robot": {
        "name": (str, "demo", None, "robot name, the <robot> of every key"),
        "segments": (int, 4, _positive, "number of segments K"),
        "n": (int, 5, lambda n: n >= 3, "joints per segment (default for every segment)"),
        "d": (float, 0.01, _positive, "joint distance from the centre line, m"),
        "l": (float, 0.07, _positive, "segment length, m"),
        "psi_offset": (float, 0.0, math.isfinite, "angle of joint 1, rad (psi_i = offset + 2 pi (i-1)/n)"),
    },
    "zenoh": {
        "mode": (str, "peer", lambda m: m in ("peer", "client", "router"), "session mode of the services"),
        "connect": (list, [DEFAULT_ENDPOINT], None, "endpoints every service connects to"),
        "listen": (list, [], None, "endpoints every service listens on ([] = ephemeral loopback for peers)"),
        "router_listen": (list, [DEFAULT_ENDPOINT], None, "endpoints `clarkeflow router` listens on"),
        "heartbeat_timeout_s": (float, HEARTBEAT_TIMEOUT_S, _positive,
                                "a live peer without a Status heartbeat for this long is frozen, s"),
    },
    "sim": {
        "dt": (float, 0.01, _positive, "sampling time, s"),
        "tau": (float, 0.2, _positive, "PT1 time constant of every actuator, s"),
        "noise": (float, 1e-4, _non_negative, "amplitude of the uniform measurement noise, m"),
        "seed": (int, 0, _non_negative, "seed of the measurement noise"),
        "resend_s": (float, 0.25, _positive, "lockstep: re-publish a tick not answered within this, s"),
        "command_timeout_s": (float, 0.5, _positive, "no fresh command for this long: hold and report, s"),
        "resume_after_s": (float, 0.05, _positive,
                           "realtime: a hold at least this long ends with a rate-limited resume, s"),
    },
    "realtime": {
        "policy": (str, "fifo", lambda m: m in ("fifo", "rr", "other"),
                   "CPU scheduling of the control chain: fifo, rr (real-time, needs root/CAP_SYS_NICE) or other"),
        "priority": (int, 50, lambda p: 1 <= p <= 99, "real-time priority of the control chain (fifo/rr), 1-99"),
        "cpus": (list, [], lambda xs: all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in xs),
                 "CPUs the control chain is pinned to ([] = any)"),
        "mlockall": (bool, False, None, "lock the control chain's memory (no page faults mid-tick)"),
        "observer_nice": (int, 10, lambda n: 0 <= n <= 19, "nice value of observers (logger, recorder, planner), 0-19"),
    },
    "limits": {
        "v_max": (float, 0.01, _positive, "joint velocity limit, m/s"),
        "a_max": (float, 0.01, _positive, "joint acceleration limit, m/s^2"),
    },
    "controller": {
        "kp": (float, 10.0, _non_negative, "proportional gain K_P = kp I"),
        "kd": (float, 0.0, _non_negative, "derivative gain K_D = kd I"),
        "tau_ff": (float, 0.2, _non_negative, "pre-compensation time constant (the actuators' tau), s"),
        "r_max": (float, 0.0, _non_negative, "radial saturation of the Clarke command, m (0 = off)"),
        "setpoint_wait_s": (float, 0.004, _non_negative,
                            "realtime: wait this long for the tick's setpoint, then extrapolate, s"),
        "stale_s": (float, 0.5, _positive, "an input older than this (sim time) is stale: hold, s"),
        "external_timeout_s": (float, 0.5, _positive, "external stream silent this long (wall): hold, s"),
        "external_extrapolate_s": (float, 0.2, _non_negative,
                                   "extrapolate the newest external setpoint by its age up to this; later: brake, s"),
    },
    "trajectory": {
        "mode": (str, "paper", lambda m: m in ("paper", "exact"), "manifold limits: paper or exact"),
        "t_user": (float, 0.0, _non_negative, "minimum duration of a move, s"),
        "on_new_goal": (str, "replan", lambda m: m in ("replan", "queue"),
                        "a newer goal set mid-move: replan from the moving state at once, or queue it until the move ends"),
    },
    "planner": {
        "phi_max": (float, 2 * math.pi / 3, _positive, "largest bending angle sampled, rad"),
        "theta_max": (float, math.pi, _positive, "bending planes sampled in [-theta_max, theta_max), rad"),
        "seed": (int, 1, _non_negative, "seed of the goal sampler"),
        "moves": (int, 1, _non_negative, "point-to-point moves (0 = forever)"),
        "settle_s": (float, 1.0, _non_negative, "sim time to wait after a move ends before the next, s"),
        "uniform_area": (bool, False, None, "sample the disc uniformly in area (not the paper's default)"),
    },
    "external": {
        "tolerance_m": (float, 1e-4, _positive, "off-manifold residual tolerated before projecting, m"),
        "d_ref": (float, 0.0, _non_negative, "reference distance of external layouts, m (0 = from the layout)"),
        "switch_time_s": (float, 0.0, _non_negative, "minimum blend time when switching source, s (0 = from limits)"),
        "psi": (list, [], _numbers, "joint angles of the external design, rad ([] = every message carries its layout)"),
        "d": (list, [], _numbers, "joint distance(s) of the external design, m: one value or one per psi"),
        "phi_max": (float, 2 * math.pi / 3, _positive, "external inputs bending further are rejected, rad"),
        "velocity_window_s": (float, 0.05, _positive,
                              "setpoint velocity/acceleration: least-squares fit over this much of the stream, s"),
    },
}
SEGMENT_KEYS: dict[str, tuple[type, str]] = {
    "n": (int, "joints of this segment"),
    "psi": (list, "joint angles, rad (overrides n and psi_offset)"),
    "d": (float, "joint distance(s), m: one number or one per joint"),
    "l": (float, "segment length, m"),
    "start": (list, "start configuration [re, im] in Clarke coordinates, m"),
}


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

    def layout(self):
        """The segment's :class:`common.clarke.JointLayout`."""
        from common.clarke import JointLayout
        return JointLayout(self.psi, self.d)


@dataclass(frozen=True)
class Config:
    """A whole validated configuration. ``section(name)`` gives a table as a dict."""

    path: str
    tables: dict[str, dict[str, Any]]
    segments: tuple[SegmentConfig, ...]
    raw: dict[str, Any] = field(repr=False, default_factory=dict)

    @property
    def robot(self) -> str:
        return self.tables["robot"]["name"]

    @property
    def K(self) -> int:
        return len(self.segments)

    def __getattr__(self, name: str) -> Any:
        tables = self.__dict__.get("tables", {})
        if name in tables:
            return _Table(tables[name])
        raise AttributeError(name)

    def bus(self) -> BusSettings:
        z = self.tables["zenoh"]
        return BusSettings(mode=z["mode"], connect=tuple(z["connect"]), listen=tuple(z["listen"]),
                           robot=self.robot, heartbeat_timeout_s=z["heartbeat_timeout_s"])

    def layouts(self) -> list:
        return [s.layout() for s in self.segments]

    def with_values(self, **tables: dict[str, Any]) -> "Config":
        """A copy with some table values replaced (validated like the file)."""
        raw = {k: dict(v) for k, v in self.raw.items()}
        for t, values in tables.items():
            raw.setdefault(t, {}).update(values)
        return parse_config(raw, self.path)


class _Table(dict):
    def __getattr__(self, name: str) -> Any:
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None


def _check_value(where: str, key: str, value: Any, typ: type, check: Check) -> Any:
    if typ is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
        if ok and not math.isfinite(value):
            raise ConfigError(f"{where} {key}: must be finite, got {value}")
    elif typ is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    else:
        ok = isinstance(value, typ)
    if not ok:
        raise ConfigError(f"{where} {key}: expected {typ.__name__}, got {type(value).__name__} {value!r}")
    if check is not None and not check(value):
        raise ConfigError(f"{where} {key}: impossible value {value!r}")
    return value


def _floats(where: str, key: str, value: Any, length: int | None = None) -> tuple[float, ...]:
    if not isinstance(value, list):
        raise ConfigError(f"{where} {key}: expected a list of numbers, got {type(value).__name__}")
    if length is not None and len(value) != length:
        raise ConfigError(f"{where} {key}: expected {length} values, got {len(value)}")
    return tuple(_check_value(where, f"{key}[{i}]", v, float, None) for i, v in enumerate(value))


def parse_config(raw: dict[str, Any], path: str = "<config>") -> Config:
    """Validate a parsed TOML document; see :data:`SCHEMA`."""
    unknown = set(raw) - set(SCHEMA) - {"segments"}
    if unknown:
        raise ConfigError(f"{path}: unknown table(s) {sorted(unknown)}; known: {sorted(SCHEMA) + ['segments']}")
    tables: dict[str, dict[str, Any]] = {}
    for table, spec in SCHEMA.items():
        given = raw.get(table, {})
        if not isinstance(given, dict):
            raise ConfigError(f"{path}: [{table}] must be a table")
        extra = set(given) - set(spec)
        if extra:
            raise ConfigError(f"{path}: [{table}] unknown key(s) {sorted(extra)}; known: {sorted(spec)}")
        values = {}
        for key, (typ, default, check, _doc) in spec.items():
            values[key] = _check_value(f"{path}: [{table}]", key, given.get(key, default), typ, check)
        for key in ("connect", "listen", "router_listen"):
            if table == "zenoh" and not all(isinstance(e, str) and "/" in e for e in values[key]):
                raise ConfigError(f"{path}: [zenoh] {key}: expected endpoints like 'tcp/127.0.0.1:7447'")
        tables[table] = values
    segments = _parse_segments(raw.get("segments", {}), tables["robot"], path)
    return Config(path=path, tables=tables, segments=segments, raw=raw)


def _parse_segments(given: Any, robot: dict[str, Any], path: str) -> tuple[SegmentConfig, ...]:
    K = robot["segments"]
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
            psi = _floats(where, "psi", seg["psi"])
            if "n" in seg and seg["n"] != len(psi):
                raise ConfigError(f"{where} n = {seg['n']} disagrees with {len(psi)} psi values")
        else:
            n = _check_value(where, "n", seg.get("n", robot["n"]), int, lambda n: n >= 3)
            psi = tuple(robot["psi_offset"] + 2 * math.pi * i / n for i in range(n))
        if len(psi) < 3:
            raise ConfigError(f"{where} psi: {len(psi)} joints, a segment needs at least 3")
        d_value = seg.get("d", robot["d"])
        if isinstance(d_value, list):
            d = _floats(where, "d", d_value, len(psi))
        else:
            d = (_check_value(where, "d", d_value, float, None),) * len(psi)
        if any(x <= 0 for x in d):
            raise ConfigError(f"{where} d: every distance must be > 0, got {list(d)}")
        l = _check_value(where, "l", seg.get("l", robot["l"]), float, _positive)
        start = _floats(where, "start", seg.get("start", [0.0, 0.0]), 2)
        sc = SegmentConfig(index=k, psi=psi, d=d, l=l, start=(start[0], start[1]))
        try:
            sc.layout()
        except ValueError as e:
            raise ConfigError(f"{where}: invalid joint layout: {e}") from None
        out.append(sc)
    return tuple(out)


def load_config(path: str | Path) -> Config:
    """Read and validate a TOML configuration file."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such config file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    return parse_config(raw, str(p))


def default_config_path() -> Path:
    """``deploy/demo.toml`` of this checkout."""
    return Path(__file__).resolve().parents[2] / "deploy" / "demo.toml"


__all__ = ["Config", "ConfigError", "SCHEMA", "SEGMENT_KEYS", "SegmentConfig", "load_config",
           "parse_config", "default_config_path"]


def reference_table() -> str:
    """The README's configuration reference, generated from :data:`SCHEMA` (``python -m common.wire.config``)."""
    named = {2 * math.pi / 3: "2π/3", math.pi: "π"}
    rows = ["| Table | Key | Type | Default | Description |", "|---|---|---|---|---|"]
    for table, spec in SCHEMA.items():
        for key, (typ, default, _check, doc) in spec.items():
            if isinstance(default, bool):
                shown = str(default).lower()
            elif isinstance(default, float):
                shown = named.get(default, f"{default:g}")
            elif isinstance(default, str):
                shown = f'"{default}"'
            else:
                shown = str(default).replace("'", '"')
            rows.append(f"| `[{table}]` | `{key}` | {typ.__name__} | `{shown}` | {doc} |")
    for key, (typ, doc) in SEGMENT_KEYS.items():
        rows.append(f"| `[segments.<k>]` | `{key}` | {typ.__name__} | from `[robot]` | {doc} |")
    return "\n".join(rows)


if __name__ == "__main__":
    print(reference_table())
