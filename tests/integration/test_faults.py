"""Kill or freeze each service mid-move under supervision: detected, restarted, the move completes.

Every test runs the whole lockstep chain under :class:`services.tools.launcher.Supervisor` (what
``clarkeflow up --lockstep`` runs), injects one fault a third of the way into the move, and checks:

- detection on a *survivor's* Status: SIGKILL via liveliness within 200 ms, SIGSTOP via the missing
  heartbeat within the 1 s timeout (+ one message latency), and not before the timeout less one
  heartbeat period (the last heartbeat may have gone out up to a period before the stop): wall-clock
  budgets, so on a busy machine their failure is an expected one (``HostWindow.on_time``), as is a
  survivor killed by the launcher's watchdog;
- recovery: the launcher restarts a killed process, its token comes back, the clock runs again;
- the move completes at the goal, with exactly one plan and one goal set (nothing re-issued);
- the recording holds every tick (clock, joints/measured, measured, setpoint, joints/command);
- the sim's applied joint commands never step more than in the fault-free run (+10 %), and the
  actuator state never more than the fault-free closed loop can (``STATE_STEP_SUP_M``).

Why these bounds: the controller's K_P = 10 turns the 0.1 mm measurement noise into a command
jitter of about a millimetre per tick, far above ``v_max dt`` = 0.1 mm, so "the command never moves
faster than v_max" is false even without faults. In lockstep a fault only pauses the clock, so a
fault must add *nothing* to the fault-free step: that is what is checked. The largest command step
is a noise extreme against the opposite one (2.49-2.51 mm in every run). The PT1 filters the jitter
(factor 1 - exp(-dt/tau) = 0.049), and the largest state step is where a noise extreme meets the
top speed, which varies from run to run (0.10-0.12 mm: the move's start tick depends on when the
goals arrive); it is checked against the sup of :func:`tests.integration.faults.state_step_sup_m`
(0.234 mm), far below what a fault could add.
"""

from __future__ import annotations

import signal
import subprocess
import time

import pytest

from common.wire.messages import State
from common.runtime.node import alive_services, status_rate_hz
from common.wire.config import HEARTBEAT_TIMEOUT_S
from services.logger.parts import existing_parts, journal_path, rerun_cli
from services.logger.read import read_recording

from tests.integration.faults import DT, STATE_STEP_SUP_M, FaultRun
from tests.integration.harness import wait_until

DETECT_DEAD_S = 0.2
HEARTBEAT_PERIOD_S = 1.0 / status_rate_hz(HEARTBEAT_TIMEOUT_S)
FREEZE_S = 2.0
_baseline: dict[str, float] = {}


def baseline(endpoint, tmp_path) -> dict[str, float]:
    """Largest applied-command and actuator-state steps of a fault-free run (computed once)."""
    if not _baseline:
        (tmp_path / "baseline").mkdir()
        with FaultRun(endpoint, tmp_path / "baseline") as run:
            run.wait_done()
            run.check_goal_reached()
            run.check_recording_complete()
            d = run.sim_detail()
            _baseline.update(applied=d["max_applied_step_m"], state=d["max_state_step_m"])
    return _baseline


def check_steps(run: FaultRun, base: dict[str, float]) -> dict:
    d = run.sim_detail()
    applied, state = d["max_applied_step_m"], d["max_state_step_m"]
    assert applied <= 1.1 * base["applied"], (applied, base)
    assert state <= STATE_STEP_SUP_M, (state, STATE_STEP_SUP_M, base)
    assert d.get("resumes", 0) == 0  # lockstep never holds a command across ticks
    return {"max_applied_step_m": applied, "max_state_step_m": state}


def test_fault_free_baseline(endpoint, tmp_path, figure):
    base = baseline(endpoint, tmp_path)
    assert 0 < base["state"] <= STATE_STEP_SUP_M, (base, STATE_STEP_SUP_M)
    figure("fault-free", **base)


KILL_VICTIMS = ["controller/2", "encoder/1", "trajectory", "planner"]


@pytest.mark.parametrize("victim", KILL_VICTIMS)
def test_sigkill_mid_move_restart_and_recover(endpoint, tmp_path, victim, figure, host):
    base = baseline(endpoint, tmp_path)
    rrd = tmp_path / "run.rrd"
    with FaultRun(endpoint, tmp_path, rrd=rrd) as run:
        run.wait_mid_move(0.3)
        ticks_before = len(run.rec.get("clock"))
        fault = run.inject(victim, signal.SIGKILL)
        fault.detected_s, by = run.survivor_saw(fault, "dead")
        with host.on_time(f"{victim}'s death seen within {DETECT_DEAD_S} s"):
            assert fault.detected_s < DETECT_DEAD_S, (fault.detected_s, by)
        # the launcher restarts it; a survivor sees it come back, the clock runs on
        proc = run.proc(victim)
        wait_until(lambda: proc.restarts == 1, 15, what=f"{victim} restarted\n{run.log_text()}")
        item = wait_until(lambda: run.status.first(
            lambda name, st: name == victim and st.get("state") in (State.RUNNING, State.WAITING, State.DONE),
            after=fault.at + 0.05), 30, what=f"{victim} running again")
        fault.recovered_s = item[0] - fault.at
        wait_until(lambda: len(run.rec.get("clock")) > ticks_before + 20, 30, what="the clock runs again")
        run.wait_done()
        run.check_goal_reached()
        last = run.check_recording_complete(victim)
        steps = check_steps(run, base)
        run.check_no_crash(allowed={victim}, host=host)
        assert proc.exits == [-signal.SIGKILL]
    check_logger_has_every_tick(rrd, last)
    figure(f"SIGKILL {victim}", detected_s=round(fault.detected_s, 4), by=by,
           recovered_s=round(fault.recovered_s, 3), ticks=last, **steps)


STOP_VICTIMS = ["controller/2", "encoder/1", "trajectory", "planner", "sim"]


@pytest.mark.parametrize("victim", STOP_VICTIMS)
def test_sigstop_sigcont_mid_move(endpoint, tmp_path, victim, figure, host):
    base = baseline(endpoint, tmp_path)
    with FaultRun(endpoint, tmp_path) as run:
        run.wait_mid_move(0.3)
        fault = run.inject(victim, signal.SIGSTOP)
        fault.detected_s, by = run.survivor_saw(fault, "frozen")
        with host.on_time(f"{victim}'s freeze seen within {HEARTBEAT_TIMEOUT_S + 0.15:g} s"):
            assert fault.detected_s < HEARTBEAT_TIMEOUT_S + 0.15, (fault.detected_s, by)
        assert fault.detected_s > HEARTBEAT_TIMEOUT_S - HEARTBEAT_PERIOD_S - 0.05, fault.detected_s  # no false alarm
        time.sleep(max(0.0, fault.at + FREEZE_S - time.monotonic()))  # the fault's duration, not a sync
        resumed_at = run.inject(victim, signal.SIGCONT).at
        item = wait_until(lambda: run.status.first(
            lambda name, st: name != victim and name != "sim" and victim not in peers_frozen(st)
            and name in ("trajectory", "controller/0"), after=resumed_at + 0.05), 10,
            what="survivors no longer report it frozen")
        fault.recovered_s = item[0] - resumed_at
        run.wait_done()
        run.check_goal_reached()
        last = run.check_recording_complete()
        steps = check_steps(run, base)
        run.check_no_crash(host=host)
        assert run.sim_detail().get("waiting_for", []) == []  # a lockstep wait was cleared again
    figure(f"SIGSTOP {victim}", detected_s=round(fault.detected_s, 4), by=by,
           resumed_s=round(fault.recovered_s, 3), ticks=last, **steps)


def test_sigkill_sim_halts_safely(endpoint, tmp_path, figure):
    """The one service that does not resume: a restarted sim halts and nothing moves."""
    with FaultRun(endpoint, tmp_path) as run:
        run.wait_mid_move(0.3)
        fault = run.inject("sim", signal.SIGKILL)
        fault.detected_s, by = run.survivor_saw(fault, "dead")
        assert fault.detected_s < DETECT_DEAD_S, (fault.detected_s, by)
        ticks = {m.seq for m in run.rec.get("clock")}
        proc = run.proc("sim")
        wait_until(lambda: proc.restarts == 1, 15, what="sim restarted")
        item = wait_until(lambda: run.status.first(lambda n, st: n == "sim" and st.get("state") == State.HALTED,
                                                   after=fault.at), 30, what="restarted sim halted")
        fault.recovered_s = item[0] - fault.at
        assert "not resuming" in item[2]["last_error"]
        # survivors hold: no new tick, no new command after the kill (give them a second of wall time)
        n_cmd = len(run.rec.get("joints/command", 0))
        wait_until(lambda: run.status.first(lambda n, st: n == "sim", after=item[0] + 1.0), 5, what="1 s more")
        assert {m.seq for m in run.rec.get("clock")} == ticks
        assert len(run.rec.get("joints/command", 0)) == n_cmd
        assert all(t == sorted(ticks)[i] for i, t in enumerate(sorted(ticks)))
        run.check_no_crash(allowed={"sim"})
    figure("SIGKILL sim", detected_s=round(fault.detected_s, 4), by=by,
           halted_after_s=round(fault.recovered_s, 3), ticks=max(ticks))


def test_sigkill_logger_mid_move_restarted_files_verified_and_complete(endpoint, tmp_path, figure):
    """A killed logger (realtime, supervised with restart on failure): its restart finalises the file
    and writes on into the next part under the same recording id; every part passes ``rerun rrd
    verify``, no tick is written twice, and the only ticks missing are one block: those published
    while no logger was subscribed (the restart gap, counted in the figures), and those still queued
    in the killed logger's Zenoh channels, not yet taken into its journal (a logger at nice 10 on a
    busy machine lags: the block may start before the kill, but never before the newest tick the
    killed logger reported on its Status, ``t``: what it had taken is in its journal)."""
    rrd = tmp_path / "run.rrd"
    with FaultRun(endpoint, tmp_path, rrd=rrd, lockstep=False, logger_restart="on-failure") as run:
        run.wait_mid_move(0.3)
        killed_at_tick = run.rec.get("clock")[-1].seq
        taken_tick = round(run.rec.latest_status("logger").t / DT)  # the newest Tick it had handled, by its Status
        fault = run.inject("logger", signal.SIGKILL)
        proc = run.proc("logger")
        wait_until(lambda: proc.restarts == 1, 15, what=f"logger restarted\n{run.log_text()}")
        wait_until(lambda: "logger" in alive_services(run.rec.session, run.rec.keys, 0.5), 30,
                   what="the restarted logger alive")
        alive_at_tick = run.rec.get("clock")[-1].seq
        fault.recovered_s = time.monotonic() - fault.at
        run.wait_done()  # (the control loop does not depend on the logger: its figures are checked above)
        published = [{m.seq for m in run.rec.get("joints/measured", k)} for k in range(4)]
        run.check_no_crash(allowed={"logger"})
        assert proc.exits == [-signal.SIGKILL]
    parts = existing_parts(rrd)
    assert parts == [rrd, rrd.with_name("run.1.rrd")], parts
    for part in parts:
        v = subprocess.run([str(rerun_cli()), "rrd", "verify", str(part)], capture_output=True, text=True, timeout=120)
        assert v.returncode == 0, f"{part}: {v.stdout + v.stderr}"
    recording = read_recording(rrd)
    assert len(recording.recording_ids) == 1, recording.recording_ids
    gaps = []
    for k in range(4):  # (realtime: the sim skips the ticks it is too late for, so compare with what it published)
        ticks, _, _ = recording.scalars(f"demo/seg/{k}/joints/measured")
        assert len(set(ticks.tolist())) == len(ticks), f"segment {k}: ticks written twice"
        missing = sorted(published[k] - set(ticks.tolist()))  # what the test's own subscriber saw
        if missing:  # one block, between the kill and the restarted logger's subscription (its
            # last few ticks may be ragged: the new subscription becomes live while they arrive)
            block = sorted(t for t in published[k] if missing[0] <= t <= missing[-1])
            edge = missing[-1] - EDGE_TICKS
            assert [t for t in missing if t < edge] == [t for t in block if t < edge], missing[:20]
            assert taken_tick <= missing[0] <= killed_at_tick + 20 and missing[-1] <= alive_at_tick + 20, \
                (missing[0], missing[-1], taken_tick, killed_at_tick, alive_at_tick)
        gaps.append(len(missing))
    figure("SIGKILL logger", gap_ticks=max(gaps), kill_to_alive_ticks=alive_at_tick - killed_at_tick,
           backlog_ticks=killed_at_tick - taken_tick,
           restarted_alive_s=round(fault.recovered_s, 3), ticks=max(published[0]), parts=len(parts))


EDGE_TICKS = 5
"""Ticks at the end of a logger's gap that may be ragged (recorded or not) around its resubscription."""


def peers_frozen(status: dict) -> list[str]:
    return ((status.get("detail") or {}).get("peers") or {}).get("frozen", [])


def check_logger_has_every_tick(rrd, last_tick: int) -> None:
    """Nothing lost: the logger's recording holds every tick the sim published, across the fault.
    The logger's stop completed (a stop cut short by its deadline leaves the journal of the rows
    it had not written yet), so the file is the whole recording."""
    assert not journal_path(rrd).exists(), "the logger's stop was cut short: its journal is left"
    recording = read_recording(rrd)
    for k in range(4):
        ticks, _, _ = recording.scalars(f"demo/seg/{k}/joints/measured")
        missing = sorted(set(range(last_tick + 1)) - set(ticks.tolist()))
        assert not missing, (f"segment {k}: the recording lacks {len(missing)} of {last_tick + 1} ticks, "
                             f"from {missing[0]} to {missing[-1]}: {missing[:10]}")
