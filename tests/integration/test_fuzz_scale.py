"""10^5 malformed, absurd and stale messages during a lockstep demo change nothing (issue 15's scenario).

``clarkeflow demo --lockstep --seed 6 --moves 8`` runs twice: clean, and with a plain Zenoh client
(the test's own session, no source info, like any other framework's client) sending
:data:`MESSAGES` payloads to every key a service reads while the run goes on:

- random bytes, msgpack of the wrong shape (lists, nested lists, strings), wrong schema versions;
- valid-looking messages with one field poisoned: NaN, inf, 1e300, wrong lengths, 10^4-element
  arrays, bools and strings for numbers;
- bad ``seq`` values: 2^64 - 1, 2^53, -1, and, on the one-publisher (tick) keys, a seq 10^6
  ticks ahead that is in range and otherwise valid: before the per-publisher rule
  (:mod:`common.runtime.owners`) one such message made every real message after it stale;
- replays of real messages captured earlier in the same run (old seq), on every key.

On the shared keys (goals, plan, source selection: several publishers by design) a generated payload
that happens to be valid is not sent: a valid goal, plan or source selection with a new seq is a
command, which any client may send by contract; only access control stops one that may not
(README, "Secure mode"). Replays of real ones (old seq) are sent on every key.

The fuzzed run must equal the clean one: identical per-segment figures (T, limits, tracking
errors: computed up to the last move's end, deterministic in lockstep), every check passing; every service process alive to the end and exiting 0; the foreign traffic
counted (``foreign_messages``) and not judged as the services' own; memory bounded.
"""

from __future__ import annotations

import json
import math
import os
import random
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zenoh

from common.runtime.session import zenoh_config
from common.wire import messages as msg
from common.wire.config import BusSettings
from common.wire.keys import Keys, is_shared
from tests.integration.harness import DEMO_CONFIG, ROOT

pytestmark = pytest.mark.slow

MESSAGES = 100_000
SEED, MOVES = 6, 8
"""Eight moves (about 65 s of sim time): the fuzzed run must outlast the 10^5 payloads, which take
19-27 s here at the sender's pace. With three moves a faster chain ended the run after 97,900 of
them; sending faster instead (all in 8-10 s) stalled the flooded chain for over 0.5 s, so that the
fuzzer's far-ahead ticks took the clock key over (`docs/realtime-chain.md`, thirteenth session)."""
K = 4
KEYS = Keys("demo")
TARGETS: dict[str, type[msg.Message]] = {KEYS.clock: msg.Tick, KEYS.plan: msg.Plan}
for _k in range(K):
    TARGETS.update({KEYS.goal(_k): msg.Clarke, KEYS.setpoint(_k): msg.Setpoint, KEYS.external_setpoint(_k): msg.Setpoint,
                    KEYS.source(_k): msg.Source, KEYS.measured(_k): msg.Clarke, KEYS.joints_command(_k): msg.Joints,
                    KEYS.joints_measured(_k): msg.Joints})
RSS_GROWTH_MIB = 64.0
"""Largest excess of a service process's peak RSS in the fuzzed run over the clean run, MiB (the
inputs' ring channels are bounded). Measured: 20-22.5 alone; in a CI run at load 5 the planner and
one other process peaked 40 MiB over their clean run while the other nine stayed at 20. The bound catches
unbounded growth (100,000 payloads kept would be hundreds of MiB), not a few MiB more at the peak."""


def demo(out: Path, started: threading.Event | None = None, endpoint: list | None = None) -> tuple[int, str]:
    """Run the lockstep demo into ``out``; sets ``started`` with the endpoint once services are up."""
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "demo", "--lockstep", "--seed", str(SEED),
                          "--moves", str(MOVES), "--no-rrd", "--out", str(out), "--timeout", "300"],
                         cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                         text=True)
    lines = []
    for line in p.stdout:
        lines.append(line)
        m = re.search(r"services up on (tcp/[0-9.]+:\d+)", line)
        if m and started is not None:
            endpoint.append(m.group(1))
            started.set()
    return p.wait(), "".join(lines)


def wire(typ: type[msg.Message], seq: int) -> dict:
    """A valid wire map of ``typ`` for tick/goal ``seq``."""
    n = 5
    sample = {
        msg.Tick: msg.Tick(seq=seq, t=seq * 0.01, dt=0.01, lockstep=True),
        msg.Plan: msg.Plan(seq=seq, t=0.0, t0=0.0, T=1.0, mode=msg.PlanMode.PAPER, goal_seq=seq,
                           segments=tuple(msg.PlanSegment(start=(0.0, 0.0), goal=(0.001, 0.0), T_own=1.0)
                                          for _ in range(K))),
        msg.Clarke: msg.Clarke(seq=seq, t=seq * 0.01, rho=(0.001, 0.0)),
        msg.Setpoint: msg.Setpoint(seq=seq, t=seq * 0.01, rho=(0.001, 0.0), rho_dot=(0.0, 0.0), rho_ddot=(0.0, 0.0)),
        msg.Source: msg.Source(seq=seq, t=0.0, source=msg.SetpointSource.TRAJECTORY),
        msg.Joints: msg.Joints(seq=seq, t=seq * 0.01, q=(0.0,) * n),
    }[typ]
    return sample.to_wire()


POISON = [math.nan, math.inf, -math.inf, 1e300, -1e300, True, "1", None, [], [1.0] * 10_000, [[1.0, 2.0]], {"a": 1}]
BAD_SEQ = [2 ** 64 - 1, 2 ** 53, -1, 1.5, "7", None]


def decodes(typ: type[msg.Message], payload: bytes) -> bool:
    try:
        msg.decode(typ, payload)
        return True
    except msg.MessageError:
        return False


class Fuzzer:
    """Generates the payloads (seeded) and captures real ones to replay."""

    def __init__(self, session: zenoh.Session, rng: random.Random) -> None:
        self.rng = rng
        self.captured: dict[str, list[bytes]] = {key: [] for key in TARGETS}
        self._subs = [session.declare_subscriber(key, self._capture) for key in TARGETS]
        self.pubs = {key: session.declare_publisher(key) for key in TARGETS}
        self.sent = 0
        self.kinds: dict[str, int] = {}

    def _capture(self, sample: zenoh.Sample) -> None:
        store = self.captured.get(str(sample.key_expr))
        if store is not None and len(store) < 200:
            store.append(sample.payload.to_bytes())

    def payload(self, key: str, typ: type[msg.Message]) -> tuple[str, bytes]:
        r = self.rng
        base = wire(typ, r.randrange(1, 50))
        field = r.choice([f for f in base if f != "v"])
        choice = r.randrange(9)
        if choice == 0:
            return "bytes", os.urandom(r.randrange(0, 80))
        if choice == 1:
            return "shape", msgpack.packb(r.choice([[1, 2, 3], "text", [[1.0], [2.0]], 7, None, {"v": 1}]))
        if choice == 2:
            return "version", msgpack.packb({**base, "v": r.choice([0, 2, 1.0, "1", None])})
        if choice in (3, 4):
            return "poisoned", msgpack.packb({**base, field: r.choice(POISON)})
        if choice == 5:
            return "missing", msgpack.packb({f: v for f, v in base.items() if f != field})
        if choice == 6:
            return "bad seq", msgpack.packb({**base, "seq": r.choice(BAD_SEQ)})
        if choice == 7 and not is_shared(key):  # in range and valid otherwise: only the owner rule stops it
            return "seq far ahead", msgpack.packb(wire(typ, 10 ** 6 + r.randrange(1000)))
        captured = self.captured[key]
        if captured:
            return "replay", r.choice(captured)
        return "bytes", os.urandom(16)

    def send(self, count: int, running: threading.Event) -> None:
        keys = sorted(TARGETS)
        while self.sent < count and running.is_set():
            for _ in range(100):
                key = self.rng.choice(keys)
                kind, payload = self.payload(key, TARGETS[key])
                if kind != "replay" and is_shared(key) and decodes(TARGETS[key], payload):
                    kind, payload = "bytes", os.urandom(16)  # a valid goal, plan or source is a command
                self.pubs[key].put(payload)
                self.kinds[kind] = self.kinds.get(kind, 0) + 1
            self.sent += 100
            time.sleep(0.002)  # about 25,000/s at most: a fuzz test, not a bandwidth test

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


def service_pids() -> dict[int, str]:
    """pid -> ``service[/k]`` of every running ``services.cli`` process but the router and the demo."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                argv = (d / "cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            args = [a.decode(errors="replace") for a in argv if a]
            if "services.cli" in args and args[args.index("services.cli") + 1] not in ("router", "demo"):
                name = args[args.index("services.cli") + 1]
                seg = args[args.index("--segment") + 1] if "--segment" in args else None
                out[int(d.name)] = name if seg is None else f"{name}/{seg}"
    return out


class PeakRss:
    """Samples the RSS of every service process every 0.25 s; the peak per ``service[/k]`` (MiB)."""

    def __init__(self) -> None:
        self.peak: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.25):
            for pid, name in service_pids().items():
                self.peak[name] = max(self.peak.get(name, 0.0), rss_mib(pid))

    def stop(self) -> dict[str, float]:
        self._stop.set()
        self._thread.join(2)
        return self.peak


def rss_mib(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def test_100k_fuzz_messages_during_a_lockstep_demo_change_nothing(tmp_path, figure):
    sampler = PeakRss()
    code, clean_log = demo(tmp_path / "clean")
    clean_peak = sampler.stop()
    assert code == 0, clean_log[-3000:]
    clean = json.loads((tmp_path / "clean" / "summary.json").read_text())

    started, endpoint, result = threading.Event(), [], {}
    runner = threading.Thread(target=lambda: result.update(zip(("code", "log"), demo(tmp_path / "fuzzed", started, endpoint))))
    runner.start()
    assert started.wait(120), "the demo did not come up"
    session = zenoh.open(zenoh_config(BusSettings(mode="client", connect=tuple(endpoint))))
    fuzzer = Fuzzer(session, random.Random(2024))
    running = threading.Event()
    running.set()
    sampler = PeakRss()
    try:
        time.sleep(1.0)  # capture real traffic to replay (the chain is starting and ticking)
        sender = threading.Thread(target=fuzzer.send, args=(MESSAGES, running))
        t0 = time.monotonic()
        sender.start()
        while sender.is_alive():
            sender.join(0.5)
            if not runner.is_alive():
                running.clear()  # the run ended: stop sending
        fuzz_s = time.monotonic() - t0
    finally:
        running.clear()
        fuzzer.close()
        session.close()
        runner.join(300)
        fuzzed_peak = sampler.stop()
    assert result.get("code") == 0, result.get("log", "")[-3000:]
    fuzzed = json.loads((tmp_path / "fuzzed" / "summary.json").read_text())
    growth = {name: round(peak - clean_peak[name], 1) for name, peak in fuzzed_peak.items() if name in clean_peak}
    figure("fuzz at scale", sent=fuzzer.sent, seconds=round(fuzz_s, 1), kinds=fuzzer.kinds,
           ticks=(clean["ticks"], fuzzed["ticks"]), run_wall_s=(clean["wall_time_s"], fuzzed["wall_time_s"]),
           foreign=fuzzed["foreign_messages"],
           max_rss_over_clean_mib=max(growth.values(), default=0.0))
    assert fuzzer.sent >= MESSAGES, f"the run ended after {fuzzer.sent} payloads"
    assert fuzzed["ok"], {k: v for k, v in fuzzed["checks"].items() if not v}
    # the figures of the run as the planner defines it (up to the last move's end + settle_s) are
    # deterministic; the few ticks the sim runs on while everything stops are not (test_system)
    assert fuzzed["per_segment"] == clean["per_segment"]
    assert fuzzed["checks"] == clean["checks"]
    assert all(p["exit"] == 0 for p in fuzzed["processes"]), fuzzed["processes"]
    assert sum(fuzzed["foreign_messages"]["second_publisher"].values()) > 0
    assert len(growth) >= 11 and max(growth.values()) < RSS_GROWTH_MIB, growth
