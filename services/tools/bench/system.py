"""Process plumbing of the benchmarks: config copies, a real router, service processes, /proc CPU.

Everything runs on loopback with multicast scouting off (``common.runtime.session.zenoh_config``); every
process started here is stopped (SIGTERM, then SIGKILL after a grace period) when the
:class:`System` context exits, also on errors.
"""

from __future__ import annotations

import json
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Sequence

from common.wire.permissions import default_identity

ROOT = Path(__file__).resolve().parents[3]
DEMO_CONFIG = ROOT / "deploy" / "demo.toml"
STOP_GRACE_S = 8.0


# --------------------------------------------------------------------------- statistics

def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) with linear interpolation; NaN for no values."""
    if not values:
        return float("nan")
    xs = sorted(values)
    pos = (len(xs) - 1) * q / 100.0
    lo = int(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def summary(values: Sequence[float], digits: int = 3) -> dict[str, float]:
    """count, min, p50, p90, p99, max and mean of ``values`` (rounded)."""
    if not values:
        return {"count": 0, "min": None, "p50": None, "p90": None, "p99": None, "max": None, "mean": None}
    return {"count": len(values), "min": round(min(values), digits),
            "p50": round(percentile(values, 50), digits), "p90": round(percentile(values, 90), digits),
            "p99": round(percentile(values, 99), digits), "max": round(max(values), digits),
            "mean": round(sum(values) / len(values), digits)}


# --------------------------------------------------------------------------- machine

def loadavg() -> list[float]:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return []


def machine_info() -> dict[str, Any]:
    """What the figures were measured on, and how busy the machine was when the run started."""
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for mod in ("numpy", "msgpack", "zenoh"):
        try:
            m = __import__(mod)
            v = getattr(m, "__version__", None) or getattr(m, "version", None)
            versions[mod] = ".".join(map(str, v)) if isinstance(v, tuple) else str(v)
        except Exception:  # noqa: BLE001 - a missing optional module just is not reported
            versions[mod] = None
    if versions.get("zenoh") in (None, "None"):
        try:
            from importlib.metadata import version
            versions["zenoh"] = version("eclipse-zenoh")
        except Exception:  # noqa: BLE001
            pass
    mem_gib = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gib = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "memory_gib": mem_gib, "python": platform.python_version(),
            "platform": platform.platform(), **{f"{k}_version": v for k, v in versions.items()},
            "loadavg_start": loadavg(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


# --------------------------------------------------------------------------- CPU per tick

def by_role_ms_per_tick(thread_seconds: dict[str, dict[str, float]], ticks: int) -> dict[str, dict[str, float]]:
    """CPU ms per tick per service role (``encoder/2`` -> ``encoder``; the mean over a role's
    processes), split as :func:`thread_cpu_seconds` groups them (``main``: the service loop,
    ``python``: other Python threads, ``zenoh``: Zenoh's), plus ``total``."""
    roles: dict[str, list[dict[str, float]]] = {}
    for name, groups in thread_seconds.items():
        roles.setdefault(name.split("/")[0], []).append(groups)
    out = {}
    for role, rows in roles.items():
        out[role] = {g: round(1e3 * sum(r[g] for r in rows) / len(rows) / max(1, ticks), 3) for g in rows[0]}
        out[role]["total"] = round(sum(out[role].values()), 3)
    return out


def by_group_ms_per_tick(thread_seconds: dict[str, dict[str, float]], ticks: int) -> dict[str, float]:
    """CPU ms per tick of all processes together per thread group (``main``, ``python``, ``zenoh``)."""
    out: dict[str, float] = {}
    for groups in thread_seconds.values():
        for g, secs in groups.items():
            out[g] = out.get(g, 0.0) + secs
    return {g: round(1e3 * secs / max(1, ticks), 3) for g, secs in out.items()}


# --------------------------------------------------------------------------- configs

def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(doc: dict[str, Any]) -> str:
    """TOML text of a config document (tables of scalars and lists, nested tables as [a.b])."""
    lines: list[str] = []

    def table(prefix: str, t: dict[str, Any]) -> None:
        scalars = {k: v for k, v in t.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in t.items() if isinstance(v, dict)}
        if prefix and (scalars or not subs):
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {_toml_value(v)}")
        if scalars:
            lines.append("")
        for k, v in subs.items():
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", doc)
    return "\n".join(lines) + "\n"


def config_copy(out_dir: Path, name: str, base: Path = DEMO_CONFIG, **tables: dict[str, Any]) -> Path:
    """Write a copy of ``base`` with some values replaced, e.g. ``robot={"segments": 8}``."""
    from common.wire.config import load_config, read_toml
    doc = read_toml(base)
    for t, values in tables.items():
        doc.setdefault(t, {}).update(values)
    path = out_dir / f"{name}.toml"
    path.write_text(dump_toml(doc))
    load_config(path)  # validate now: a bad copy fails here, not in 12 child processes
    return path


# --------------------------------------------------------------------------- processes

def free_port() -> int:
    from services.tools.demo import free_port as _free_port
    return _free_port()


class System:
    """A router on a free loopback port plus any processes started with :meth:`start`.

    Processes are ``python -m <module> ...`` children with cwd = the checkout root, each with a
    log file in ``log_dir``; all are stopped when the context exits.
    """

    def __init__(self, log_dir: Path, config: Path = DEMO_CONFIG, router: bool = True,
                 secure_dir: Path | None = None, router_realtime: bool = False) -> None:
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.config = Path(config)
        self.secure_dir = secure_dir
        self.endpoint = f"{'tls' if secure_dir else 'tcp'}/127.0.0.1:{free_port()}"
        self.procs: dict[str, subprocess.Popen] = {}
        self._router = router
        self._router_realtime = router_realtime

    def secure_args(self, identity: str) -> list[str]:
        """``--secure DIR --identity NAME`` in secure mode (``secure_dir``), else nothing."""
        return ["--secure", str(self.secure_dir), "--identity", identity] if self.secure_dir else []

    def __enter__(self) -> "System":
        if self._router:
            self.start_module("router", "services.cli", "router", "--config", str(self.config),
                              "--listen", self.endpoint,
                              *(["--secure", str(self.secure_dir)] if self.secure_dir else []),
                              *(["--realtime"] if self._router_realtime else []))
            from services.tools.demo import wait_port
            if not wait_port(self.endpoint, timeout=30.0):
                self.stop_all()
                raise RuntimeError(f"router did not come up on {self.endpoint}: {self.tail('router')}")
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop_all()

    def start_module(self, name: str, module: str, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        log = open(self.log_dir / f"{name.replace('/', '-')}.log", "w")
        p = subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, stdin=subprocess.DEVNULL,
                             stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})})
        log.close()
        self.procs[name] = p
        return p

    def start_service(self, service: str, *args: str, segment: int | None = None,
                      config: Path | None = None, module: str = "services.cli",
                      env: dict[str, str] | None = None) -> subprocess.Popen:
        """``clarkeflow <service> --config C --connect <router> [--segment k] args``.

        ``module`` may be a wrapper taking ``run <clarkeflow arguments>`` (services.tools.bench.experiment).
        """
        cmd = ([] if module == "services.cli" else ["run"]) + [service, "--config", str(config or self.config),
                                                              "--connect", self.endpoint]
        if segment is not None:
            cmd += ["--segment", str(segment)]
        cmd += self.secure_args(default_identity(service, segment, "--external" in args))
        name = service if segment is None else f"{service}/{segment}"
        return self.start_module(name, module, *cmd, *args, env=env)

    def pids(self, exclude: Iterable[str] = ()) -> dict[str, int]:
        skip = set(exclude)
        return {name: p.pid for name, p in self.procs.items() if name not in skip}

    def check_running(self) -> None:
        """Raise if a started process has exited (with the tail of its log)."""
        for name, p in self.procs.items():
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited with {p.returncode}: {self.tail(name)}")

    def tail(self, name: str, chars: int = 1500) -> str:
        path = self.log_dir / f"{name.replace('/', '-')}.log"
        try:
            return path.read_text()[-chars:]
        except OSError:
            return "(no log)"

    def wait_alive(self, names: set[str], timeout: float = 60.0) -> None:
        """Wait until every ``service[/k]`` in ``names`` has its liveliness token up."""
        import zenoh
        from common.runtime.node import alive_services
        from common.runtime.session import zenoh_config
        from common.wire.config import BusSettings
        from common.wire.keys import Keys
        session = zenoh.open(zenoh_config(BusSettings(mode="client", connect=(self.endpoint,), identity="observer",
                                                      secure_dir=str(self.secure_dir) if self.secure_dir else None)))
        try:
            deadline = time.monotonic() + timeout
            missing = set(names)
            while time.monotonic() < deadline:
                self.check_running()
                missing = set(names) - alive_services(session, Keys("demo"), timeout=0.5)
                if not missing:
                    return
                time.sleep(0.1)
            raise RuntimeError(f"not alive after {timeout} s: {sorted(missing)}")
        finally:
            session.close()

    def stop_all(self) -> dict[str, int | None]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + STOP_GRACE_S
        codes: dict[str, int | None] = {}
        for name, p in self.procs.items():
            try:
                codes[name] = p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                codes[name] = p.wait()
        self.procs.clear()
        return codes


def wait_file(path: Path, timeout: float, system: System | None = None, poll: float = 0.02) -> bool:
    """Wait until ``path`` exists (while every process of ``system`` keeps running)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            return True
        if system is not None:
            system.check_running()
        time.sleep(poll)
    return path.exists()
