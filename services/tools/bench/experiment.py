"""A/B experiments on the chain: run services with a patch applied in their own process.

    python -m services.tools.bench.experiment ab [--segments 4] [--ticks 3000] [--variants base,no-health,...] [--realtime]
                                                 [--instructions]
    python -m services.tools.bench.experiment run <clarkeflow arguments>     (what the chain starts)

Developer tool, not part of ``clarkeflow bench``: it measures what a suggested change to code
owned elsewhere would buy *before* anyone edits that code. A patch is applied at process start
(``BENCH_PATCHES=a,b`` in the environment, read here and by :mod:`services.tools.bench.sim_probe`); the
services then run unchanged otherwise. ``--instructions`` counts each role's user-space instructions
per tick (:mod:`services.tools.bench.instructions`): a figure this VM's load does not move, unlike
CPU time. Variants ``minimal`` and ``minimal-same`` run the lockstep baselines of
:mod:`services.tools.bench.minimal_chain` in the same series. Patches:

- ``no-health``: ``Node(watch_peers=False)``: no :class:`common.runtime.health.PeerHealth` watcher (no
  subscription to every other node's ``@status``).
- ``status-1hz``: Status heartbeat at 1 Hz instead of ``common.runtime.node.status_rate_hz`` (4 Hz).
- ``no-owners``: publishers without Zenoh source info and inputs without the one-publisher rule
  (:mod:`common.runtime.owners`): what telling publishers apart costs.
- ``fifo``: inputs on FIFO instead of ring channels; ``no-schema``: encodings without the per-type
  schema; ``no-command``: controllers without the Clarke ``command`` for observers.
- ``bare-encoder``: the encoder's loop replaced by the minimal chain's forwarder inside the real
  Node; ``BARE_STEPS`` puts parts of the real path back (used by :mod:`services.tools.bench.forwarder`).
- ``pin``: each process on one CPU (segment k's encoder and controller on k mod CPUs).
- ``gc-log``: every garbage collection of 0.5 ms or more logged to the service's stderr.
- ``traj-below``: the trajectory generator one real-time priority below the rest of the chain (not
  adopted: no effect shown yet).
- ``msgspec``: the per-tick types decoded by typed msgspec Structs and every map encoded by msgspec
  (needs ``pip install msgspec``, not a clarkeflow dependency; not adopted).
- ``profile``: cProfile of each service's loop into ``$BENCH_PROFILE_DIR/<service>.prof``.
- ``rx1``: Zenoh's receive runtime with one worker thread instead of two (``ZENOH_RUNTIME``);
  ``rt1``: every Zenoh runtime (app, acc, tx, rx, net) with one worker thread.

Results: `docs/realtime-chain.md`.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import tempfile
from pathlib import Path

ENV = "BENCH_PATCHES"


def _patch_node(**forced) -> None:
    from common.runtime import node as bus
    original = bus.Node.__init__
    if getattr(original, "_bench_forced", None) is not None:
        forced = {**original._bench_forced, **forced}
        original = original._bench_original

    @functools.wraps(original)
    def init(self, *args, **kwargs):
        kwargs.update(forced)
        original(self, *args, **kwargs)

    init._bench_forced = forced
    init._bench_original = original
    bus.Node.__init__ = init


def _no_owners() -> None:
    """Publish without source info and admit every publisher (the one-publisher rule off)."""
    from common.runtime import node, publisher

    def put_raw(self, payload: bytes) -> None:
        if self._latch is not None:
            self._latch.hold_raw(payload)
        self._pub.put(payload)

    publisher.Publisher.put_raw = put_raw
    node.is_shared = lambda key: True


def _fifo() -> None:
    """Inputs on Zenoh FIFO channels instead of ring channels."""
    import zenoh
    zenoh.handlers.RingChannel = zenoh.handlers.FifoChannel


def _no_schema() -> None:
    """Publishers encoded ``application/msgpack`` without the per-type schema suffix."""
    import zenoh
    from common.runtime import publisher
    from common.wire.keys import ENCODING
    publisher.encoding_of = lambda msg_type: zenoh.Encoding(ENCODING)


def _no_command() -> None:
    """Controllers publish ``joints/command`` only (not the Clarke ``command`` for observers)."""
    from common.runtime import publisher
    original = publisher.Publisher.put

    def put(self, message, extra=None):
        if self.key.endswith("/command") and not self.key.endswith("joints/command"):
            return b""
        return original(self, message, extra)

    publisher.Publisher.put = put


def _bare_encoder() -> None:
    """The encoder's loop replaced by the minimal chain's forwarder, inside the real Node (its session,
    heartbeat and health threads): what the Node's surroundings cost per message. ``BARE_STEPS``
    (comma-separated) puts parts of the real path back: ``decode`` (msg.decode), ``encode`` (the
    layout's encode_one), ``publisher`` (Publisher.put of a Clarke), ``owners`` (source_of + admit)."""
    import time
    import msgpack
    import zenoh
    from common.runtime.owners import KeyOwners, source_of
    from common.wire import messages as msg
    from services import encoder
    steps = set(os.environ.get("BARE_STEPS", "").split(","))

    def run(node, layout, k):
        key = node.keys.joints_measured(k)
        sub = node.session.declare_subscriber(key, zenoh.handlers.FifoChannel(64))
        raw = node.session.declare_publisher(node.keys.measured(k), express=True, priority=zenoh.Priority.REAL_TIME)
        pub = node.publisher(node.keys.measured(k), msg.Clarke) if "publisher" in steps else None
        owners = KeyOwners(0.5)
        node.ready()
        node.set_state("running")
        while node.running:
            sample = sub.recv()
            payload = sample.payload.to_bytes()
            if "owners" in steps:
                owners.admit(str(sample.key_expr), source_of(sample), time.perf_counter())
            if "decode" in steps:
                j = msg.decode(msg.Joints, payload)
                seq, t = j.seq, j.t
                q = j.q
            else:
                m = msgpack.unpackb(payload)
                seq, t, q = m["seq"], m["t"], m["q"]
            rho = (0.0, 0.001)
            if "encode" in steps:
                rho, off = layout.encode_one(q)
            if pub is not None:
                pub.put(msg.Clarke(seq=seq, t=t, stamp_ns=time.time_ns(), rho=rho))
            else:
                raw.put(msgpack.packb({"v": 1, "seq": seq, "t": t, "stamp_ns": time.time_ns(), "rho": list(rho)}))

    encoder.run = run


def _pin() -> None:
    """Each chain process (all its threads) on one CPU: segment k's encoder and controller on CPU
    k % 2, the sim on 0, the trajectory on 1 (fewer migrations, warm caches per hop)."""
    import sys as _sys
    argv = _sys.argv
    seg = int(argv[argv.index("--segment") + 1]) if "--segment" in argv else 0
    service = argv[2] if len(argv) > 2 else ""
    cpus = os.cpu_count() or 1
    cpu = {"sim": 0, "trajectory": 1 % cpus, "planner": 0}.get(service, seg % cpus)
    os.sched_setaffinity(0, {cpu})


def _gc_log() -> None:
    """Log every garbage collection that takes 0.5 ms or more (generation, duration, objects) to stderr."""
    import gc
    import sys as _sys
    import time
    started = [0.0]

    def watch(phase, info):
        if phase == "start":
            started[0] = time.perf_counter()
        else:
            ms = 1e3 * (time.perf_counter() - started[0])
            if ms >= 0.5:
                print(f"[gc] generation {info['generation']}: {ms:.2f} ms, collected {info['collected']}",
                      file=_sys.stderr, flush=True)

    gc.callbacks.append(watch)


def _profile() -> None:
    """cProfile each service's loop, from :meth:`Node.ready` to :meth:`Node.close`, into
    ``$BENCH_PROFILE_DIR/<service>.prof`` (call counts per tick are exact; times are the main
    thread's CPU time, so a loop preempted on a saturated machine is not charged for the wait, and
    they carry the profiler's overhead)."""
    import cProfile
    import time
    from common.runtime import node as bus
    ready, close = bus.Node.ready, bus.Node.close
    out = Path(os.environ.get("BENCH_PROFILE_DIR", tempfile.gettempdir()))

    def start(self) -> None:
        ready(self)
        if getattr(self, "_bench_profile", None) is None:
            self._bench_profile = cProfile.Profile(time.thread_time)
            self._bench_profile.enable()

    def stop(self) -> None:
        prof = getattr(self, "_bench_profile", None)
        if prof is not None:
            prof.disable()
            self._bench_profile = None
            prof.dump_stats(out / f"{self.name.replace('/', '-')}.prof")
        close(self)

    bus.Node.ready, bus.Node.close = start, stop


def _trajectory_below() -> None:
    """The trajectory generator one real-time priority below the rest of the chain: its setpoints
    are a tick ahead, so it could yield the cores to the tick's critical path (sim -> encoders ->
    controllers -> sim)."""
    from common.runtime import node as bus
    from common.runtime.scheduling import Scheduling
    original = bus.Node.__init__

    @functools.wraps(original)
    def init(self, service, *args, **kwargs):
        s = kwargs.get("scheduling")
        if service == "trajectory" and s is not None and s.realtime_only:
            kwargs["scheduling"] = Scheduling.chain(s.policy, max(1, s.priority - 1), s.cpus, s.mlockall)
        original(self, service, *args, **kwargs)

    bus.Node.__init__ = init


def _msgspec() -> None:
    """Decode the chain's per-tick types (Tick, Clarke, Setpoint, Joints) with typed msgspec Structs
    (one C call checks the header, the types and the bounds; anything else, or any failure, takes
    the checked path) and encode every map with msgspec's msgpack encoder."""
    from typing import Annotated, Literal

    try:
        import msgspec
    except ImportError:
        raise SystemExit("the msgspec patch needs `pip install msgspec` (not a clarkeflow dependency)") from None

    from common.wire import messages as msg

    Mag = Annotated[float, msgspec.Meta(ge=-msg.MAX_MAGNITUDE, le=msg.MAX_MAGNITUDE)]
    header = {"v": Literal[1], "seq": Annotated[int, msgspec.Meta(ge=0, le=msg.MAX_SEQ)],
              "t": Annotated[float, msgspec.Meta(ge=-msg.MAX_TIME_S, le=msg.MAX_TIME_S)]}

    def struct(name: str, fields: dict, defaults: dict) -> type:
        """A Struct of the header, ``fields`` and ``stamp_ns``; ``defaults`` make fields optional."""
        ann = {**header, **fields, "stamp_ns": int}
        return msgspec.defstruct(name, [(k, t) for k, t in ann.items() if k not in defaults]
                                 + [(k, ann[k], v) for k, v in defaults.items()])

    vec2 = tuple[Mag, Mag]
    structs = {
        msg.Tick: struct("Tick", {"dt": Annotated[float, msgspec.Meta(gt=0.0, le=msg.MAX_MAGNITUDE)], "lockstep": bool},
                         {"lockstep": False, "stamp_ns": 0}),
        msg.Clarke: struct("Clarke", {"rho": vec2, "stop": bool}, {"stop": False, "stamp_ns": 0}),
        msg.Setpoint: struct("Setpoint", {"rho": vec2, "rho_dot": vec2, "rho_ddot": vec2, "source": msg.SetpointSource},
                             {"stamp_ns": 0}),
        msg.Joints: struct("Joints", {"q": Annotated[tuple[Mag, ...], msgspec.Meta(min_length=3, max_length=msg.MAX_JOINTS)],
                                      "layout": object, "q_dot": object}, {"layout": None, "q_dot": None, "stamp_ns": 0}),
    }
    decoders = {cls: msgspec.msgpack.Decoder(st) for cls, st in structs.items()}
    checked = msg.decode
    names = {cls: [n for n in st.__struct_fields__ if n != "v"] for cls, st in structs.items()}

    def decode(cls, payload):
        decoder = decoders.get(cls)
        if decoder is None or len(payload) > msg.MAX_PAYLOAD_BYTES:
            return checked(cls, payload)
        try:
            s = decoder.decode(payload)
        except (msgspec.ValidationError, msgspec.DecodeError):
            return checked(cls, payload)
        if cls is msg.Joints and (s.layout is not None or s.q_dot is not None):
            return checked(cls, payload)
        return cls(**{n: getattr(s, n) for n in names[cls]})

    packb = msgspec.msgpack.Encoder().encode

    def encode(message, extra=None):
        wire = message.to_wire()
        if extra:
            wire.update((name, value) for name, value in extra.items() if name not in wire)
        return packb(wire)

    msg.decode, msg.encode = decode, encode


def _zenoh_runtime(spec: str):
    """Set ``ZENOH_RUNTIME`` (read by Zenoh when its runtimes start, at the first session) unless set."""
    return lambda: os.environ.setdefault("ZENOH_RUNTIME", spec)


PATCHES = {
    "rx1": _zenoh_runtime("(rx: (worker_threads: 1))"),
    "rt1": _zenoh_runtime("(app: (worker_threads: 1), acc: (worker_threads: 1), tx: (worker_threads: 1), "
                          "rx: (worker_threads: 1), net: (worker_threads: 1))"),
    "gc-log": _gc_log,
    "pin": _pin,
    "bare-encoder": _bare_encoder,
    "fifo": _fifo,
    "no-schema": _no_schema,
    "no-command": _no_command,
    "no-health": lambda: _patch_node(watch_peers=False),
    "status-1hz": lambda: _patch_node(status_hz=1.0),
    "no-owners": _no_owners,
    "msgspec": _msgspec,
    "traj-below": _trajectory_below,
    "profile": _profile,
}


MINIMAL = ("minimal", "minimal-same")
"""Variants that run :mod:`services.tools.bench.minimal_chain` instead of the chain (baselines)."""


def apply_from_env() -> list[str]:
    names = [p for p in os.environ.get(ENV, "").split(",") if p and p != "base"]
    for name in names:
        PATCHES[name]()
    return names


def ab(segments: int, n: int, ticks: int, variants: list[str], out: Path, realtime: bool = False,
       instructions: bool = False) -> list[dict]:
    """Run the chain (lockstep, or realtime at the config's 100 Hz) once per variant (``a+b``
    combines patches; ``minimal`` and ``minimal-same``: :mod:`services.tools.bench.minimal_chain`
    and its variant with the chain's messages, lockstep); figures per variant, with the core's speed
    over the run (``speed_ns_per_op``). ``instructions``: also each role's user-space instructions
    per tick (``minstr_per_tick``, millions; lockstep only: the counting slows the run, so its
    ticks/s and CPU figures are not comparable)."""
    from services.tools.bench import minimal_chain
    from services.tools.bench.chain import run_chain
    from services.tools.bench.instructions import CountFromTickZero, per_tick_by_role
    from services.tools.bench.system import config_copy, loadavg, summary
    from services.tools.host_cpu import SpeedProbe
    from common.wire.messages import ClockMode
    cfg = config_copy(out, f"ab-{segments}x{n}", robot={"segments": segments, "n": n})
    rows = []
    for i, variant in enumerate(variants):
        speed = SpeedProbe()
        if variant in MINIMAL:
            r = minimal_chain.run(segments, ticks, same_messages=variant == "minimal-same", instructions=instructions)
            row = {"variant": variant, "segments": segments, "n": n, "mode": ClockMode.LOCKSTEP,
                   "cpu_ms_per_tick": r["cpu_ms_per_tick"], "loadavg": loadavg(), "ticks_per_s": r["ticks_per_s"],
                   "speed_ns_per_op": speed.stop()}
            if instructions:
                row["minstr_per_tick"] = r["minstr_per_tick"]
            rows.append(row)
            print(json.dumps(row), flush=True)
            continue
        patches = ",".join(variant.split("+"))
        count = CountFromTickZero() if instructions else None
        r = run_chain(cfg, out / f"{i}-{variant}", lockstep=not realtime, max_ticks=ticks,
                      run_timeout_s=ticks * (3.0 if instructions else 0.3) + 120, idle_s=2.0, env={ENV: patches},
                      service_module="services.tools.bench.experiment", on_start=count)
        skip = r.warmup()
        row = {"variant": variant, "segments": segments, "n": n, "mode": ClockMode.REALTIME if realtime else ClockMode.LOCKSTEP,
               "cpu_ms_per_tick": r.cpu_ms_per_tick()["total"],
               "idle_cpu_percent_total": r.idle_cpu_percent.get("total"), "loadavg": loadavg(),
               "speed_ns_per_op": speed.stop()}
        if count is not None:
            row["minstr_per_tick"] = per_tick_by_role(count.stop(), r.ticks)
        if realtime:
            lat = summary([x / 1e3 for x in r.tick_latency_us(1)[0]], 3)
            row.update(missed=r.missed, latency_ms_p50=lat["p50"], latency_ms_p99=lat["p99"], latency_ms_max=lat["max"])
        else:
            row.update(ticks_per_s=round(r.ticks_per_s(skip), 1), tick_ms_p50=r.tick_period_ms(skip)["p50"],
                       tick_ms_p99=r.tick_period_ms(skip)["p99"])
        rows.append(row)
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "run":
        apply_from_env()
        from services import cli
        return cli.main(argv[1:])
    p = argparse.ArgumentParser(prog="python -m services.tools.bench.experiment", description=__doc__.splitlines()[0])
    p.add_argument("command", choices=("ab",))
    p.add_argument("--segments", type=int, default=4)
    p.add_argument("--n", type=int, default=5)
    p.add_argument("--ticks", type=int, default=3000)
    p.add_argument("--realtime", action="store_true", help="realtime at the config's dt instead of lockstep")
    p.add_argument("--variants", default="base,no-health,status-1hz,no-health+status-1hz")
    p.add_argument("--instructions", action="store_true",
                   help="count user-space instructions per tick and role (perf stat; lockstep)")
    p.add_argument("--out", help="directory for configs and logs (default: a temp dir)")
    args = p.parse_args(argv)
    variants = args.variants.split(",")
    unknown = {x for v in variants for x in v.split("+")} - set(PATCHES) - {"base", *MINIMAL}
    if unknown:
        p.error(f"unknown patch(es) {sorted(unknown)}; known: {sorted(PATCHES)}")
    out = Path(args.out or tempfile.mkdtemp(prefix="bench-ab-"))
    out.mkdir(parents=True, exist_ok=True)
    if args.instructions:
        from services.tools.bench.instructions import available
        if why := available():
            p.error(f"--instructions: {why}")
    ab(args.segments, args.n, args.ticks, variants, out, realtime=args.realtime, instructions=args.instructions)
    return 0


if __name__ == "__main__":
    sys.exit(main())
