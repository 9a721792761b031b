"""A goal set is published once per move, so a lost goal would stall a run (seen under a fuzz flood:
the trajectory generator's input ring lost goal set 3 and the demo waited for it until its timeout).
The real planner process publishes its newest goal set again every ``GOAL_RESEND_S`` until a plan
of it appears on the bus, then stops; the copies are the same messages."""

from __future__ import annotations

import threading
import time

from common.wire import messages as msg
from services.planner import GOAL_RESEND_S
from tests.integration.harness import wait_until
from tests.integration.system import K


def test_the_planner_publishes_its_goal_set_again_until_it_is_planned(services, session, keys):
    copies: list[tuple[float, bytes]] = []
    lock = threading.Lock()

    def on_goal(sample) -> None:
        with lock:
            copies.append((time.monotonic(), sample.payload.to_bytes()))

    sub = session.declare_subscriber(keys.goal(0), on_goal)
    try:
        services.start("planner", "--moves", "1")
        wait_until(lambda: len(copies) >= 3, 30, what="the goal of segment 0 published three times")
        with lock:
            first = [msg.decode(msg.Clarke, p) for _, p in copies]
        assert {g.seq for g in first} == {1} and len({(g.rho, g.t, g.stamp_ns) for g in first}) == 1, first
        gaps = [b - a for (a, _), (b, _) in zip(copies, copies[1:3])]
        assert all(gap >= 0.8 * GOAL_RESEND_S for gap in gaps), gaps  # paced, not a burst

        seg = msg.PlanSegment(start=(0.0, 0.0), goal=first[0].rho, T_own=1.0)
        plan = msg.Plan(seq=1, t=0.0, t0=0.0, T=1.0, mode=msg.PlanMode.PAPER, goal_seq=1, segments=(seg,) * K)
        session.put(keys.plan, msg.encode(plan))
        quiet_s = 4 * GOAL_RESEND_S  # a planner still sending would never leave a gap this long

        def quiet() -> bool:
            with lock:
                return time.monotonic() - copies[-1][0] >= quiet_s
        wait_until(quiet, 30, what=f"no copy of the goal for {quiet_s} s once the plan is out")
    finally:
        sub.undeclare()

