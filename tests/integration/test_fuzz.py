"""Garbage, floods and stale replays on every subscribed key of a running lockstep system.

- ``test_fuzz_every_key``: hypothesis generates thousands of invalid payloads (raw bytes, maps of the
  wrong schema version, valid messages with one required field poisoned) and sends them to every
  key a service subscribes to, while the chain runs. No process exits; every service's ``rejected``
  count grows by (at least) the payloads it was sent, and rejected = Errors published on
  ``@errors`` + ``errors_suppressed`` (the rate limiter drops reports, never counts; Errors lost on
  a congested link show as gaps in their ``seq`` and are printed); the clock keeps
  ticking while the payloads arrive (the rates before and during are printed, not asserted).
- ``test_flood_and_stale_replay``: 10,000 messages/s for 3 s on a controller's ``measured`` and the
  sim's ``joints/command`` (garbage plus *valid* stale messages: old seq, wild on-manifold values):
  the loop keeps ticking, the controller's RSS does not grow past a bound, the flooder's samples are
  rejected as a second live publisher's (Status ``foreign``), and no stale command is ever applied
  (the actuator state never steps more than in a fault-free run).
"""

from __future__ import annotations

import collections
import math
import os
import threading
import time

import msgpack
import numpy as np
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.wire import messages as msg
from common.runtime.session import zenoh_config
from common.wire.config import BusSettings
from common.wire.keys import Keys
from tests.integration.faults import CONFIG, K, STATE_STEP_SUP_M, FaultRun
from tests.integration.harness import wait_until

KEYS = Keys("demo")
# key -> (message type, services subscribed to it)
CTRL = [f"controller/{k}" for k in range(K)]
# (encoders and controllers read only the first Tick, for the clock's mode, then drop the clock;
# the planner takes sim time from the sim's Status)
TARGETS: dict[str, tuple[type[msg.Message], list[str]]] = {KEYS.clock: (msg.Tick, ["trajectory"]),
                                                            KEYS.plan: (msg.Plan, ["trajectory", "planner"])}
for _k in range(K):
    TARGETS[KEYS.goal(_k)] = (msg.Clarke, ["trajectory", "planner"])
    TARGETS[KEYS.setpoint(_k)] = (msg.Setpoint, [f"controller/{_k}"])
    TARGETS[KEYS.external_setpoint(_k)] = (msg.Setpoint, [f"controller/{_k}"])
    TARGETS[KEYS.source(_k)] = (msg.Source, [f"controller/{_k}"])
    TARGETS[KEYS.measured(_k)] = (msg.Clarke, [f"controller/{_k}"])
    TARGETS[KEYS.joints_command(_k)] = (msg.Joints, ["sim"])
    TARGETS[KEYS.joints_measured(_k)] = (msg.Joints, [f"encoder/{_k}"])

SAMPLES = {
    msg.Tick: msg.Tick(seq=1, t=0.01, dt=0.01, lockstep=True),
    msg.Plan: msg.Plan(seq=1, t=0.0, t0=0.0, T=1.0, mode=msg.PlanMode.PAPER, goal_seq=1,
                       segments=tuple(msg.PlanSegment(start=(0.0, 0.0), goal=(0.001, 0.0), T_own=1.0)
                                      for _ in range(K))),
    msg.Clarke: msg.Clarke(seq=1, t=0.0, rho=(0.001, 0.0)),
    msg.Setpoint: msg.Setpoint(seq=1, t=0.0, rho=(0.0, 0.0), rho_dot=(0.0, 0.0), rho_ddot=(0.0, 0.0)),
    msg.Source: msg.Source(seq=1, t=0.0, source=msg.SetpointSource.TRAJECTORY),
    msg.Joints: msg.Joints(seq=1, t=0.0, q=(0.0,) * CONFIG.segments[0].n),
}
POISON = [None, math.nan, math.inf, [math.nan], {"x": 1}]


def invalid_payload(typ: type[msg.Message]):
    """Payloads no decoder of ``typ`` may accept."""
    wire = SAMPLES[typ].to_wire()
    required = list(typ.required())
    raw = st.binary(max_size=64).filter(lambda b: not _accidentally_valid(typ, b))
    wrong_version = st.dictionaries(st.text(max_size=5), st.integers(-2**63, 2**63 - 1) | st.floats() | st.text(max_size=5),
                                    max_size=4).map(lambda d: msgpack.packb({**wire, **d, "v": 2}))
    poisoned = st.tuples(st.sampled_from(required), st.sampled_from(POISON)).map(
        lambda fp: msgpack.packb({**wire, fp[0]: fp[1]}))
    missing = st.sampled_from(required).map(lambda f: msgpack.packb({k: v for k, v in wire.items() if k != f}))
    return st.one_of(raw, wrong_version, poisoned, missing)


def _accidentally_valid(typ, payload: bytes) -> bool:
    try:
        msg.decode(typ, payload)
        return True
    except msg.MessageError:
        return False


class ErrorCount:
    """Errors received on ``@errors/<service>`` per service instance, and their ``seq`` (the
    service's count of Errors published: a gap is a report lost on the way)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.counts: collections.Counter[str] = collections.Counter()
        self.seqs: dict[str, set[int]] = collections.defaultdict(set)
        prefix = f"{KEYS.root}/@errors/"

        def on_sample(sample):
            name = str(sample.key_expr)[len(prefix):]
            self.counts[name] += 1
            self.seqs[name].add(msg.decode(msg.Error, sample.payload.to_bytes()).seq)

        self.sub = session.declare_subscriber(KEYS.errors(), on_sample)


def counters(run: FaultRun, names) -> dict[str, dict]:
    out = {}
    for n in names:
        d = (run.status.latest(n) or {}).get("detail") or {}
        out[n] = {"rejected": d.get("rejected", 0), "dropped": d.get("inbox_dropped", 0),
                  "suppressed": d.get("errors_suppressed", 0), "published": d.get("errors_published", 0)}
    return out


FLOOD_MESSAGES = 30_000
"""Messages of the flood: 3 s at the 10,000/s it is paced to (longer when the machine is loaded)."""


def ticks_per_s(run: FaultRun, window_s: float = 1.0) -> float:
    """Lockstep ticks per wall second over ``window_s``: a figure to print, never asserted (the
    rate under load is a benchmark, ``clarkeflow bench --only lockstep``)."""
    n0, t0 = len(run.rec.get("clock")), time.monotonic()
    wait_until(lambda: time.monotonic() - t0 >= window_s, window_s + 1, poll=0.02, what="window")
    return (len(run.rec.get("clock")) - n0) / (time.monotonic() - t0)


def ticking_during(run: FaultRun, started_at_tick: int) -> int:
    """Ticks the sim completed since ``started_at_tick`` (the loop was not blocked by the inputs)."""
    clock = run.rec.get("clock")
    return (clock[-1].seq if clock else -1) - started_at_tick


def test_fuzz_every_key(endpoint, tmp_path, host):
    names = sorted({n for _, subs in TARGETS.values() for n in subs})
    with FaultRun(endpoint, tmp_path, moves=0) as run:
        errors = ErrorCount(run.rec.session)
        pub_session = zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))
        try:
            run.wait_mid_move(0.1)
            rate_before = ticks_per_s(run)
            tick_before = run.rec.get("clock")[-1].seq
            base = counters(run, names)
            expected: collections.Counter[str] = collections.Counter()
            sent = [0]
            pubs = {key: pub_session.declare_publisher(key) for key in TARGETS}
            t_start = time.monotonic()

            @settings(max_examples=3000, deadline=None, database=None,
                      suppress_health_check=list(HealthCheck))
            @given(data=st.data())
            def send(data):
                key = data.draw(st.sampled_from(sorted(TARGETS)))
                typ, subs = TARGETS[key]
                pubs[key].put(data.draw(invalid_payload(typ)))
                expected.update(subs)
                sent[0] += 1
                if sent[0] % 50 == 0:
                    time.sleep(0.005)  # about 5,000/s: a load test, not a flood (that is the next test)

            rate_samples = []
            sampler = threading.Thread(target=lambda: rate_samples.append(ticks_per_s(run, 2.0)), daemon=True)
            sampler.start()
            send()
            fuzz_s = time.monotonic() - t_start
            sampler.join(5)

            def settled():
                now = counters(run, names)
                return all(now[n]["rejected"] - base[n]["rejected"] + now[n]["dropped"] - base[n]["dropped"]
                           >= expected[n] for n in names) and now
            with host.on_time("every reject counted within 20 s of the last payload"):
                after = wait_until(settled, 20, what=f"every reject counted: expected {dict(expected)}, "
                                   f"seen {counters(run, names)}")
            for n in names:
                got = after[n]["rejected"] - base[n]["rejected"] + after[n]["dropped"] - base[n]["dropped"]
                assert got <= expected[n] + 8, (n, got, expected[n])  # + the sim's own hold reports
            # every reject is either an Error published on @errors or counted as suppressed by the
            # rate limiter; the Errors are sent best-effort (like every sample: congestion control
            # DROP), so a few may be lost on a congested link: received ones are distinct reports
            # of the published ones, and the loss is a figure
            def accounted():
                now = counters(run, names)
                return all(now[n]["published"] + now[n]["suppressed"] == now[n]["rejected"] for n in names) and now
            final = wait_until(accounted, 10, what=f"errors published + suppressed == rejected: {counters(run, names)}")
            lost = {}
            for n in names:
                seqs = errors.seqs[n]
                assert errors.counts[n] == len(seqs), (n, "an Error received twice")
                assert seqs and max(seqs) <= final[n]["published"], (n, sorted(seqs)[-3:], final[n])
                lost[n] = final[n]["published"] - len(seqs)
            rate_during = rate_samples[0] if rate_samples else 0.0
            assert ticking_during(run, tick_before) > 0, "the clock stopped while the payloads arrived"
            run.check_no_crash()
            total = sum(expected.values())
            print(f"FIGURE fuzz: {sent[0]} payloads to {len(TARGETS)} keys in {fuzz_s:.1f} s, {total} rejects "
                  f"expected and counted, {sum(errors.counts.values())} Errors received "
                  f"({sum(lost.values())} lost on the way), lockstep "
                  f"{rate_before:.0f} ticks/s before, {rate_during:.0f} during, crashes 0")
        finally:
            pub_session.close()


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def test_flood_and_stale_replay(endpoint, tmp_path):
    layout = CONFIG.segments[0].layout()
    wild = tuple(layout.decode(np.array([0.01, -0.01])).tolist())  # on the manifold, far from the pose
    stale_cmd = [msg.encode(msg.Joints(seq=s, t=s * 0.01, q=wild)) for s in range(5)]
    stale_meas = [msg.encode(msg.Clarke(seq=s, t=s * 0.01, rho=(0.01, -0.01))) for s in range(5)]
    garbage = [b"", b"\xc1", msgpack.packb({"v": 1}), msgpack.packb([1, 2, 3]), os.urandom(200)]
    with FaultRun(endpoint, tmp_path, moves=0) as run:
        pub_session = zenoh.open(zenoh_config(BusSettings(mode="client", connect=(endpoint,))))
        try:
            run.wait_mid_move(0.1)
            rate_before = ticks_per_s(run)
            tick_before = run.rec.get("clock")[-1].seq
            pid = run.proc("controller/0").popen.pid
            rss_before = rss_kib(pid)
            targets = [(pub_session.declare_publisher(KEYS.measured(0)), stale_meas),
                       (pub_session.declare_publisher(KEYS.joints_command(0)), stale_cmd)]
            rate_samples = []
            sampler = threading.Thread(target=lambda: rate_samples.append(ticks_per_s(run, 2.0)), daemon=True)
            sampler.start()
            sent, t0, rss_peak = 0, time.monotonic(), rss_before
            while sent < FLOOD_MESSAGES:  # a count, not a duration: the same flood on a loaded machine
                slot = time.monotonic()
                for i in range(100):  # 100 per 10 ms slot = 10,000/s
                    pub, valid = targets[i % 2]
                    pub.put(valid[i % 5] if i % 4 < 2 else garbage[i % 5])
                sent += 100
                rss_peak = max(rss_peak, rss_kib(pid))
                time.sleep(max(0.0, 0.01 - (time.monotonic() - slot)))
            flood_s = time.monotonic() - t0
            sampler.join(5)
            rate_during = rate_samples[0] if rate_samples else 0.0
            assert ticking_during(run, tick_before) > 0, "the clock stopped during the flood"
            assert rss_peak - rss_before < 30 * 1024, (rss_before, rss_peak)  # KiB
            n = len(run.rec.get("clock"))
            wait_until(lambda: len(run.rec.get("clock")) > n + 50, 20, what="the clock ticking after the flood")
            d = run.sim_detail()
            # the flooder is a second live publisher of joints/command/0: its samples never reach the core
            assert d.get("foreign", {}).get(KEYS.joints_command(0), 0) > 0, d
            # a stale wild command applied even once would step the actuators by millimetres
            assert d["max_state_step_m"] <= STATE_STEP_SUP_M, (d, STATE_STEP_SUP_M)
            run.check_no_crash()
            ctl = (run.status.latest("controller/0") or {}).get("detail") or {}
            print(f"FIGURE flood: {sent} msgs in {flood_s:.1f} s ({sent / flood_s:.0f}/s), lockstep "
                  f"{rate_before:.0f} ticks/s before, {rate_during:.0f} during, controller/0 RSS "
                  f"{rss_before} -> peak {rss_peak} KiB, inbox_dropped {ctl.get('inbox_dropped', 0)}, "
                  f"sim foreign {d.get('foreign')}, max state step {d['max_state_step_m']:.2e} m")
        finally:
            pub_session.close()
