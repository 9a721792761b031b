"""``clarkeflow up``: start every service of a launch descriptor as its own OS process, supervised.

Reads the launch descriptor (``deploy/launch.toml``: which services, how many encoders and
controllers, which endpoints they connect to, restart policy), starts the entries placed on
``--host`` in stages (:data:`START_STAGES`: the logger first, so its recording starts at tick 0;
then the planner, until its first goal set is out, so a lockstep run plans its first move at the
tick the goals name; then the rest), waits until each one's liveliness token is up, restarts
crashed processes with exponential back-off, SIGKILLs and restarts frozen ones (a watchdog on
their Status heartbeat, ``watchdog_s``), and on SIGINT/SIGTERM stops them all (SIGTERM, then
SIGKILL after a grace period). Children also get SIGTERM from the kernel if the launcher itself
dies, so no orphans.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, ClassVar, Sequence

from common.wire import messages as msg
from common.runtime.node import Node, alive_services
from common.runtime.stop_deadline import DUMP_SIGNAL, STOP_DEADLINE_S
from common.wire.keys import service_id
from common.wire.config import HEARTBEAT_TIMEOUT_S, ConfigError, read_toml
from common.runtime.health import PeerHealth
from common.runtime.cli import RESTART_ENV, load, service_parser
from common.runtime.tls import SecureConfigError, check_identity
from common.wire.permissions import default_identity

SERVICES = ("sim", "encoder", "controller", "trajectory", "planner", "logger")
PER_SEGMENT = ("encoder", "controller")
RESTART_POLICIES = ("never", "on-failure", "always")
STOP_GRACE_S = 5.0
DUMP_WAIT_S = 0.5
"""A process that ignored its SIGTERM, or that the watchdog replaces, has this long to write its
stacks before its SIGKILL, s (:func:`kill_showing_stacks`)."""
SUPERVISOR_STOP_DEADLINE_S = 3 * STOP_GRACE_S + DUMP_WAIT_S + STOP_DEADLINE_S
"""A supervisor's own stop deadline (``Node(stop_deadline_s=...)``): it waits up to three graces for
its children (:meth:`Supervisor.stop_all`: the ordered ones, the rest, the logger), then closes, s."""
STOPPED_LAST = ("logger",)
"""Services :meth:`Supervisor.stop_all` stops once every other process has exited (or its grace has
passed): the logger records the others' last messages and final Status, and writes its file's
footer with the machine to itself. Stopped among a dozen stopping processes on a loaded machine, at
nice 10, its stop could run past its deadline and leave the last part without its footer."""
MAX_BACKOFF_S = 8.0
WATCHDOG_S = 5 * HEARTBEAT_TIMEOUT_S
"""Default ``watchdog_s``: a process whose Status heartbeat has been silent this long (five heartbeat
timeouts, 5 s) while it still exists is SIGKILLed and restarted under its restart policy, s. Short
enough to replace a frozen service in seconds, long enough that a process starved of CPU on a
loaded 2-core machine (heartbeats 2.6 s apart were seen at a load average of 30) is left alone.
Not for the sim unless its own entry sets it: a restarted sim halts (its actuator state died with
it), so replacing a frozen sim would end the run, while a frozen one resumes on SIGCONT."""
HEARING_S = HEARTBEAT_TIMEOUT_S
"""The watchdog counts silence only while the supervisor heard at least one of its processes within
this (1 s): when it hears nobody (its router down, its own process starved of CPU) the silence says
nothing about any one process."""
DEFAULTS = {"host": "local", "restart": "on-failure", "max_restarts": 5, "backoff_s": 0.5, "connect": [],
            "watchdog_s": WATCHDOG_S}
ENTRY_KEYS = {"name", "segments", "args", "external", *DEFAULTS}
START_STAGES = ("logger", "planner")
"""Services started one stage after the other, each waited for (see :class:`StartGates`), before the rest."""
START_TIMEOUT_S = 30.0


def default_launch_path() -> Path:
    return Path(__file__).resolve().parents[2] / "deploy" / "launch.toml"


@dataclass(frozen=True)
class ProcessSpec:
    """One OS process to run: ``clarkeflow <service> [--segment k] <args>``."""

    service: str
    segment: int | None
    args: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    host: str = "local"
    restart: str = "on-failure"
    max_restarts: int = 5
    backoff_s: float = 0.5
    watchdog_s: float = WATCHDOG_S
    """Heartbeat silence after which the supervisor SIGKILLs the still existing process, s (0 = off)."""

    unblocks_signals: ClassVar[bool] = True
    """Its :meth:`command` (``services.cli``) unblocks SIGINT/SIGTERM once it handles them: the
    supervisor starts it with both blocked (see :func:`_start_service`)."""

    @property
    def name(self) -> str:
        return service_id(self.service, self.segment)

    @property
    def alive_name(self) -> str:
        """Name under ``@alive`` (the external encoder registers as ``external``)."""
        if self.service == "encoder" and "--external" in self.args:
            return service_id("external", self.segment)
        return self.name

    def command(self, config_path: str, robot: str | None) -> list[str]:
        cmd = [sys.executable, "-m", "services.cli", self.service, "--config", config_path]
        if self.segment is not None:
            cmd += ["--segment", str(self.segment)]
        for endpoint in self.connect:
            cmd += ["--connect", endpoint]
        if robot:
            cmd += ["--robot", robot]
        return cmd + list(self.args)


def parse_launch(raw: dict, K: int, path: str = "<launch>") -> list[ProcessSpec]:
    """Validate a launch descriptor against a robot of K segments; one spec per process."""
    unknown = set(raw) - {"defaults", "service"}
    if unknown:
        raise ConfigError(f"{path}: unknown table(s) {sorted(unknown)}; known: ['defaults', 'service']")
    defaults = dict(DEFAULTS)
    given = raw.get("defaults", {})
    if not isinstance(given, dict):
        raise ConfigError(f"{path}: [defaults] must be a table, got {type(given).__name__}")
    extra = set(given) - set(DEFAULTS)
    if extra:
        raise ConfigError(f"{path}: [defaults] unknown key(s) {sorted(extra)}; known: {sorted(DEFAULTS)}")
    defaults.update(given)
    specs = []
    entries = raw.get("service", [])
    if not isinstance(entries, list) or not all(isinstance(entry, dict) for entry in entries):
        raise ConfigError(f"{path}: service must be an array of tables ([[service]] entries)")
    for i, entry in enumerate(entries):
        where = f"{path}: [[service]] #{i + 1}"
        extra = set(entry) - ENTRY_KEYS
        if extra:
            raise ConfigError(f"{where} unknown key(s) {sorted(extra)}; known: {sorted(ENTRY_KEYS)}")
        name = entry.get("name")
        if name not in SERVICES:
            raise ConfigError(f"{where} name: {name!r} is not one of {list(SERVICES)}")
        e = {**defaults, **entry}
        if name == "sim" and "watchdog_s" not in entry:
            e["watchdog_s"] = 0.0  # only its own entry arms it: see WATCHDOG_S
        if e["restart"] not in RESTART_POLICIES:
            raise ConfigError(f"{where} restart: {e['restart']!r} is not one of {list(RESTART_POLICIES)}")
        if isinstance(e["max_restarts"], bool) or not isinstance(e["max_restarts"], int) or e["max_restarts"] < 0:
            raise ConfigError(f"{where} max_restarts: expected an int >= 0, got {e['max_restarts']!r}")
        if isinstance(e["backoff_s"], bool) or not isinstance(e["backoff_s"], (int, float)) \
                or not 0 <= e["backoff_s"] < float("inf"):
            raise ConfigError(f"{where} backoff_s: expected a number >= 0, got {e['backoff_s']!r}")
        if isinstance(e["watchdog_s"], bool) or not isinstance(e["watchdog_s"], (int, float)) \
                or not 0 <= e["watchdog_s"] < float("inf"):
            raise ConfigError(f"{where} watchdog_s: expected a number >= 0 (0 = off), got {e['watchdog_s']!r}")
        if not isinstance(e["host"], str) or not e["host"]:
            raise ConfigError(f"{where} host: expected a non-empty string, got {e['host']!r}")
        for key in ("args", "connect"):
            value = e.get(key, [])
            if not isinstance(value, list) or not all(isinstance(a, str) for a in value):
                raise ConfigError(f"{where} {key}: expected a list of strings, got {value!r}")
        args = list(e.get("args", []))
        if not isinstance(e.get("external", False), bool):
            raise ConfigError(f"{where} external: expected true or false, got {e['external']!r}")
        if e.get("external"):
            if name != "encoder":
                raise ConfigError(f"{where} external: only an encoder can be external, not {name}")
            args.append("--external")
        segs = e.get("segments", "all" if name in PER_SEGMENT else None)
        if name in PER_SEGMENT:
            if segs == "all":
                segs = list(range(K))
            if not isinstance(segs, list) or not all(isinstance(k, int) and not isinstance(k, bool)
                                                     and 0 <= k < K for k in segs):
                raise ConfigError(f"{where} segments: expected \"all\" or a list of indices in 0..{K - 1}, got {segs!r}")
        elif segs is not None:
            raise ConfigError(f"{where} segments: {name} is one process for the whole robot")
        for k in (segs if segs is not None else [None]):
            specs.append(ProcessSpec(service=name, segment=k, args=tuple(args), connect=tuple(e["connect"]),
                                     host=e["host"], restart=e["restart"], max_restarts=e["max_restarts"],
                                     backoff_s=float(e["backoff_s"]), watchdog_s=float(e["watchdog_s"])))
    names = [s.alive_name for s in specs]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ConfigError(f"{path}: service(s) {sorted(dup)} listed twice")
    return specs


def load_launch(path: str | Path, K: int) -> list[ProcessSpec]:
    """Read and validate a launch descriptor (see :func:`parse_launch`)."""
    return parse_launch(read_toml(path, "launch descriptor"), K, str(Path(path)))


def _die_with_parent() -> None:
    """preexec: SIGTERM this child when the launcher dies (Linux prctl PR_SET_PDEATHSIG)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)
    except OSError:
        pass


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _start_service() -> None:
    """preexec of a ``clarkeflow`` child: :func:`_die_with_parent`, and SIGINT/SIGTERM blocked
    (the mask survives exec). ``services.cli.main`` unblocks them once its handler is installed, so
    a stop sent while the interpreter starts stays pending and ends in exit 0 instead of killing
    the process before it has run a line."""
    _die_with_parent()
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)


def process_stopped(pid: int) -> bool:
    """Whether ``pid`` is stopped (SIGSTOP, a debugger): state ``T`` or ``t`` in ``/proc/<pid>/stat``;
    False where that cannot be read (not Linux, gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("T", "t")
    except (OSError, IndexError):
        return False


def kill_showing_stacks(popens: Sequence[subprocess.Popen]) -> bool:
    """SIGKILL (and reap) ``popens``; first, every one that can run writes its threads' stacks to its
    log (:data:`common.runtime.stop_deadline.DUMP_SIGNAL`, :data:`DUMP_WAIT_S` for all of them): where
    a frozen or stubborn process hung. A stopped process cannot write them and is killed at once.
    Whether any was asked for its stacks."""
    dumping = [p for p in popens if p.poll() is None and not process_stopped(p.pid)]
    for p in dumping:
        p.send_signal(DUMP_SIGNAL)
    if dumping:
        time.sleep(DUMP_WAIT_S)
    for p in popens:
        p.kill()
        p.wait()
    return bool(dumping)


@dataclass
class Proc:
    """A supervised process and its history."""

    spec: ProcessSpec
    popen: subprocess.Popen | None = None
    restarts: int = 0
    next_start: float = 0.0
    exits: list[int] = field(default_factory=list)
    pids: list[int] = field(default_factory=list)
    started_at: list[float] = field(default_factory=list)
    """time.monotonic() of each start, one per pid."""
    given_up: bool = False
    watchdog_kills: int = 0


def start_stages(procs: Sequence[Proc]) -> list[tuple[str | None, list[Proc]]]:
    """The start order: one ``(service, procs)`` stage per :data:`START_STAGES` entry present, then
    ``(None, everything else)``; the descriptor's order is kept within a stage."""
    stages = [(name, [p for p in procs if p.spec.service == name]) for name in START_STAGES]
    stages = [(name, group) for name, group in stages if group]
    rest = [p for p in procs if p.spec.service not in START_STAGES]
    return stages + ([(None, rest)] if rest else [])


class StartGates:
    """When a start stage is done, seen through the launcher's own Zenoh session.

    ``logger``: every logger's liveliness token is up. ``planner``: the planner's Status says its
    first goal set is out (``detail.moves_issued >= 1``; the goals are latched, so a service started
    afterwards cannot miss them). Subscribes at construction: create it before starting the planner.
    """

    def __init__(self, node: Node) -> None:
        self.node = node
        self._goals_out = threading.Event()

        def on_status(sample) -> None:
            try:
                status = msg.decode(msg.Status, sample.payload.to_bytes())
            except msg.MessageError:
                return
            if status.detail.get("moves_issued", 0) >= 1:
                self._goals_out.set()

        self._sub = node.session.declare_subscriber(node.keys.status("planner"), on_status)

    def ready(self, stage: str, procs: Sequence[Proc]) -> bool:
        if stage == "logger":
            wanted = {p.spec.alive_name for p in procs}
            return wanted <= alive_services(self.node.session, self.node.keys, timeout=0.5)
        if stage == "planner":
            return self._goals_out.is_set()
        raise ValueError(f"no start gate for {stage!r}")

    def close(self) -> None:
        self._sub.undeclare()

    def __enter__(self) -> "StartGates":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


STAGE_READY = {"logger": "the liveliness token is up", "planner": "the first goal set is out"}


class Supervisor:
    """Starts, watches, restarts and stops a set of service processes.

    Restarts follow each process's policy (``restart``, ``max_restarts``, ``backoff_s``). Once
    :meth:`watch` gave it a session, a watchdog also replaces *frozen* processes: one whose Status
    heartbeat has been silent for more than its ``watchdog_s`` (counted from its newest Status, at
    most from its own start) while the process still exists is SIGKILLed in :meth:`poll` (once it
    has written its stacks to its log, unless it is stopped: :func:`kill_showing_stacks`) and then
    restarted like any crashed process (exit -9, so ``on-failure`` and ``always`` restart it).
    """

    def __init__(self, specs: Sequence[ProcessSpec], config_path: str, robot: str | None = None,
                 log=None, env: dict[str, str] | None = None, stdout=None) -> None:
        self.procs = [Proc(s) for s in specs]
        self.config_path, self.robot = config_path, robot
        self.log = log or (lambda text: print(f"[up] {text}", file=sys.stderr, flush=True))
        # tiny matrix products on a few cores: BLAS threads only contend with the other services
        self.env = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", **os.environ, **(env or {})}
        self.stdout = stdout
        self.stopping = False
        self.health: PeerHealth | None = None
        self._own_health = False
        self._session = None
        self._linked_since: float | None = None
        self.watchdog_kills = 0
        self.watchdog_events: list[dict] = []
        """One map per watchdog kill: ``name``, ``pid``, ``silent_s`` (heartbeat silence at the kill, s),
        ``stamp_ns`` (wall clock of the kill)."""

    def watch(self, node: Node) -> None:
        """Arm the watchdog with heartbeats seen through ``node``: its own :class:`PeerHealth` if it
        watches peers, else a new one on its session for the supervised services (closed by
        :meth:`stop_all`). Silence only counts while ``node``'s session is linked to a router or a
        peer: a client whose router is down (restarting, or its machine's link cut) hears nobody,
        and that says nothing about the processes."""
        self._session = node.session
        if node.health is not None:
            self.health = node.health
        else:
            self.health = PeerHealth(node.session, node.keys.root, node.name,
                                     peers=sorted({p.spec.alive_name for p in self.procs}))
            self._own_health = True

    def start(self, proc: Proc) -> None:
        """Start ``proc``; its environment says how often it was restarted (``CLARKEFLOW_RESTART``)."""
        cmd = proc.spec.command(self.config_path, self.robot)
        env = {**self.env, RESTART_ENV: str(proc.restarts)}
        preexec = _start_service if proc.spec.unblocks_signals else _die_with_parent
        proc.popen = subprocess.Popen(cmd, env=env, preexec_fn=preexec, stdin=subprocess.DEVNULL,
                                      stdout=self.stdout, stderr=self.stdout)
        proc.pids.append(proc.popen.pid)
        proc.started_at.append(time.monotonic())

    def start_all(self) -> None:
        """Start every process at once (no order: see :meth:`start_ordered`)."""
        for proc in self.procs:
            self.start(proc)
        self.log(f"started {len(self.procs)} processes: {', '.join(p.spec.name for p in self.procs)}")

    def start_ordered(self, node: Node, timeout: float = START_TIMEOUT_S) -> bool:
        """Start in :func:`start_stages` order, gated by :class:`StartGates` on ``node``'s session:
        the loggers (until alive), the planner (until its first goal set is out), then the rest.

        Raises RuntimeError when a stage is not ready within ``timeout`` s (each) or its process
        exits for good; returns False (the rest not started) when ``node`` is stopped meanwhile.
        """
        with StartGates(node) as gates:
            return self.start_in_stages(gates.ready, timeout, running=lambda: node.running)

    def start_in_stages(self, ready: Callable[[str, list[Proc]], bool], timeout: float = START_TIMEOUT_S,
                        running: Callable[[], bool] = lambda: True) -> bool:
        """:meth:`start_ordered` with the gate ``ready(stage, procs)`` given (tests pass their own)."""
        for stage, procs in start_stages(self.procs):
            for proc in procs:
                self.start(proc)
            if stage is None:
                break
            names = ", ".join(p.spec.name for p in procs)
            self.log(f"started {names}; the next once {STAGE_READY[stage]}")
            deadline = time.monotonic() + timeout
            while not ready(stage, procs):
                self.poll()
                if not running():
                    return False
                dead = [p.spec.name for p in procs if p.given_up]
                if dead:
                    raise RuntimeError(f"{', '.join(dead)} exited and is not restarted before "
                                       f"{STAGE_READY[stage]}: the rest not started")
                if time.monotonic() > deadline:
                    raise RuntimeError(f"{names}: not ready after {timeout:g} s (waiting until "
                                       f"{STAGE_READY[stage]}): the rest not started")
                time.sleep(0.02)
        self.log(f"started {len(self.procs)} processes: {', '.join(p.spec.name for p in self.procs)}")
        return True

    def wait_alive(self, node: Node, timeout: float) -> set[str]:
        """Wait until every process's liveliness token is up (or ``node`` is stopped); the names
        still missing."""
        wanted = {p.spec.alive_name for p in self.procs}
        deadline = time.monotonic() + timeout
        missing = wanted
        while time.monotonic() < deadline and not self.stopping and node.running:
            missing = wanted - alive_services(node.session, node.keys, timeout=0.5)
            if not missing:
                break
            self.poll()
            time.sleep(0.05)
        return missing

    def poll(self) -> list[str]:
        """Watchdog, reap exits, schedule and perform restarts; returns event lines."""
        events = []
        now = time.monotonic()
        linked_since = self._link_check(now)
        for proc in self.procs:
            self._watchdog(proc, now, linked_since, events)
            p = proc.popen
            if p is not None and p.poll() is not None:
                code = p.returncode
                proc.exits.append(code)
                proc.popen = None
                if self.stopping:
                    continue
                failed = code != 0
                wants = proc.spec.restart == "always" or (proc.spec.restart == "on-failure" and failed)
                if wants and proc.restarts < proc.spec.max_restarts:
                    delay = min(MAX_BACKOFF_S, proc.spec.backoff_s * 2 ** proc.restarts)
                    proc.next_start = now + delay
                    events.append(f"{proc.spec.name} (pid {p.pid}) exited with {code}; restart in {delay:.2f} s")
                else:
                    proc.given_up = True
                    events.append(f"{proc.spec.name} (pid {p.pid}) exited with {code}; not restarted")
            elif p is None and not proc.given_up and not self.stopping and proc.next_start and now >= proc.next_start:
                proc.restarts += 1
                proc.next_start = 0.0
                self.start(proc)
                events.append(f"restarted {proc.spec.name} (pid {proc.popen.pid}, restart {proc.restarts})")
        for e in events:
            self.log(e)
        return events

    def _link_check(self, now: float) -> float | None:
        """Since when (monotonic s) the supervisor has heard without a break: its watching session
        linked and at least one supervised process heard within :data:`HEARING_S`; None if not now
        (or nothing is watched)."""
        if self._session is None or self.health is None:
            return None
        try:
            info = self._session.info
            linked = bool(list(info.routers_zid()) or list(info.peers_zid()))
        except Exception:  # noqa: BLE001 - a closed session is simply not linked
            linked = False
        silences = [self.health.silent_s(p.spec.alive_name, now) for p in self.procs if p.popen is not None]
        linked = linked and any(s is not None and s < HEARING_S for s in silences)
        if not linked:
            self._linked_since = None
        elif self._linked_since is None:
            self._linked_since = now
        return self._linked_since

    def _watchdog(self, proc: Proc, now: float, linked_since: float | None, events: list[str]) -> None:
        """SIGKILL ``proc`` (and reap it) if it exists but its heartbeat is older than ``watchdog_s``,
        counting silence only since its start and since the watching session is linked."""
        p, limit = proc.popen, proc.spec.watchdog_s
        if self.health is None or limit <= 0 or self.stopping or p is None or p.poll() is not None \
                or linked_since is None:
            return
        silent = self.health.silent_s(proc.spec.alive_name, now)
        if silent is None:
            return
        # a token left by a previous process, or a silence while nobody could be heard, does not count
        silent = min(silent, now - proc.started_at[-1], now - linked_since)
        if silent <= limit:
            return
        dumped = kill_showing_stacks([p])
        proc.watchdog_kills += 1
        self.watchdog_kills += 1
        self.watchdog_events.append({"name": proc.spec.name, "pid": p.pid, "silent_s": round(silent, 3),
                                     "stamp_ns": time.time_ns()})
        events.append(f"watchdog: {proc.spec.name} (pid {p.pid}) sent no Status for {silent:.2f} s "
                      f"(watchdog_s {limit:g}): {'its stacks (in its log), then ' if dumped else ''}SIGKILL")

    def status_detail(self) -> dict:
        """What the supervising node's Status ``detail`` carries: every process (name, pid or None,
        restarts, watchdog kills), the total of watchdog kills and the newest kills."""
        return {"processes": [{"name": pr.spec.name, "pid": pr.popen.pid if pr.popen else None,
                               "restarts": pr.restarts, "watchdog_kills": pr.watchdog_kills}
                              for pr in self.procs],
                "watchdog_kills": self.watchdog_kills, "watchdog": self.watchdog_events[-8:]}

    def running(self) -> list[Proc]:
        return [p for p in self.procs if p.popen is not None]

    def stop_all(self, grace_s: float = STOP_GRACE_S, order: Sequence[str] = ()) -> None:
        """SIGTERM every process: those named in ``order`` first, then the rest, then
        :data:`STOPPED_LAST`, each group once the one before has exited (or after ``grace_s``);
        SIGKILL what is left ``grace_s`` after the last group's SIGTERM, once it has written its
        threads' stacks to its log (:data:`common.runtime.stop_deadline.DUMP_SIGNAL`)."""
        self.stopping = True
        first = [p for p in self.procs if p.spec.service in order]
        last = [p for p in self.procs if p.spec.service in STOPPED_LAST and p.spec.service not in order]
        rest = [p for p in self.procs if p not in first and p not in last]
        groups = [g for g in (first, rest, last) if g]
        for i, group in enumerate(groups):
            for proc in group:
                if proc.popen is not None and proc.popen.poll() is None:
                    proc.popen.send_signal(signal.SIGTERM)
            if i < len(groups) - 1:
                self._wait(group, grace_s)
        self._wait(self.procs, grace_s)
        hung = [p for p in self.procs if p.popen is not None and p.popen.poll() is None]
        for proc in hung:
            self.log(f"{proc.spec.name} (pid {proc.popen.pid}) ignored SIGTERM for {grace_s} s: "
                     f"its stacks, then SIGKILL")
        kill_showing_stacks([proc.popen for proc in hung])
        self.poll()
        if self._own_health and self.health is not None:
            self.health.close()
        self.health = None

    def _wait(self, procs: Sequence[Proc], grace_s: float) -> None:
        deadline = time.monotonic() + grace_s
        for proc in procs:
            if proc.popen is not None:
                try:
                    proc.popen.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass

    def report(self) -> list[dict]:
        """One row per OS process that ran: service, segment, pid, exit code."""
        rows = []
        for proc in self.procs:
            for i, pid in enumerate(proc.pids):
                code = proc.exits[i] if i < len(proc.exits) else None
                rows.append({"service": proc.spec.service, "segment": proc.spec.segment, "pid": pid,
                             "exit": code, "restart": i})
        return rows


def main(argv: list[str], prog: str = "clarkeflow up") -> int:
    p = service_parser(prog, __doc__.splitlines()[0])
    p.add_argument("--launch", default=str(default_launch_path()), help="launch descriptor (deploy/launch.toml)")
    p.add_argument("--host", default="local", help="start the entries placed on this host")
    p.add_argument("--check", action="store_true", help="validate the config and descriptor, start nothing")
    p.add_argument("--lockstep", action="store_true", help="start the sim in lockstep mode")
    p.add_argument("--seed", type=int, help="passed on to the planner (overrides the descriptor's args)")
    p.add_argument("--moves", type=int, help="passed on to the planner (overrides the descriptor's args)")
    args, config, settings = load(p, argv)
    try:
        specs = [s for s in load_launch(args.launch, config.K) if s.host == args.host]
    except ConfigError as e:
        p.exit(2, f"{prog}: {e}\n")
    connect = tuple(args.connect or ())
    planner_args = (("--seed", str(args.seed)) if args.seed is not None else ()) + \
        (("--moves", str(args.moves)) if args.moves is not None else ())
    specs = [_with(s, connect, args.lockstep, args.mode, planner_args, settings.secure_dir) for s in specs]
    if settings.secure_dir:  # every child's identity now: a clear error instead of a child that exits
        try:
            for s in specs:
                check_identity(settings.secure_dir, default_identity(s.service, s.segment, "--external" in s.args))
        except SecureConfigError as e:
            p.exit(2, f"{prog}: {e}\n")
    if args.check:  # one line per process, as a user would type it
        from services.cli import COMMANDS
        absent = sorted({s.service for s in specs if importlib.util.find_spec(COMMANDS[s.service][0]) is None})
        if absent:
            p.exit(2, f"{prog}: {args.launch}: service(s) {absent} are not installed\n")
        for s in specs:
            print(shlex.join(["clarkeflow", *s.command(args.config, args.robot)[3:]]))
        print(f"{prog}: {args.config} and {args.launch} are valid: {len(specs)} process(es) on host "
              f"{args.host!r}", file=sys.stderr)
        return 0
    sup = Supervisor(specs, args.config, args.robot)
    failed = False
    with Node("launcher", settings, stop_deadline_s=SUPERVISOR_STOP_DEADLINE_S) as node:
        sup.watch(node)
        try:
            started = sup.start_ordered(node)
        except RuntimeError as e:
            sup.log(str(e))
            node.set_state(msg.State.FAILED)
            started, failed = False, True
        if started:
            missing = sup.wait_alive(node, timeout=30.0)
            if node.running:
                sup.log(f"not alive after 30 s: {sorted(missing)}" if missing else "all services alive")
                node.set_state(msg.State.RUNNING)
            while node.running:
                sup.poll()
                node.detail.update(sup.status_detail())
                node.stop_event.wait(0.1)
        sup.log("stopping")
        sup.stop_all(order=("planner", "trajectory"))
    bad = [r for r in sup.report() if r["exit"] not in (0, None)]
    return 1 if bad or failed else 0


def _with(spec: ProcessSpec, connect: tuple[str, ...], lockstep: bool, mode: str | None,
          planner_args: tuple[str, ...] = (), secure_dir: str | None = None) -> ProcessSpec:
    """The spec with the launcher's own --connect/--mode/--lockstep (and --seed/--moves) passed on;
    with ``secure_dir``, ``--secure DIR --identity <its identity>`` too."""
    args = spec.args + (("--lockstep",) if lockstep and spec.service == "sim" else ())
    args += planner_args if spec.service == "planner" else ()
    args += ("--mode", mode) if mode else ()
    args += secure_args(spec, secure_dir) if secure_dir else ()
    return replace(spec, connect=spec.connect or connect, args=args)


def secure_args(spec: ProcessSpec, secure_dir: str) -> tuple[str, ...]:
    """``--secure DIR --identity NAME`` for ``spec``'s process (``controller-2``, ``external-0``, ...)."""
    return ("--secure", secure_dir,
            "--identity", default_identity(spec.service, spec.segment, "--external" in spec.args))
