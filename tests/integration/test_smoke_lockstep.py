"""One lockstep move through real processes: the chain closes and the move ends at the goal."""

import numpy as np

from tests.integration.harness import planner_done, wait_until


def test_lockstep_move_reaches_goal(services, recorder):
    services.start_system(lockstep=True)
    wait_until(lambda: planner_done(recorder), 120, what="planner done")
    plan = recorder.get("plan")[-1]
    for k in range(4):
        sp = recorder.get("setpoint", k)[-1]
        np.testing.assert_allclose(sp.rho, plan.segments[k].goal, atol=1e-12)
        me = recorder.get("measured", k)[-1]
        assert np.hypot(*np.subtract(sp.rho, me.rho)) < 2e-4
    assert not recorder.invalid
