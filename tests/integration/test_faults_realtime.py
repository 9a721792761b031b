"""Freeze a controller in a *realtime* run: the sim holds, then resumes rate-limited; the move completes.

The whole realtime chain (sim on wall time, not ``--lockstep``) runs under
:class:`services.tools.launcher.Supervisor` (:class:`tests.integration.faults.FaultRun`); a third of
the way into the move ``controller/2`` is stopped (SIGSTOP) and continued (SIGCONT) after
``freeze_s``. Two durations, both far above ``[sim] resume_after_s`` (50 ms = 5 ticks: the sim
must resume rate-limited, not treat it as jitter): 0.3 s stays below ``[sim] command_timeout_s``
(0.5 s: held but not yet reported), 0.8 s is above it (the hold must be reported in Status
``detail.holding`` and cleared on resume; 0.3 s of margin either side of the threshold, 30 ticks,
so neither case depends on scheduling). Checked:

- **held, never extrapolated**: from the recording, by causality, not by timing. ``u`` is the last
  ``joints/command`` of segment 2 stamped (``stamp_ns``, the controller's wall clock) before the
  SIGCONT, ``s0`` its tick; ``e`` is the last clock tick the sim stamped before the SIGCONT. The
  stopped controller published nothing in between, so every sim step from just after ``s0`` up to
  ``e - 1`` applied ``u``. (Not "the largest gap in the command seqs": on SIGCONT the controller
  first answers ticks still queued from before, so seqs inside the freeze reach the sim late.) The
  model starts at ``j0``, a few ticks after the tick the sim was in when ``u`` was sent (a loaded
  sim catching up may be ticks ahead of ``s0``).
  During the hold the actuator state is exactly the PT1 response ``x_j = u + a^(j-j0) (x_j0 - u)``
  (``a = exp(-dt/tau)``). The measured joints carry uniform noise of amplitude ``noise``, so every
  measured sample of the hold lies within ``2 noise`` of that response started from a measured
  sample ``j0`` a few ticks into the hold (plus a float margin). This bound holds whatever the
  load: it is about tick indices, never about wall time. An extrapolating sim or a jump leaves it.
- **resumed rate-limited**: the hold ``e - s0`` is at least ``resume_after_s`` long and the sim's
  Status ``resumes`` count increased; the first command for a tick >= ``e`` is more than ``catch_m``
  from ``u`` (``jump_without_limiter_m``, what a pass-through sim would apply at once: the limiter
  had to ramp).
- **actuator-state step** (sim Status ``max_state_step_m``, whole run, every segment) within
  ``max(v_max dt, fault-free step) + (1 - a) catch_m``. The K_P = 10 controller turns the 0.1 mm
  measurement noise into millimetre command jitter, of which the PT1 passes 1 - a = 4.9 %, so a
  fault-free run already steps a little above ``v_max dt``; that figure comes from a fault-free
  realtime run in the same session. The resume adds one thing by design: the limiter's ramp moves
  each joint at <= v_max, which a PT1 follows at <= v_max per tick (state step <= ``v_max dt``),
  and it hands over once within ``catch_m`` (``10 v_max dt`` = 1 mm) of the target, a last jump of
  which the state takes ``(1 - a) catch_m`` = 0.049 mm in one tick. The lockstep fault tests'
  ``x 1.1`` has no room for that hand-over (a lockstep run never resumes).
- the recorded ``joints/measured`` of segment 2 never step more than that bound + ``2 noise``;
- the move ends at the goal: one plan, one goal set, the last setpoint is the goal and the measured
  Clarke coordinates of the last ``FINAL_TICKS`` ticks average to within the noise amplitude of it
  (the demo's ``final_error_clarke`` check). Not one sample, as in lockstep: in realtime a loaded
  controller skips ticks, the sim holds a command carrying K_P x noise (about 1 mm) for a few ticks,
  and the state wanders by a few tenths of a millimetre around the goal before the next command;
- no process crashed.

Realtime on a shared 2-core machine: nothing here asserts a wall-clock latency or a count of
missed deadlines; every wait is bounded. The final error and the state step presuppose a chain that
is mostly on time: the loop ``e_{k+1} = a e_k - (1 - a) K_P e_{k-d}`` with d ticks of delay has
the spectral radius 0.46, 0.70, 0.93, 1.01 for d = 0..3, so a chain late by two ticks and more
(a host that takes a third of the CPU) rings or oscillates around the goal. And the freeze is
sent a third into the move by the test's wall clock: a loaded machine can deliver it where the
setpoint barely moves, so that the limiter has nothing to ramp. Those three checks (the jump, the
state step, the final error) fail as expected failures on a machine that other jobs or the
hypervisor keep busy (``harness.HostWindow``); the hold's checks, by causality, hold whatever the load.
"""

from __future__ import annotations

import math
import signal
import time

import numpy as np
import pytest

from common.wire import messages as msg
from services.sim import ResumeLimiter
from tests.integration.faults import CONFIG, DT, K, V_MAX, FaultRun
from tests.integration.harness import HostWindow, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SEG = 2
VICTIM = f"controller/{SEG}"
NOISE = CONFIG.sim.noise
A = math.exp(-DT / CONFIG.sim.tau)
RESUME_AFTER_TICKS = max(2, round(CONFIG.sim.resume_after_s / DT))  # as services.sim.Sim
CATCH_M = ResumeLimiter(V_MAX, CONFIG.limits.a_max, DT).catch_m
TIMEOUT_TICKS = round(CONFIG.sim.command_timeout_s / DT)
FINAL_TICKS = 50
"""Ticks (0.5 s, within the planner's 1 s settle time) averaged for the final error."""
HOLD_SLACK_TICKS = 4
"""The held command ``u`` was sent while the sim was in tick ``t_u`` (from the stamps); the sim
takes it in that tick or, arriving after the deadline, the next one; these ticks more leave room
for 30 ms in transit (10x the median loop latency) before the model of the hold starts."""
FLOAT_M = 1e-9
"""Float margin of the exact bounds (m): the PT1 and the noise are computed in doubles."""
_baseline: dict[str, float] = {}


def baseline(endpoint, tmp_path) -> dict[str, float]:
    """The sim's step figures of a fault-free realtime run (computed once per session)."""
    if not _baseline:
        (tmp_path / "baseline").mkdir()
        host = HostWindow()
        with FaultRun(endpoint, tmp_path / "baseline", lockstep=False) as run:
            run.wait_done()
            final = check_goal_reached(run)
            run.check_no_crash(host=host)
            d = run.sim_detail()
            with host.on_time("the final error, and the largest actuator-state step within 2 v_max dt"):
                assert final < NOISE, final
                assert 0 < d["max_state_step_m"] < 2 * V_MAX * DT, d
            _baseline.update(final_error_m=final, applied=d["max_applied_step_m"],
                             state=d["max_state_step_m"], resumes=d["resumes"], ticks=d["ticks"],
                             missed=run.status.latest("sim")["missed"])
    return _baseline


def check_goal_reached(run: FaultRun) -> float:
    """One plan, one goal set, the last setpoints are the goals; returns the largest final error (m),
    which the caller judges last (it presupposes a chain on time: see the module docstring)."""
    plans = {p.seq: p for p in run.rec.get("plan")}
    assert sorted(plans) == [1], f"exactly one plan expected (no re-plan, no re-issue): {sorted(plans)}"
    assert {g.seq for k in range(K) for g in run.rec.get("goal", k)} == {1}
    worst = 0.0
    for k in range(K):
        goal = np.asarray(plans[1].segments[k].goal)
        np.testing.assert_allclose(run.rec.get("setpoint", k)[-1].rho, goal, atol=1e-12)
        last = np.array([m.rho for m in run.rec.get("measured", k)[-FINAL_TICKS:]])
        worst = max(worst, float(np.hypot(*(last.mean(axis=0) - goal))))
    return worst


def sim_status_after(run: FaultRun, after: float, pred):
    return run.status.first(lambda name, st: name == "sim" and pred(st.get("detail") or {}), after=after)


def test_realtime_fault_free_baseline(endpoint, tmp_path, figure):
    base = baseline(endpoint, tmp_path)  # checks the run's final error and state step (on time)
    figure("realtime fault-free", **base)


@pytest.mark.parametrize("freeze_s", [0.3, 0.8], ids=["below-command-timeout", "above-command-timeout"])
def test_realtime_sigstop_controller_holds_and_resumes_rate_limited(endpoint, tmp_path, freeze_s, figure):
    base = baseline(endpoint, tmp_path)
    host = HostWindow()
    with FaultRun(endpoint, tmp_path, lockstep=False) as run:
        run.wait_mid_move(0.3)
        # a jitter-long miss may already have resumed a segment: count from here, not from 0
        item = wait_until(lambda: sim_status_after(run, time.monotonic() - 0.2,
                                                   lambda d: "resumes" in d and SEG not in d.get("resuming", [])),
                          10, poll=0.01, what="a fresh sim Status, segment 2 not resuming")
        resumes_before = item[2]["detail"]["resumes"]
        fault = run.inject(VICTIM, signal.SIGSTOP)
        time.sleep(max(0.0, fault.at + freeze_s - time.monotonic()))  # the fault's duration, not a sync
        cont_ns = msg.now_ns()  # the clock of stamp_ns; the controller is stopped before and until here
        resumed_at = run.inject(VICTIM, signal.SIGCONT).at
        wait_until(lambda: sim_status_after(run, resumed_at, lambda d: d.get("resumes", 0) > resumes_before),
                   10, what="the sim resuming the frozen segment")
        run.wait_done()
        final = check_goal_reached(run)
        run.check_no_crash(host=host)
        d = run.sim_detail()
        missed = run.status.latest("sim")["missed"]
        reported = run.status.first(lambda name, st: name == "sim" and SEG in (st.get("detail") or {}).get(
            "holding", []), after=fault.at)
        sent = [(m.stamp_ns, m.seq, np.asarray(m.q)) for m in run.rec.get("joints/command", SEG)]
        measured = {m.seq: np.asarray(m.q) for m in run.rec.get("joints/measured", SEG)}
        ticks = sorted((m.stamp_ns, m.seq) for m in run.rec.get("clock"))
        assert d["mode"] == msg.ClockMode.REALTIME and d.get("holding", []) == [], d

    # ---- the hold, by causality: u (tick s0) is the last command sent before SIGCONT, e the last tick
    u_ns, s0, u = max((c for c in sent if c[0] < cont_ns), key=lambda c: c[0])
    e = max(seq for ns, seq in ticks if ns < cont_ns)
    t_u = max(seq for ns, seq in ticks if ns <= u_ns)  # the sim's tick when u was sent (>= s0)
    hold_ticks = e - s0
    assert hold_ticks >= RESUME_AFTER_TICKS, (s0, e)
    assert d["resumes"] > resumes_before, (d, resumes_before)
    fresh = min((c for c in sent if c[0] >= cont_ns and c[1] >= e), key=lambda c: c[0])
    jump = float(np.max(np.abs(fresh[2] - u)))  # judged last: the freeze must land while the robot moves
    if hold_ticks > TIMEOUT_TICKS + 1:  # held longer than command_timeout_s: reported, and cleared on resume
        assert reported is not None, (hold_ticks, d)
    if freeze_s > CONFIG.sim.command_timeout_s:
        assert hold_ticks > TIMEOUT_TICKS, f"a {freeze_s} s freeze held {hold_ticks} ticks only"

    # ---- held: the measured joints of the hold follow the PT1 response to the held command
    j0 = t_u + 2 + HOLD_SLACK_TICKS  # from this state on, every step until e - 1 applied u
    hold = [j for j in range(j0, e + 1) if j in measured]
    assert hold and hold[0] == j0, "the recording lacks the hold's measured joints"
    dev = max(float(np.max(np.abs(measured[j] - (u + A ** (j - j0) * (measured[j0] - u))))) for j in hold)
    assert dev <= 2 * NOISE + FLOAT_M, f"not held: {dev:.3e} m off the PT1 response to the held command"

    # ---- rate-limited: actuator steps within the fault-free bound, in the sim and in the recording
    # (the fault-free step is a figure of another run's timing: a chain late more often steps more)
    state_bound = max(V_MAX * DT, base["state"]) + (1 - A) * CATCH_M
    after = [j for j in sorted(measured) if j >= s0]
    meas_step = max(float(np.max(np.abs(measured[b] - measured[a])))
                    for a, b in zip(after, after[1:]) if b == a + 1)
    with host.on_time("the freeze landing mid-move, the actuator-state step and the final error"):
        # the signal is sent a third into the move by the test's wall clock; a loaded machine can
        # deliver it where the setpoint barely moves, and then the limiter has nothing to ramp
        assert jump > CATCH_M, f"the freeze left a jump of {jump:.2e} m only: the limiter had nothing to ramp"
        assert d["max_state_step_m"] <= state_bound, (d["max_state_step_m"], base)
        assert meas_step <= state_bound + 2 * NOISE + FLOAT_M, meas_step
        assert final < NOISE, final

    figure(
        f"SIGSTOP {VICTIM} {freeze_s} s",
        hold_ticks=hold_ticks, model_ticks=len(hold), sim_ahead_ticks=t_u - s0, held_dev_m=round(dev, 7),
        reported=reported is not None, resumes=(resumes_before, d["resumes"]), jump_without_limiter_m=round(jump, 6),
        max_state_step_m=d["max_state_step_m"], state_bound_m=state_bound,
        max_applied_step_m=d["max_applied_step_m"], measured_step_m=round(meas_step, 7),
        final_error_m=final, ticks=d["ticks"], missed=missed)
