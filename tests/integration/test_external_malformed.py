"""Malformed external input is rejected with an Error and does not disturb the running segment.

Real processes on the realtime sim (``deploy/external.toml``: robot B, one segment). Phase 1 runs
the README's minimal client (``services.tools.inject.readme_client``, executed here verbatim) while the
test interleaves malformed messages on the same key; phase 2 streams a fixed pose from the test
with two off-manifold episodes, then falls silent so the controller must hold and say so.
"""

from __future__ import annotations

import math
import threading
import time

import msgpack
import numpy as np

from common.clarke import JointLayout
from common.wire.config import load_config
from common.wire.messages import SetpointSource, State
from common.switching import GUARD_REL_TOL
from services.tools import inject
from tests.integration.harness import wait_until
from tests.integration.test_external_follow import CONFIG_PATH, CommandTap, limit_report, put_source, start_segment

KEY = "clarke/demo/seg/0/joints/external"
PSI_A = [math.radians(a) for a in (90.0, -30.0, 210.0)]
D_A = 0.008
LAYOUT_A = JointLayout(PSI_A, D_A)


def joints(seq: int, t: float, q, **extra) -> bytes:
    return msgpack.packb({"v": 1, "seq": seq, "t": t, "q": list(q), **extra}, use_bin_type=True)


def robot_a(phi: float, theta: float) -> np.ndarray:
    return LAYOUT_A.decode(D_A * phi * np.array([math.cos(theta), math.sin(theta)]))


MAX_GAP_S = 1.0  # a stopped or crashed controller; load stalls on the shared 2-core machine reach ~0.4 s
BAD_T = 1e9  # sender time far ahead: a bad message must not be mistaken for an old sample
MALFORMED = [
    ("declared layout of another length", joints(10 ** 6, BAD_T, robot_a(0.3, 0.0),
                                                 layout={"psi": PSI_A + [0.5], "d": [D_A] * 4}), "layout.psi"),
    ("rank-deficient layout", joints(10 ** 6 + 1, BAD_T, [1e-3, -1e-3, 1e-3],
                                     layout={"psi": [0.0, math.pi, 0.0], "d": [D_A] * 3}), "rank-deficient"),
    ("NaN joint value", msgpack.packb({"v": 1, "seq": 10 ** 6 + 2, "t": BAD_T, "q": [float("nan"), 0.0, 0.0]}),
     "finite"),
    ("garbage bytes", b"\xc1\x00garbage\xff", "msgpack"),
    ("not a map", msgpack.packb([1, 2, 3]), "map"),
    ("wrong schema version", msgpack.packb({"v": 2, "seq": 1, "t": BAD_T, "q": [0.0, 0.0, 0.0]}), "version"),
    ("4 joints for the configured 3-joint layout", joints(10 ** 6 + 3, BAD_T, [0.0, 0.0, 0.0, 0.0]),
     "expected 3 joint values"),
    ("bending beyond phi_max", joints(10 ** 6 + 4, BAD_T, robot_a(2.5, 0.3), layout={"psi": PSI_A, "d": [D_A] * 3}),
     "phi_max"),
]


def external_errors(recorder) -> list:
    return [e for e in recorder.get("@errors", 0) if e.key == KEY]


def test_malformed_external_input_is_rejected_and_segment_keeps_running(services, recorder, session, endpoint):
    config = load_config(CONFIG_PATH)
    layout_b = config.segments[0].layout()
    scale = layout_b.d_ref / LAYOUT_A.d_ref
    tap = CommandTap(session, "clarke/demo/seg/0/command")
    ext_tap = CommandTap(session, "clarke/demo/seg/0/external/setpoint")
    try:
        start_segment(services)
        wait_until(lambda: len(tap.get()) > 50, 60, what="the segment's control loop running")
        wait_until(lambda: (recorder.latest_status("external", 0) or 0) and
                   recorder.latest_status("external", 0).state == State.RUNNING, 30, what="external/0 running")

        # ---- phase 1: the README client streams; malformed messages go in between
        client = threading.Thread(target=inject.readme_client, kwargs={"endpoint": endpoint, "seconds": 5.0})
        client.start()
        wait_until(lambda: any(c["source"] == SetpointSource.EXTERNAL for c in tap.get()), 20, what="switched to external")
        for _, payload, _ in MALFORMED:
            session.put(KEY, payload)
            time.sleep(0.25)
        client.join(30)
        assert not client.is_alive()
        wait_until(lambda: tap.get()[-1]["source"] == SetpointSource.TRAJECTORY, 10, what="the README client switched back")
        wait_until(lambda: len(external_errors(recorder)) >= len(MALFORMED), 10, what="one error per malformed input")
        phase1_errors = external_errors(recorder)
        phase1_ext = ext_tap.get()

        # ---- phase 2: a fixed pose with two off-manifold episodes, then silence on the external source
        q_on = robot_a(0.3, 1.0)
        q_off = q_on + 1e-3  # [1, 1, 1] is normal to robot A's manifold: residual sqrt(3) mm > tolerance
        put_source(session, 0, SetpointSource.EXTERNAL)
        t0, seq = time.monotonic(), 0
        for block in ("on", "off", "on", "off", "on"):
            for _ in range(30):
                q = q_on if block == "on" else q_off
                session.put(KEY, joints(seq, time.monotonic() - t0, q, layout={"psi": PSI_A, "d": [D_A] * 3}))
                seq += 1
                time.sleep(0.01)
        silent_at = time.monotonic()
        held = wait_until(lambda: "silent" in ((recorder.latest_status("controller", 0) or 0)
                                               and recorder.latest_status("controller", 0).detail.get("holding", "")),
                          10, what="the controller reporting the hold")
        hold_after_s = time.monotonic() - silent_at
        n_hold = len(tap.get())
        wait_until(lambda: len(tap.get()) > n_hold + 50, 10, what="the segment running while holding")
        put_source(session, 0, SetpointSource.TRAJECTORY)
        wait_until(lambda: tap.get()[-1]["source"] == SetpointSource.TRAJECTORY, 10, what="back on the trajectory")
    finally:
        tap.close()
        ext_tap.close()

    # every malformed message: exactly one Error with a reason naming the problem
    assert len(phase1_errors) == len(MALFORMED), [e.reason for e in phase1_errors]
    for (what, _, needle), err in zip(MALFORMED, phase1_errors):
        assert needle in err.reason, (what, err.reason)
    # nothing published came from a malformed message: each setpoint is the transcoding of its input
    inputs = {(j.seq, j.t): j for j in recorder.get("joints/external", 0)}
    for sp in phase1_ext:
        src = inputs[(sp["input_seq"], sp["input_t"])]
        assert sp["input_t"] < BAD_T
        np.testing.assert_allclose(sp["rho"], LAYOUT_A.encode(src.q) * scale, atol=1e-15)
    # the segment kept running: commands all along (no stall beyond load hiccups), within limits, on the manifold
    cmds = sorted({c["seq"]: c for c in tap.get()}.values(), key=lambda c: c["seq"])
    gaps = np.diff([c["stamp_ns"] * 1e-9 for c in cmds])
    assert gaps.max() < MAX_GAP_S, gaps.max()
    live = next(i for i, c in enumerate(cmds) if not c["held"])  # before it: a hold where the robot was
    rep = limit_report(cmds[live:], layout_b, config)
    assert rep["max_joint_v"] <= config.limits.v_max * (1 + GUARD_REL_TOL)
    assert rep["max_joint_a"] <= config.limits.a_max * (1 + GUARD_REL_TOL)
    assert max(float(layout_b.residual(j.q)) for j in recorder.get("joints/command", 0)) <= 1e-9
    for service in ("external", "controller", "encoder"):
        assert recorder.latest_status(service, 0).state == State.RUNNING, service

    # off-manifold: projected, reported once per episode (two episodes), never silently accepted
    off_errors = [e for e in external_errors(recorder)[len(MALFORMED):]]
    assert len(off_errors) == 2 and all("off robot A's manifold" in e.reason for e in off_errors), \
        [e.reason for e in off_errors]
    phase2 = ext_tap.get()[len(phase1_ext):]
    episodes = {0: set(), 1: set()}
    for sp in phase2:  # off inputs are seq 30-59 and 90-119; a backlog sends only its newest sample
        off = 30 <= sp["input_seq"] < 60 or 90 <= sp["input_seq"] < 120
        assert sp["projected"] == off, sp
        if off:
            episodes[sp["input_seq"] >= 90].add(sp["input_seq"])
        np.testing.assert_allclose(sp["rho"], LAYOUT_A.encode(q_on) * scale, atol=1e-15)
    assert episodes[0] and episodes[1], episodes
    # the hold: reported after the timeout, the setpoint came to rest and stayed there
    assert held and hold_after_s >= config.controller.external_timeout_s
    rest = [c for c in cmds if c["source"] == SetpointSource.EXTERNAL and c["held"]]
    assert rest and np.allclose([c["desired"]["rho_dot"] for c in rest[-30:]], 0.0)
    print(f"malformed: {len(MALFORMED)} errors; off-manifold episodes: {len(off_errors)}; "
          f"hold reported {hold_after_s:.2f} s after the stream stopped; limits {rep}")
