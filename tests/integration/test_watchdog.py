"""A service frozen for good is replaced by the supervisor's watchdog, and the move completes.

The whole lockstep chain runs under :class:`services.tools.launcher.Supervisor` with its watchdog
armed (launch key ``watchdog_s``, default 5 s, what ``clarkeflow up`` and ``clarkeflow demo`` run).
A third of the way into the move ``controller/1`` is stopped with SIGSTOP and never continued. Its
liveliness token stays up (the link lease is 10 s), so only the silent Status heartbeat shows it:
the survivors list it as frozen after the 1 s heartbeat timeout, the watchdog SIGKILLs it once it
has been silent for ``watchdog_s`` and the restart policy starts a new process, which rejoins like
after a SIGKILL (it adopts the current setpoint and measured state). Checked: a new process
within ``watchdog_s`` + 1 s of the freeze (the issue's bound), the kill counted on the
supervisor's Status, the move ends at the goal with one plan and one goal set, every tick
recorded, and the largest applied joint step at the fault-free bound (``check_steps``: lockstep
only pauses the clock, so a replacement must add nothing).
"""

from __future__ import annotations

import signal

from services.tools.launcher import WATCHDOG_S
from tests.integration.faults import FaultRun
from tests.integration.harness import wait_until
from tests.integration.test_faults import baseline, check_steps

VICTIM = "controller/1"


def test_frozen_controller_is_replaced_by_the_watchdog_and_the_move_completes(endpoint, tmp_path, figure):
    base = baseline(endpoint, tmp_path)
    with FaultRun(endpoint, tmp_path) as run:
        proc = run.proc(VICTIM)
        assert proc.spec.watchdog_s == WATCHDOG_S
        run.wait_mid_move(0.3)
        ticks_before = len(run.rec.get("clock"))
        fault = run.inject(VICTIM, signal.SIGSTOP)
        fault.detected_s, by = run.survivor_saw(fault, "frozen")
        wait_until(lambda: len(proc.pids) == 2, WATCHDOG_S + 30, poll=0.005,
                   what=f"a new {VICTIM} process\n{run.log_text()}")
        replaced_s = proc.started_at[1] - fault.at
        kill = run.sup.watchdog_events[0]
        assert kill["name"] == VICTIM and kill["pid"] == proc.pids[0], kill
        assert kill["silent_s"] >= WATCHDOG_S, kill  # not before the heartbeat was silent that long (rounded to ms)
        assert replaced_s < WATCHDOG_S + 1.0, (replaced_s, run.log_text())
        item = wait_until(lambda: run.status.first(
            lambda name, st: name == VICTIM and st.get("state") in ("running", "done"),
            after=proc.started_at[1]), 30, what=f"the new {VICTIM} running")
        rejoined_s = item[0] - fault.at
        launcher = wait_until(lambda: run.status.first(
            lambda name, st: name == "launcher" and (st.get("detail") or {}).get("watchdog_kills") == 1,
            after=fault.at), 10, what="the kill counted on the supervisor's Status")[2]
        row = next(r for r in launcher["detail"]["processes"] if r["name"] == VICTIM)
        assert row["watchdog_kills"] == 1, row
        assert "watchdog: controller/1" in run.log_text()
        wait_until(lambda: len(run.rec.get("clock")) > ticks_before + 20, 30, what="the clock runs again")
        run.wait_done()
        run.check_goal_reached()
        last = run.check_recording_complete(VICTIM)
        steps = check_steps(run, base)
        run.check_no_crash(allowed={VICTIM})
        assert proc.exits == [-signal.SIGKILL] and proc.restarts == 1 and proc.watchdog_kills == 1
    figure(f"frozen {VICTIM}", frozen_seen_s=round(fault.detected_s, 3), by=by, silent_at_kill_s=kill["silent_s"],
           replaced_s=round(replaced_s, 3), rejoined_s=round(rejoined_s, 3), ticks=last, **steps)
