"""The baseline of the ``lockstep`` section: a minimal chain with the same hops as clarkeflow's.

    python -m services.tools.bench.minimal_chain sim --connect EP --segments K --ticks N --out FILE [--rate HZ]
    python -m services.tools.bench.minimal_chain encoder|controller --connect EP --segment k [--realtime]

One sim, K encoders and K controllers as separate processes, peers linked directly after the
router's gossip, declared express publishers, blocking ``recv()`` on Zenoh FIFO channels, and
msgpack maps of the same size as the real messages: sim -> ``joints/measured`` -> encoder ->
``measured`` -> controller -> ``joints/command`` -> sim, in lockstep (the sim publishes tick k+1
when every command of tick k is in). Nothing is validated, planned, controlled or logged: what it
costs is the floor of the transport and of Python's hand-offs for the chain's 3 hops per tick
(``shared/reference/realtime_floor.md`` measured such a chain at about 1000 ticks/s here). The sim
writes its tick rate to ``--out``; :func:`run` starts everything and returns the figures.

``--same-messages`` adds what clarkeflow's chain sends besides the 3 hops, so that the two send the
same messages per tick: the sim also publishes a ``clock`` tick, a trajectory process answers it
with one Setpoint-sized message per segment (for the next tick, as clarkeflow's does), and each
controller waits for the setpoint of its tick too and publishes a second, Clarke-sized message
(clarkeflow's ``command``, which only observers read). With ``--preview P`` (the default:
``[trajectory] preview_ticks``, as clarkeflow's generator) the setpoints go out as clarkeflow's
do: one message per segment every P ticks, with P - 1 rows of 7 floats for the ticks after its
own. For 4 segments that is 21 puts and 17 deliveries per tick with P = 1, 17.8 and 13.8 with P = 5.

``--rate HZ`` (the ``realtime`` section's baseline): the sim publishes tick k at ``start + k / HZ``
on wall time instead of when tick k - 1 is complete, and every process runs ``SCHED_FIFO`` at the
chain's default priority (set before its session opens, so Zenoh's threads inherit it; one warning
and the default policy where the OS refuses), as clarkeflow's chain does in realtime runs. The sim
then records each tick's latency (just before its first put -> the last command of the tick in) and
the commands that arrived after the tick's deadline (``start + (k + 1) / HZ``), as clarkeflow's sim
counts missed deadlines; a late tick delays the next one (nothing is held or skipped).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import zenoh

from common.runtime.scheduling import Scheduling, apply_scheduling
from common.wire.config import RealtimeConfig, TrajectoryConfig
from services.tools.bench.instructions import InstructionCounter, per_tick_by_role
from services.tools.bench.system import System, by_group_ms_per_tick, by_role_ms_per_tick, summary, wait_file
from services.tools.process_cpu import CpuMeter

ROOT_KEY = "bench/minimal"
PREVIEW = TrajectoryConfig().preview_ticks
"""Setpoint ticks per message of the same-message chain: clarkeflow's default."""
N_JOINTS = 5
WARMUP_TICKS = 50


def _session(connect: str) -> zenoh.Session:
    from common.runtime.session import zenoh_config
    from common.wire.config import BusSettings
    return zenoh.open(zenoh_config(BusSettings(mode="peer", connect=(connect,))))


def _publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(key, priority=zenoh.Priority.REAL_TIME, express=True)


def _message(seq: int, t: float, n: int) -> bytes:
    return msgpack.packb({"v": 1, "seq": seq, "t": t, "stamp_ns": time.time_ns(),
                          "q" if n > 2 else "rho": [0.001 * i for i in range(n)]})


def _forward(session: zenoh.Session, k: int, inp: str, out: str, n: int) -> None:
    """Receive a message on ``inp``, publish one of ``n`` values with its seq on ``out``; forever."""
    sub = session.declare_subscriber(f"{ROOT_KEY}/{k}/{inp}", zenoh.handlers.FifoChannel(64))
    pub = _publisher(session, f"{ROOT_KEY}/{k}/{out}")
    token = session.liveliness().declare_token(f"{ROOT_KEY}/@alive/{inp}-{out}/{k}")  # noqa: F841 (kept alive)
    while True:
        m = msgpack.unpackb(sub.recv().payload.to_bytes())
        pub.put(_message(m["seq"], m["t"], n))


def _controller(session: zenoh.Session, k: int) -> None:
    """``--same-messages``: wait for the measurement and the setpoint of a tick (its own message or a
    preview row), publish two messages."""
    measured = session.declare_subscriber(f"{ROOT_KEY}/{k}/measured", zenoh.handlers.FifoChannel(64))
    setpoints = session.declare_subscriber(f"{ROOT_KEY}/{k}/setpoint", zenoh.handlers.FifoChannel(64))
    joints, clarke = (_publisher(session, f"{ROOT_KEY}/{k}/{out}") for out in ("command", "clarke_command"))
    token = session.liveliness().declare_token(f"{ROOT_KEY}/@alive/measured-command/{k}")  # noqa: F841
    ready: set[int] = set()
    while True:
        m = msgpack.unpackb(measured.recv().payload.to_bytes())
        while m["seq"] not in ready:
            sp = msgpack.unpackb(setpoints.recv().payload.to_bytes())
            ready.update(range(sp["seq"], sp["seq"] + 1 + len(sp.get("preview", ()))))
        ready = {s for s in ready if s > m["seq"]}
        joints.put(_message(m["seq"], m["t"], N_JOINTS))
        clarke.put(_message(m["seq"], m["t"], 2))


def _trajectory(session: zenoh.Session, segments: int, preview: int) -> None:
    """``--same-messages``: on tick k, when tick k + 1 has no setpoint yet, one setpoint per segment
    for the ``preview`` ticks from k + 1 (tick 0: from 0)."""
    clock = session.declare_subscriber(f"{ROOT_KEY}/clock", zenoh.handlers.FifoChannel(64))
    pubs = [_publisher(session, f"{ROOT_KEY}/{k}/setpoint") for k in range(segments)]
    token = session.liveliness().declare_token(f"{ROOT_KEY}/@alive/clock-setpoint/0")  # noqa: F841
    committed = -1
    while True:
        m = msgpack.unpackb(clock.recv().payload.to_bytes())
        while committed < m["seq"] + 1:
            first = max(committed + 1, m["seq"])
            rows = [[j * 0.01] + [0.001] * 6 for j in range(first + 1, first + preview)]
            for pub in pubs:
                pub.put(_setpoint(first, rows))
            committed = first + preview - 1


def _setpoint(seq: int, rows: list[list[float]]) -> bytes:
    """A Setpoint-sized map: three Clarke vectors, a source, and the preview rows (if any)."""
    m = {"v": 1, "seq": seq, "t": seq * 0.01, "stamp_ns": time.time_ns(), "rho": [0.001, 0.002],
         "rho_dot": [0.0, 0.0], "rho_ddot": [0.0, 0.0], "source": "trajectory"}
    if rows:
        m["preview"] = rows
    return msgpack.packb(m)


def _sim(session: zenoh.Session, segments: int, ticks: int, out: Path, same_messages: bool = False,
         rate_hz: float | None = None) -> None:
    pubs = [_publisher(session, f"{ROOT_KEY}/{k}/joints") for k in range(segments)]
    clock = _publisher(session, f"{ROOT_KEY}/clock") if same_messages else None
    sub = session.declare_subscriber(f"{ROOT_KEY}/*/command", zenoh.handlers.FifoChannel(256))
    alive = f"{ROOT_KEY}/@alive/**"
    while len([r for r in session.liveliness().get(alive, timeout=0.5) if r.ok]) < 2 * segments + same_messages:
        time.sleep(0.1)
    time.sleep(0.5)
    Path(f"{out}.started").write_text(str(time.time_ns()))
    dt = 1.0 / rate_hz if rate_hz else 0.0
    stamps, latencies_us, missed = [], [], 0
    start = time.perf_counter() + dt
    for tick in range(ticks):
        if rate_hz:
            time.sleep(max(0.0, start + tick * dt - time.perf_counter()))
        stamps.append(time.perf_counter())
        payload = msgpack.packb({"v": 1, "seq": tick, "t": tick * 0.01, "stamp_ns": time.time_ns(),
                                 "q": [0.0] * N_JOINTS})
        for pub in pubs:
            pub.put(payload)
        if clock is not None:
            clock.put(msgpack.packb({"v": 1, "seq": tick, "t": tick * 0.01, "stamp_ns": time.time_ns(),
                                     "dt": 0.01, "lockstep": not rate_hz}))
        got = 0
        while got < segments:
            if msgpack.unpackb(sub.recv().payload.to_bytes())["seq"] == tick:
                got += 1
                if rate_hz and time.perf_counter() > start + (tick + 1) * dt and tick >= WARMUP_TICKS:
                    missed += 1
        if rate_hz and tick >= WARMUP_TICKS:
            latencies_us.append(1e6 * (time.perf_counter() - stamps[-1]))
    stamps.append(time.perf_counter())
    steady = stamps[WARMUP_TICKS:] if len(stamps) > 2 * WARMUP_TICKS else stamps
    result = {"ticks": ticks, "ticks_per_s": (len(steady) - 1) / (steady[-1] - steady[0])}
    if rate_hz:
        result.update(rate_hz=rate_hz, missed=missed, latency_us=[round(x, 1) for x in latencies_us])
    out.write_text(json.dumps(result))


def run(segments: int = 4, ticks: int = 3000, log_dir: Path | None = None, same_messages: bool = False,
        instructions: bool = False, rate_hz: float | None = None, preview: int = PREVIEW) -> dict:
    """Start the minimal chain (own router), run ``ticks`` lockstep ticks; ticks/s and CPU ms per tick,
    also per role and thread group as the chain's (``same_messages``: the variant with clarkeflow's
    messages per tick, see the module docstring). ``instructions``: also count each process's
    user-space instructions (:mod:`services.tools.bench.instructions`; slows the run). ``rate_hz``:
    realtime at that rate under ``SCHED_FIFO`` instead (module docstring); then also ``missed``
    (commands after their tick's deadline), ``latency_us`` (its summary) and ``cpu_percent`` (all processes but
    the router, 100 = one core), each over the ticks after the first :data:`WARMUP_TICKS`. ``preview``:
    setpoint ticks per message (``same_messages``)."""
    with tempfile.TemporaryDirectory(prefix="bench-minimal-") as tmp:
        base = Path(log_dir) if log_dir else Path(tmp)
        out = base / "minimal.json"
        for stale in (out, Path(f"{out}.started")):
            stale.unlink(missing_ok=True)
        with System(base) as system:
            me = "services.tools.bench.minimal_chain"
            same = ("--same-messages",) if same_messages else ()
            rt = ("--realtime",) if rate_hz else ()
            for k in range(segments):
                system.start_module(f"encoder/{k}", me, "encoder", "--connect", system.endpoint, "--segment", str(k),
                                    *rt)
                system.start_module(f"controller/{k}", me, "controller", "--connect", system.endpoint,
                                    "--segment", str(k), *same, *rt)
            if same_messages:
                system.start_module("trajectory", me, "trajectory", "--connect", system.endpoint,
                                    "--segments", str(segments), "--preview", str(preview), *rt)
            system.start_module("sim", me, "sim", "--connect", system.endpoint, "--segments", str(segments),
                                "--ticks", str(ticks), "--out", str(out), *same,
                                *(("--rate", repr(rate_hz)) if rate_hz else ()))
            if not wait_file(Path(f"{out}.started"), 120.0, system):
                raise RuntimeError(f"the minimal chain did not start: {system.tail('sim')}")
            cpu = CpuMeter(system.pids())  # over the ticks only (start-up, imports excluded)
            cpu.start()
            counter = InstructionCounter(system.pids(exclude=("router",))) if instructions else None
            if counter is not None:
                counter.start()
            per_tick_s = 1.0 / rate_hz if rate_hz else 0.0
            if not wait_file(out, 30 + ticks * max(per_tick_s * 1.5, 0.5 if instructions else 0.05), system,
                             poll=0.05):
                raise RuntimeError(f"the minimal chain did not finish: {system.tail('sim')}")
            cpu.stop()
            counts = counter.stop() if counter is not None else None
            data = json.loads(out.read_text())
        total_cpu = sum(v for name, v in cpu.seconds.items() if name != "router")
        threads = {name: groups for name, groups in cpu.thread_seconds.items() if name != "router"}
        result = {"segments": segments, "ticks": ticks, "same_messages": same_messages,
                  **({"preview": preview} if same_messages else {}),
                  "ticks_per_s": round(data["ticks_per_s"], 1), "cpu_ms_per_tick": round(1e3 * total_cpu / ticks, 3),
                  "cpu_ms_per_tick_by_role": by_role_ms_per_tick(threads, ticks),
                  "cpu_ms_per_tick_by_group": by_group_ms_per_tick(threads, ticks),
                  **({"minstr_per_tick": per_tick_by_role(counts, ticks)} if counts is not None else {})}
        if rate_hz:
            result.update(rate_hz=rate_hz, missed=data["missed"], latency_us=summary(data["latency_us"], 1),
                          cpu_percent=round(100.0 * total_cpu / cpu.wall_s, 1))
        return result


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m services.tools.bench.minimal_chain")
    p.add_argument("role", choices=("sim", "encoder", "controller", "trajectory"))
    p.add_argument("--connect", required=True)
    p.add_argument("--segment", type=int, default=0)
    p.add_argument("--segments", type=int, default=4)
    p.add_argument("--ticks", type=int, default=3000)
    p.add_argument("--out", type=Path)
    p.add_argument("--same-messages", action="store_true", help="clarkeflow's messages per tick (module docstring)")
    p.add_argument("--preview", type=int, default=PREVIEW, help="trajectory: setpoint ticks per message")
    p.add_argument("--rate", type=float, help="sim: tick on wall time at this rate, Hz (default: lockstep)")
    p.add_argument("--realtime", action="store_true", help="run SCHED_FIFO as the chain does in realtime runs")
    args = p.parse_args(argv)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    if args.realtime or args.rate:
        rt = RealtimeConfig()
        warning = apply_scheduling(Scheduling.chain(rt.policy, rt.priority)).warning
        if warning:
            print(warning, file=sys.stderr, flush=True)
    session = _session(args.connect)
    try:
        if args.role == "sim":
            _sim(session, args.segments, args.ticks, args.out, args.same_messages, args.rate)
        elif args.role == "encoder":
            _forward(session, args.segment, "joints", "measured", 2)
        elif args.role == "trajectory":
            _trajectory(session, args.segments, args.preview)
        elif args.same_messages:
            _controller(session, args.segment)
        else:
            _forward(session, args.segment, "measured", "command", N_JOINTS)
    except (KeyboardInterrupt, SystemExit, zenoh.ZError):
        pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
