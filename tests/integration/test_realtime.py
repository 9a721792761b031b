"""Realtime mode: 30 s at 100 Hz with 4 segments on this machine; missed deadlines and loop latency.

Loop latency is measured inside the sim (``services.sim``, Status ``detail["latency_ms"]``): from
just before it publishes the tick's ``joints/measured`` to the arrival (Zenoh callback) of the
last of the K ``joints/command`` of that tick. Ticks whose commands missed the deadline are not in
that distribution; they are counted in ``missed``. A second figure from the recorder's view uses
the messages' own ``stamp_ns``: sim publication of ``joints/measured`` -> controller publication
of ``joints/command`` (the slowest segment per tick), which leaves out the last hop.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from common.runtime.node import status_rate_hz
from common.wire.config import HEARTBEAT_TIMEOUT_S
from common.wire.messages import ClockMode
from tests.integration.harness import wait_until
from tests.integration.system import CONFIG, K, stop_and_check_all

pytestmark = [pytest.mark.integration, pytest.mark.slow]
TICKS = 3000  # 30 s at dt = 10 ms
MISSED_FRACTION = 0.05
"""Bound on missed segment-ticks. Looser than the demo's check of none (services.tools.summary): this machine's
two cores are shared, and the test reports the figures rather than racing other jobs for them."""


def sim_ticks(rec) -> int:
    st = rec.latest_status("sim")
    return st.detail.get("ticks", 0) if st is not None else 0


def test_realtime_30s_at_100hz_with_4_segments(services, recorder, endpoint, capsys, host):
    services.start_system(lockstep=False, planner_args=("--moves", "0"), sim_args=("--max-ticks", str(TICKS)))
    wait_until(lambda: sim_ticks(recorder) >= 1, 120, what="the sim ticking")
    t0 = time.monotonic()
    wait_until(lambda: sim_ticks(recorder) >= TICKS, 120, poll=0.2, what=f"{TICKS} realtime ticks")
    wall = time.monotonic() - t0
    wait_until(lambda: "latency_ms" in recorder.latest_status("sim").detail
               and recorder.latest_status("sim").detail["latency_ms"]["n"] > 0, 10, what="latency figures")
    time.sleep(0.3 + 1.0 / status_rate_hz(HEARTBEAT_TIMEOUT_S))  # one more heartbeat: the final detail
    sim = recorder.latest_status("sim")
    stop_and_check_all(services, endpoint)
    recorder.wait_quiet(0.3, timeout=5.0)
    assert not recorder.invalid

    lat = sim.detail["latency_ms"]
    measured = [{m.seq: m.stamp_ns for m in recorder.get("joints/measured", k)} for k in range(K)]
    commands = [{m.seq: m.stamp_ns for m in recorder.get("joints/command", k)} for k in range(K)]
    seqs = set.intersection(*[set(m) & set(c) for m, c in zip(measured, commands)])
    chain_ms = np.array([max(commands[k][s] - measured[k][s] for k in range(K)) for s in sorted(seqs)]) / 1e6
    report = {
        "ticks": sim.detail["ticks"], "wall_s": round(wall, 2), "missed_deadlines": sim.missed,
        "missed_fraction": round(sim.missed / (K * TICKS), 5),
        "latency_ms (sim: measured out -> all commands in)": lat,
        "chain_ms (stamps: measured published -> slowest command published)": {
            "p50": round(float(np.percentile(chain_ms, 50)), 3), "p99": round(float(np.percentile(chain_ms, 99)), 3),
            "n": int(chain_ms.size)},
        "plans": len(recorder.get("plan")),
        "load_average_1min (before, after)": (host.load_before, round(os.getloadavg()[0], 2)),
        "host steal %": host.meter.figures()["steal_percent"],
        "steal by tick (sim)": {k: v for k, v in sim.detail.get("steal", {}).items() if k != "missed_steal_ms"},
    }
    with capsys.disabled():
        print("\nrealtime 100 Hz x 4 segments:", json.dumps(report, indent=1))
    assert sim.detail["ticks"] >= TICKS and sim.detail["mode"] == ClockMode.REALTIME
    assert wall >= 0.95 * TICKS * 0.01, "the sim ticked faster than wall time"
    assert lat["n"] + sim.missed >= TICKS, "every tick is either measured or counted missed"
    if Path("/proc/stat").exists():  # the steal around each tick: every tick on deadlines judged but a few at the ends
        steal = sim.detail["steal"]
        on_deadlines = sim.detail["ticks"] - CONFIG.sim.warmup_ticks
        assert on_deadlines - 4 <= steal["ticks"] <= on_deadlines and steal["ticks_with_steal"] <= steal["ticks"]
        assert steal["missed_ticks"] <= sim.missed <= K * (steal["missed_ticks"] + 4)
        assert steal["missed_ticks_with_steal"] <= steal["missed_ticks"]
    assert lat["p50"] < 10.0, "the median loop latency must fit in one tick"
    with host.on_time("the deadlines"):
        assert sim.missed <= MISSED_FRACTION * K * TICKS, f"too many missed deadlines: {report}"
    assert len(recorder.get("plan")) >= 2, "moves kept coming during the run"
