"""Section ``demo``: the realtime demo as ``make demo`` runs it (logger included), once, for where the
CPU goes with every observer running.

The chain sections (``realtime``, ``lockstep``) run the chain without the logger and the demo's
recorder; this one runs ``clarkeflow demo`` (its default config: 4 segments at 100 Hz, one move) and
reports its summary's CPU figures (:mod:`services.tools.process_cpu`: % of one core per process from
the first plan to the planner's done): the control chain's and the observers' sums (logger, the
demo's own process with its recorder, router, planner) against issue 11's budgets, next to the run's
missed deadlines and host steal. ``--quick`` runs the same demo (it has no shorter form).
"""

from __future__ import annotations

import signal
import tempfile
from pathlib import Path

from common.runtime.stop_deadline import STOP_SIGNALS
from services.tools.demo import run_demo
from services.tools.launcher import default_launch_path
from services.tools.bench.system import DEMO_CONFIG


def run(quick: bool = False, log_dir: Path | None = None) -> dict:
    """One realtime ``clarkeflow demo``; its ``cpu``, ``missed_deadlines``, ``ok`` and ``machine``."""
    handlers = {sig: signal.getsignal(sig) for sig in STOP_SIGNALS}  # the demo's node takes SIGINT/SIGTERM
    try:
        with tempfile.TemporaryDirectory(prefix="bench-demo-") as tmp:
            out = Path(log_dir) if log_dir else Path(tmp)
            s = run_demo(str(DEMO_CONFIG), out, lockstep=False, seed=None, moves=1,
                         launch_path=str(default_launch_path()), rrd=True, quiet=True)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)  # a Ctrl-C stops the rest of the bench again
    if not s.get("cpu"):
        raise RuntimeError("the demo measured no CPU window (no plan was seen)")
    return {"ok": s["ok"], "ticks": s["ticks"], "missed": s["missed_deadlines"], "cpu": s["cpu"],
            "steal_percent": s["machine"]["steal_percent"], "load_avg_1min": s["machine"]["load_avg_1min"],
            "speed_ns_per_op": s["machine"].get("speed_ns_per_op")}
