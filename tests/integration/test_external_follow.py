"""Robot B (n = 5, d = 10 mm) follows robot A's injected joint stream through real processes.

Realtime sim (external streams run on wall time). Processes: router, sim, encoder/0, external/0,
controller/0, trajectory and ``clarkeflow inject`` (robot A: 3 tendons at 90/-30/210 deg, 8 mm,
circle phi = 0.5 rad, period 8 s, 100 Hz). While it streams, the test switches the segment to
the trajectory source and back (both while B moves), and inject switches back at the end: four
hand-overs, two in each direction. Checked on every tick: the decoded desired joint velocity
(reported by the controller on ``command``) and acceleration stay within v_max/a_max, the command
is the control law on that desired setpoint, its step has no part beyond what the rate limits
and the measured-noise feedback explain, and the joint commands lie on B's manifold.

Tracking tolerances (derived from config numbers, computed below, not tuned):

* measurement noise: uniform, amplitude a = 0.1 mm per joint. Its encoding is bounded by
  ||M_P,B||_2 ||e||_2 <= sqrt(2/n) sqrt(n) a = sqrt(2) a in the Clarke plane.
* the closed loop's reaction to that noise: the PT1 (beta = exp(-dt/tau)) with P feedback kp
  gives e_{k+1} = beta' e_k + (1 - beta) kp n_k, beta' = beta - (1 - beta) kp, so the state
  deviates by at most G sqrt(2) a with G = (1 - beta) kp / (1 - |beta'|) (= 0.91).
* PT1 lag: pre-compensation leaves a ramp error of v (dt - (1 - beta) tau) / ((1 - beta)(1 + kp))
  (0.46 ms of lag); plus the transport/scheduling latency of inject -> encoder -> controller and
  the sim's publication delay. LAG_BUDGET_S = 30 ms covers them: the architecture measured a p99
  of 4.8 ms for a full sim -> controller chain; 30 ms is 6x that for the shared 2-core machine.
  Each ms of lag is omega * 1 ms = 0.8 mrad of theta.

Per sample: |phi_B - phi_A| <= (1 + G) sqrt(2) a / d_B, and |theta_B - theta_A| <=
asin((1 + G) sqrt(2) a / r_B) + omega * LAG_BUDGET_S, with r_B = d_B phi. The mean theta error
(the lag; the noise averages out) must be below omega * LAG_BUDGET_S.

These bounds presuppose a real-time chain, which a machine shared with other test runs does not
always give (stalls of 0.1-0.4 s were seen at load average 20 on 2 cores; the sim then holds and
rate-limits late commands for up to a second). So the tracking is judged on the samples whose
chain *measurably* met the budget (:func:`clean_ticks`: the sim applied the controller's command
on each of the LOOP_MEMORY ticks before, checked exactly from the PT1 model and the noise bound;
external age + sim publication delay <= LAG_BUDGET_S; limiter locked on for LOCK_MEMORY ticks),
and at least MIN_CLEAN of them are required; too few on a machine that other jobs or the
hypervisor keep busy make the test an expected failure (``harness.HostWindow``). The limit checks above hold on every tick.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import msgpack
import numpy as np

from common.clarke import JointLayout
from common.wire.config import load_config
from common.wire.messages import SetpointSource
from common.switching import GUARD_REL_TOL
from tests.integration.harness import wait_until

ROOT = Path(__file__).resolve().parents[2]
CONFIG_PATH = ROOT / "deploy" / "external.toml"
PHI, PERIOD, SECONDS = 0.5, 8.0, 15.0
LAG_BUDGET_S = 0.030
LOOP_MEMORY = 20      # ticks: the loop forgets a disturbance as |beta'|^k (0.46^20 = 2e-7)
LOCK_MEMORY = 50      # ticks the limiter must have been locked on before a sample counts (settled)
MIN_CLEAN = 50        # clean samples (0.5 s) needed to judge the tracking (the bounds are per sample)


class CommandTap:
    """Raw subscriber on ``command``: keeps the extra fields the Recorder's decoder drops."""

    def __init__(self, session, key: str) -> None:
        self._lock = threading.Lock()
        self.items: list[dict] = []
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        m = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        with self._lock:
            self.items.append(m)

    def get(self) -> list[dict]:
        with self._lock:
            return list(self.items)

    def close(self) -> None:
        self._sub.undeclare()


def put_source(session, k: int, source: SetpointSource) -> None:
    session.put(f"clarke/demo/seg/{k}/source", msgpack.packb({"v": 1, "source": source}))


def start_segment(services) -> None:
    for name, args, seg in (("sim", (), None), ("encoder", (), 0), ("encoder", ("--external",), 0),
                            ("controller", (), 0), ("trajectory", (), None)):
        services.start(name, *args, segment=seg, config=CONFIG_PATH)


def clean_ticks(window: list[dict], meas_by_seq: dict, ext: list[dict], joints_meas: dict, joints_cmd: dict,
                config) -> tuple[set[int], dict]:
    """Ticks whose measurement reflects a chain that met its real-time budget, and the delays.

    Per tick j: ``applied`` = the sim applied the controller's command of tick j: with the PT1
    ``x_{j+1} = u_j + beta (x_j - u_j)`` and measurement noise of amplitude a, the measured joints
    satisfy ``|x~_{j+1} - u_j - beta (x~_j - u_j)|_inf <= (1 + beta) a`` exactly when u_j was applied
    (the sim holds or rate-limits commands that come late); ``ext`` = command stamp - sender stamp
    of the newest external setpoint published before it (transport + encoder + waiting); ``pub`` =
    how late the sim published the tick against its own schedule (stamp - t, relative to the least
    delayed tick). A tick is clean when, for it and the LOOP_MEMORY ticks before, applied holds and
    ext + pub <= LAG_BUDGET_S, and the limiter had been locked on for LOCK_MEMORY ticks.
    """
    dt, a = config.sim.dt, config.sim.noise
    beta = math.exp(-dt / config.sim.tau)
    ext_stamps = np.array([e["stamp_ns"] for e in ext], dtype=float)
    offsets = {k: m.stamp_ns * 1e-9 - m.t for k, m in meas_by_seq.items()}
    base = min(v for k, v in offsets.items() if k > 0)  # tick 0 goes out before the realtime schedule starts
    ok, locked, d_ext, d_pub, n_applied = {}, {}, [], [], 0
    for c in window:
        k = c["seq"]
        i = int(np.searchsorted(ext_stamps, c["stamp_ns"])) - 1
        if k not in meas_by_seq or k not in joints_cmd or k not in joints_meas or k + 1 not in joints_meas or i < 0:
            ok[k] = False
            continue
        u, x0, x1 = (np.asarray(v) for v in (joints_cmd[k], joints_meas[k], joints_meas[k + 1]))
        applied = float(np.abs(x1 - u - beta * (x0 - u)).max()) <= (1 + beta) * a + 1e-12
        age = (c["stamp_ns"] - ext[i]["input_stamp_ns"]) * 1e-9
        pub = offsets[k] - base
        d_ext.append(age), d_pub.append(pub)
        n_applied += applied
        ok[k] = applied and age + pub <= LAG_BUDGET_S
        locked[k] = c["locked"]
    clean = {k for k in ok
             if all(ok.get(j, False) for j in range(k - LOOP_MEMORY, k + 1))
             and all(locked.get(j, False) for j in range(k - LOCK_MEMORY, k))}
    summary = {"ticks": len(window), "applied": n_applied,
               "ext_plus_pub_late": sum(x + p > LAG_BUDGET_S for x, p in zip(d_ext, d_pub))}
    return clean, {"ext": d_ext, "pub": d_pub, "summary": summary}


def limit_report(cmds: list[dict], layout: JointLayout, config) -> dict:
    """Largest decoded desired joint velocity, finite-difference velocity, acceleration, and the
    joint-command step beyond what rate limits plus measured feedback allow."""
    dt, v_max, a_max = config.sim.dt, config.limits.v_max, config.limits.a_max
    dec = layout.decoder
    v = np.array([c["desired"]["rho_dot"] for c in cmds])
    p = np.array([c["desired"]["rho"] for c in cmds])
    seqs = np.array([c["seq"] for c in cmds])
    consecutive = np.diff(seqs) == 1
    jv = np.abs(v @ dec.T).max(axis=1)
    jv_fd = (np.abs(np.diff(p, axis=0) @ dec.T).max(axis=1) / dt)[consecutive]
    ja = (np.abs(np.diff(v, axis=0) @ dec.T).max(axis=1) / dt)[consecutive]
    return {"max_joint_v": float(jv.max()), "max_joint_v_fd": float(jv_fd.max()), "max_joint_a": float(ja.max()),
            "v_max": v_max, "a_max": a_max, "pairs": int(consecutive.sum()), "gaps": int((~consecutive).sum())}


def test_robot_b_follows_injected_robot_a(services, recorder, session, host):
    config = load_config(CONFIG_PATH)
    layout_b = config.segments[0].layout()
    tap = CommandTap(session, "clarke/demo/seg/0/command")
    ext_tap = CommandTap(session, "clarke/demo/seg/0/external/setpoint")
    try:
        start_segment(services)
        wait_until(lambda: len(tap.get()) > 50, 60, what="the segment's control loop running")
        inject = services.start("inject", "--segment", "0", "--seconds", str(SECONDS), "--phi", str(PHI),
                                "--period", str(PERIOD), config=CONFIG_PATH)
        first_ext = wait_until(lambda: next((c for c in tap.get() if c["source"] == SetpointSource.EXTERNAL), None), 30,
                               what="the controller switched to external")
        t_ext0 = first_ext["stamp_ns"] * 1e-9
        wait_until(lambda: time.time() > t_ext0 + 3.0, 10, what="3 s on external")
        put_source(session, 0, SetpointSource.TRAJECTORY)           # while B moves on the circle
        wait_until(lambda: time.time() > t_ext0 + 4.5, 10, what="1.5 s back on the trajectory")
        put_source(session, 0, SetpointSource.EXTERNAL)             # while B is still braking toward the origin
        assert inject.wait(SECONDS + 20) == 0, services.log("inject")
        last_traj = lambda: [c for c in tap.get() if c["source"] == SetpointSource.TRAJECTORY and c["stamp_ns"] * 1e-9 > t_ext0 + 6]
        wait_until(lambda: last_traj() and last_traj()[-1]["locked"] and len(last_traj()) > 100, 15,
                   what="the hand-over back to the trajectory completed")
    finally:
        tap.close()
        ext_tap.close()

    cmds = sorted({c["seq"]: c for c in tap.get()}.values(), key=lambda c: c["seq"])
    sources = [c["source"] for c in cmds]
    switches = [i for i in range(1, len(cmds)) if sources[i] != sources[i - 1]]
    assert [sources[i] for i in switches] == [SetpointSource.EXTERNAL, SetpointSource.TRAJECTORY] * 2, switches

    # --- limits through all four hand-overs (decoded desired setpoint the controller used), from the
    # first live setpoint on (before it the controller holds where the robot was first measured)
    live = next(i for i, c in enumerate(cmds) if not c["held"])
    rep = limit_report(cmds[live:], layout_b, config)
    tol = 1.0 + GUARD_REL_TOL
    print("limits:", rep)
    assert rep["max_joint_v"] <= config.limits.v_max * tol
    assert rep["max_joint_v_fd"] <= config.limits.v_max * tol
    assert rep["max_joint_a"] <= config.limits.a_max * tol

    # --- the joint commands: on B's manifold; no step beyond limits + measured feedback
    kp, tau_ff, dt = config.controller.kp, config.controller.tau_ff, config.sim.dt
    measured = {m.seq: np.asarray(m.rho) for m in recorder.get("measured", 0)}
    joints_cmd = recorder.get("joints/command", 0)
    assert max(float(layout_b.residual(j.q)) for j in joints_cmd) <= 1e-9
    bound_ff = ((1 + kp) * config.limits.v_max + tau_ff * config.limits.a_max) * dt * tol + 1e-12
    worst_excess, step_max, step_max_switch = -np.inf, 0.0, 0.0
    switch_seqs = [cmds[i]["seq"] for i in switches]
    for c0, c1 in zip(cmds[live:], cmds[live + 1:]):
        if c1["seq"] != c0["seq"] + 1 or c0["seq"] not in measured or c1["seq"] not in measured:
            continue
        for c in (c0, c1):  # the command is exactly the control law on the reported desired setpoint
            d = c["desired"]
            u = (1 + kp) * np.asarray(d["rho"]) + tau_ff * np.asarray(d["rho_dot"]) - kp * measured[c["seq"]]
            np.testing.assert_allclose(c["rho"], u, atol=1e-12)
        dq = np.abs(layout_b.decode(np.subtract(c1["rho"], c0["rho"])))
        feedback = kp * np.abs(layout_b.decode(measured[c1["seq"]] - measured[c0["seq"]]))
        worst_excess = max(worst_excess, float((dq - feedback - bound_ff).max()))
        step_max = max(step_max, float(dq.max()))
        if any(abs(c1["seq"] - s) <= 200 for s in switch_seqs):
            step_max_switch = max(step_max_switch, float(dq.max()))
    print(f"joint command step: max {step_max * 1e3:.3f} mm, within 2 s of a switch {step_max_switch * 1e3:.3f} mm; "
          f"rate-limit part bound {bound_ff * 1e3:.3f} mm")
    assert worst_excess <= 0.0

    # --- tracking after the last hand-over to external, on samples where the chain met its budget
    i_last_ext = switches[2]
    lock = next((c for c in cmds[i_last_ext:] if c["locked"] and c["source"] == SetpointSource.EXTERNAL), None)
    assert lock is not None, "the limiter never locked on the external stream"
    handover_s = (lock["seq"] - cmds[i_last_ext]["seq"]) * dt  # reported; bounded in tests/test_switching.py
    window = cmds[i_last_ext:switches[3]]
    meas_by_seq = {m.seq: m for m in recorder.get("measured", 0)}
    ext = sorted(ext_tap.get(), key=lambda e: e["stamp_ns"])
    jm = {j.seq: j.q for j in recorder.get("joints/measured", 0)}
    jc = {j.seq: j.q for j in joints_cmd}
    clean, delays = clean_ticks(window, meas_by_seq, ext, jm, jc, config)
    a_stream = recorder.get("joints/external", 0)
    layout_a = JointLayout(a_stream[0].layout["psi"], a_stream[0].layout["d"])
    rho_a = layout_a.encode(np.array([j.q for j in a_stream]))
    stamp_a = np.array([j.stamp_ns for j in a_stream], dtype=float)
    phi_a = np.hypot(rho_a[:, 0], rho_a[:, 1]) / layout_a.d_ref
    theta_a = np.unwrap(np.arctan2(rho_a[:, 1], rho_a[:, 0]))
    meas = [meas_by_seq[k] for k in sorted(clean) if stamp_a[0] <= meas_by_seq[k].stamp_ns <= stamp_a[-1]]
    print(f"chain over the window: {delays['summary']}; delays (ms): external age p50 {np.median(delays['ext']) * 1e3:.1f} "
          f"max {max(delays['ext']) * 1e3:.1f}; sim publication p50 {np.median(delays['pub']) * 1e3:.1f} "
          f"max {max(delays['pub']) * 1e3:.1f}; clean samples {len(meas)} of {len(window)}")
    with host.on_time("the tracking's clean samples"):
        assert len(meas) >= MIN_CLEAN, (f"only {len(meas)} samples where the real-time chain met its "
                                        f"{LAG_BUDGET_S * 1e3:g} ms budget: {delays['summary']}")
    stamp_b = np.array([m.stamp_ns for m in meas], dtype=float)
    rho_b = np.array([m.rho for m in meas])
    phi_b = np.hypot(rho_b[:, 0], rho_b[:, 1]) / layout_b.d_ref
    theta_b = np.arctan2(rho_b[:, 1], rho_b[:, 0])
    e_phi = phi_b - np.interp(stamp_b, stamp_a, phi_a)
    e_theta = np.angle(np.exp(1j * (theta_b - np.interp(stamp_b, stamp_a, theta_a))))

    noise = config.sim.noise
    beta = math.exp(-dt / config.sim.tau)
    beta_p = beta - (1 - beta) * kp
    G = (1 - beta) * kp / (1 - abs(beta_p))
    clarke_bound = (1 + G) * math.sqrt(2) * noise
    omega = 2 * math.pi / PERIOD
    r_b = layout_b.d_ref * PHI
    phi_tol = clarke_bound / layout_b.d_ref
    theta_tol = math.asin(clarke_bound / r_b) + omega * LAG_BUDGET_S
    print(f"tracking over {len(meas)} samples, hand-over {handover_s:.2f} s: "
          f"phi err max {np.abs(e_phi).max():.4f} rad (tol {phi_tol:.4f}), mean {e_phi.mean():+.5f}, "
          f"rms {np.sqrt((e_phi ** 2).mean()):.4f}; theta err max {np.abs(e_theta).max():.4f} rad "
          f"(tol {theta_tol:.4f}), mean {e_theta.mean():+.5f} (lag {-e_theta.mean() / omega * 1e3:+.1f} ms), "
          f"rms {np.sqrt((e_theta ** 2).mean()):.4f}")
    assert np.abs(e_phi).max() <= phi_tol
    assert np.abs(e_theta).max() <= theta_tol
    assert abs(e_theta.mean()) <= omega * LAG_BUDGET_S

    # --- the valid stream produced no error reports
    ext_errors = [e for e in recorder.get("@errors", 0) if e.key.endswith("joints/external")]
    assert not ext_errors, ext_errors
    assert not recorder.invalid
