"""ControllerCore without Zenoh: source switching, holds and the rate limit on the desired setpoint."""

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.wire import messages as msg
from common.wire.config import load_config
from common.control import ClarkeController
from common.switching import GUARD_REL_TOL
from common.trajectory import PointToPoint
from services.controller import LATE_SETPOINT_AT_KEPT, ControllerCore
CONFIG = load_config(Path(__file__).resolve().parents[1] / "deploy" / "external.toml")
DT = CONFIG.sim.dt
V_MAX, A_MAX = CONFIG.limits.v_max, CONFIG.limits.a_max
TOL = 1 + GUARD_REL_TOL


def ext_setpoint(seq, rho, rho_dot=(0.0, 0.0), rho_ddot=(0.0, 0.0)):
    return msg.Setpoint(seq=seq, t=0.0, rho=tuple(rho), rho_dot=tuple(rho_dot), rho_ddot=tuple(rho_ddot),
                        source=msg.SetpointSource.EXTERNAL)


def traj_setpoint(seq, traj):
    pos, vel, acc = traj.sample(seq * DT)
    return msg.Setpoint(seq=seq, t=seq * DT, rho=tuple(pos), rho_dot=tuple(vel), rho_ddot=tuple(acc))


def circle(t, r=0.005, period=8.0, theta0=0.0):
    w = 2 * math.pi / period
    p = r * np.array([math.cos(theta0 + w * t), math.sin(theta0 + w * t)])
    v = r * w * np.array([-math.sin(theta0 + w * t), math.cos(theta0 + w * t)])
    return p, v, -w * w * p


class Run:
    """Drives a core tick by tick (sim time = wall time = k dt) and checks the limits every tick."""

    def __init__(self, config=CONFIG):
        self.core = ControllerCore(config, 0)
        self.dec = self.core.layout.decoder
        self.k = 0
        self.prev = None
        self.worst = {"v": 0.0, "dp": 0.0, "dv": 0.0}

    def tick(self, rho_m=None):
        core, k = self.core, self.k
        rho_m = core.last.rho if rho_m is None else rho_m
        u, q = core.command(k, k * DT, np.asarray(rho_m), now=k * DT)
        d = core.last
        if self.prev is not None:
            p0, v0 = self.prev
            self.worst["v"] = max(self.worst["v"], float(np.abs(self.dec @ d.rho_dot).max()))
            self.worst["dp"] = max(self.worst["dp"], float(np.abs(self.dec @ (d.rho - p0)).max()) / DT)
            self.worst["dv"] = max(self.worst["dv"], float(np.abs(self.dec @ (d.rho_dot - v0)).max()) / DT)
        self.prev = (np.array(d.rho), np.array(d.rho_dot))
        self.k += 1
        return u, q, d

    def within_limits(self):
        return (self.worst["v"] <= V_MAX * TOL and self.worst["dp"] <= V_MAX * TOL and
                self.worst["dv"] <= A_MAX * TOL)


def test_trajectory_setpoints_pass_through_unchanged_and_the_law_is_applied():
    run = Run()
    traj = PointToPoint(np.zeros(2), np.array([0.004, -0.002]), 2.0)
    law = ClarkeController(kp=CONFIG.controller.kp, tau_ff=CONFIG.controller.tau_ff)
    rng = np.random.default_rng(502)
    for k in range(250):
        sp = traj_setpoint(k, traj)
        run.core.add_setpoint(sp)
        rho_m = np.asarray(sp.rho) + rng.uniform(-1e-4, 1e-4, 2)
        u, q, d = run.tick(rho_m)
        assert d.rho == sp.rho and d.rho_dot == sp.rho_dot
        np.testing.assert_array_equal(u, law.update(sp.rho, sp.rho_dot, rho_m))
        assert float(run.core.layout.residual(q)) <= 1e-15
    assert run.core.limiter.locked and run.within_limits()


def test_switching_both_ways_while_moving_stays_within_limits_and_locks_on():
    run = Run()
    core = run.core
    traj = PointToPoint(np.zeros(2), np.zeros(2), 0.0)  # trajectory at rest at the origin
    events = {100: msg.SetpointSource.EXTERNAL, 400: msg.SetpointSource.TRAJECTORY, 480: msg.SetpointSource.EXTERNAL, 900: msg.SetpointSource.TRAJECTORY}
    locked_ext = []
    for k in range(1200):
        core.add_setpoint(traj_setpoint(k, traj))
        p, v, a = circle(k * DT)
        core.add_external(ext_setpoint(k, p, v, a), now=k * DT)
        if k in events:
            assert core.set_source(events[k])
        run.tick()
        if core.source == msg.SetpointSource.EXTERNAL and core.limiter.locked:
            locked_ext.append(k)
            np.testing.assert_allclose(core.last.rho, p, atol=1e-15)
    assert run.within_limits(), run.worst
    assert locked_ext and locked_ext[0] < 480 and locked_ext[-1] < 900
    assert core.limiter.locked and np.allclose(core.last.rho, 0.0)  # back on the trajectory
    assert not core.set_source(msg.SetpointSource.TRAJECTORY)  # no change, no new hand-over


@settings(max_examples=40, deadline=None)
@given(switch_ticks=st.lists(st.integers(1, 600), min_size=1, max_size=6, unique=True),
       r=st.floats(0.0, 0.012), period=st.floats(0.5, 20.0), theta0=st.floats(-math.pi, math.pi),
       jumps=st.lists(st.tuples(st.integers(0, 600), st.floats(-0.01, 0.01), st.floats(-0.01, 0.01)), max_size=3))
def test_random_switches_and_infeasible_external_streams_never_exceed_limits(switch_ticks, r, period, theta0, jumps):
    """Streams up to 15x too fast, with position jumps, switched at random ticks."""
    run = Run()
    core = run.core
    traj = PointToPoint(np.zeros(2), np.array([0.003, 0.003]), 3.0)
    offset = np.zeros(2)
    jumps = {k: np.array([x, y]) for k, x, y in jumps}
    for k in range(650):
        core.add_setpoint(traj_setpoint(k, traj))
        offset = jumps.get(k, offset)
        p, v, a = circle(k * DT, r, period, theta0)
        core.add_external(ext_setpoint(k, p + offset, v, a), now=k * DT)
        if k in switch_ticks:
            core.set_source(msg.SetpointSource.EXTERNAL if core.source == msg.SetpointSource.TRAJECTORY else msg.SetpointSource.TRAJECTORY)
        run.tick()
    assert run.within_limits(), run.worst


def test_silent_external_stream_dead_reckons_then_brakes_then_reports_holding():
    run = Run()
    core = run.core
    c = CONFIG.controller
    core.set_source(msg.SetpointSource.EXTERNAL)
    last = None
    for k in range(600):  # the stream: a straight line at 3 mm/s, locked on by the end
        p = np.array([0.002 + 0.003 * k * DT, 0.0])
        last = ext_setpoint(k, p, (0.003, 0.0))
        core.add_external(last, now=k * DT)
        run.tick()
    assert core.limiter.locked and core.holding == ""
    stop_k = run.k
    v0 = np.array(core.last.rho_dot)
    states = []
    for i in range(200):  # silence
        _, _, d = run.tick()
        age = (run.k - 1) * DT - (stop_k - 1) * DT
        states.append((age, d.held, core.holding, np.array(d.rho), np.array(d.rho_dot)))
    assert run.within_limits()
    for age, held, holding, rho, rho_dot in states:
        assert float(rho_dot @ v0) >= -1e-15  # never backwards
        if min(abs(age - c.external_extrapolate_s), abs(age - c.external_timeout_s)) < 1e-6:
            continue  # a tick on a boundary: either side is right
        if age < c.external_extrapolate_s:  # dead reckoning along the last setpoint
            assert not held
            np.testing.assert_allclose(rho, np.asarray(last.rho) + np.asarray(last.rho_dot) * age, atol=1e-12)
        elif age < c.external_timeout_s:  # late: braking, not yet reported
            assert held and holding == ""
        else:
            assert held and "silent" in holding
    assert np.allclose(states[-1][4], 0.0)  # at rest
    assert core.status_detail(now=run.k * DT)["holding"].startswith("external stream silent")
    # the stream comes back somewhere else: the hold ends and the limiter catches up within limits
    for k in range(600):
        core.add_external(ext_setpoint(10_000 + k, (-0.003, 0.002)), now=run.k * DT)
        run.tick()
    assert core.holding == "" and core.limiter.locked and run.within_limits()
    np.testing.assert_array_equal(core.last.rho, [-0.003, 0.002])


def test_switching_to_external_before_any_external_setpoint_holds_and_says_so():
    run = Run()
    core = run.core
    traj = PointToPoint(np.zeros(2), np.array([0.004, 0.0]), 1.5)
    for k in range(60):  # moving on the trajectory
        core.add_setpoint(traj_setpoint(k, traj))
        run.tick()
    v0 = np.array(core.last.rho_dot)
    assert np.hypot(*v0) > 1e-3
    core.set_source(msg.SetpointSource.EXTERNAL)
    for k in range(60, 260):
        core.add_setpoint(traj_setpoint(k, traj))
        _, _, d = run.tick()
        assert d.held and core.holding == "no external setpoint yet"
        assert float(d.rho_dot @ v0) >= -1e-15
    assert run.within_limits() and np.allclose(core.last.rho_dot, 0.0)


def test_a_stale_trajectory_is_held_without_jumping_back():
    """The old code held the stale setpoint's own position after extrapolating past it (a jump)."""
    run = Run()
    core = run.core
    traj = PointToPoint(np.zeros(2), np.array([0.005, 0.0]), 2.0)
    for k in range(100):  # up to mid-move, then the trajectory falls silent
        core.add_setpoint(traj_setpoint(k, traj))
        run.tick()
    for _ in range(int(CONFIG.controller.stale_s / DT) + 200):
        _, _, d = run.tick()
    assert run.within_limits(), run.worst
    assert d.held and core.holding.startswith("setpoint stale")
    assert core.last.rho[0] > 0.0025  # came to rest ahead, not back at the last setpoint's position


def test_command_extras_report_what_was_tracked():
    run = Run()
    run.core.add_setpoint(msg.Setpoint(seq=0, t=0.0, rho=(0.0, 0.0), rho_dot=(0.0, 0.0), rho_ddot=(0.0, 0.0)))
    run.tick()
    extras = run.core.command_extras()
    assert extras == {"desired": {"rho": (0.0, 0.0), "rho_dot": (0.0, 0.0), "rho_ddot": (0.0, 0.0)},
                      "source": msg.SetpointSource.TRAJECTORY, "locked": True, "held": False}
    detail = run.core.status_detail(now=0.0)
    assert set(detail) == {"source", "holding", "locked", "limited_ticks", "late_setpoint_ticks",
                           "late_setpoint_at", "external_age_s", "error_m"}
    run.tick(rho_m=(0.003, -0.004))  # 5 mm from where it is told to be
    detail = run.core.status_detail(now=0.0)
    d = run.core.last.rho
    assert detail["error_m"] == pytest.approx(math.hypot(d[0] - 0.003, d[1] + 0.004)) and detail["error_m"] > 0.004
    assert isinstance(detail["error_m"], float)
    assert ControllerCore(CONFIG, 0).status_detail(now=0.0)["error_m"] is None  # before the first command


def test_switch_time_config_slows_the_hand_over():
    slow = CONFIG.with_values(external={"switch_time_s": 3.0})
    ticks = []
    for config in (CONFIG, slow):
        run = Run(config)
        run.core.set_source(msg.SetpointSource.EXTERNAL)
        for k in range(1000):
            run.core.add_external(ext_setpoint(k, (0.002, 0.0)), now=k * DT)
            run.tick()
            if run.core.limiter.locked:
                break
        ticks.append(k)
    assert ticks[0] * DT < 1.5 and ticks[1] * DT == pytest.approx(3.0, abs=0.3)


def test_a_controller_restarted_mid_move_joins_the_trajectory_without_a_jump():
    """Restart: the first trajectory setpoint is adopted as is (the stateless law's behaviour)."""
    traj = PointToPoint(np.zeros(2), np.array([0.006, -0.003]), 3.0)
    law = ClarkeController(kp=CONFIG.controller.kp, tau_ff=CONFIG.controller.tau_ff)
    run = Run()
    run.k = 150  # mid-move, far from the configured start pose
    for _ in range(20):
        sp = traj_setpoint(run.k, traj)
        run.core.add_setpoint(sp)
        rho_m = np.asarray(sp.rho)
        u, _, d = run.tick(rho_m)
        np.testing.assert_array_equal(d.rho, sp.rho)
        np.testing.assert_array_equal(u, law.update(sp.rho, sp.rho_dot, rho_m))
    assert run.within_limits()


def test_before_any_setpoint_the_controller_holds_where_the_robot_is():
    run = Run()
    rho_m = np.array([0.002, 0.001])
    u, _, d = run.tick(rho_m)
    assert d.held and run.core.holding == "no setpoint yet"
    np.testing.assert_array_equal(d.rho, rho_m)
    np.testing.assert_allclose(u, rho_m, atol=1e-18)  # no error, no command jump


def test_an_external_source_selected_before_the_first_tick_is_still_rate_limited():
    run = Run()
    run.core.set_source(msg.SetpointSource.EXTERNAL)
    run.core.add_external(ext_setpoint(0, (0.006, 0.0)), now=0.0)
    for k in range(50):
        run.core.add_external(ext_setpoint(k, (0.006, 0.0)), now=k * DT)
        _, _, d = run.tick(np.zeros(2))
    assert run.within_limits() and not run.core.limiter.locked and d.rho[0] < 0.006


def test_a_preview_gives_every_tick_the_setpoint_of_its_own_message():
    """Setpoints that arrive five ticks at a time (one message and its ``preview``) give the same
    commands, to the bit, as one message per tick; the cache keeps whole previews."""
    traj = PointToPoint(np.zeros(2), np.array([0.004, -0.002]), 2.0)
    one, five = Run(), Run()
    rng = np.random.default_rng(7)
    for k in range(250):
        one.core.add_setpoint(traj_setpoint(k, traj))
        if k % 5 == 0:
            five.core.add_setpoint(msg.Setpoint.of_ticks([traj_setpoint(j, traj) for j in range(k, k + 5)]))
            assert five.core.ready(k + 4) and not five.core.ready(k + 5)
        rho_m = np.asarray(one.core.last.rho) + rng.uniform(-1e-4, 1e-4, 2)
        assert one.tick(rho_m)[:2] == five.tick(rho_m)[:2]
    assert five.core.newest.seq == 249
    big = ControllerCore(CONFIG, 0)
    rows = tuple((j * DT, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0) for j in range(1, msg.MAX_PREVIEW + 1))
    big.add_setpoint(msg.Setpoint(seq=0, t=0.0, preview=rows))
    big.add_setpoint(msg.Setpoint(seq=msg.MAX_PREVIEW + 1, t=(msg.MAX_PREVIEW + 1) * DT, preview=rows[:0]))
    assert all(big.ready(j) for j in range(msg.MAX_PREVIEW + 2))


def test_ticks_commanded_without_their_own_setpoint_are_counted():
    """Status ``late_setpoint_ticks``: the ticks served by extrapolating the newest setpoint because
    their own had not arrived; not the ticks before the first setpoint, nor a stale hold."""
    traj = PointToPoint(np.zeros(2), np.array([0.004, -0.002]), 2.0)
    run = Run()
    for _ in range(3):
        run.tick()  # no setpoint yet: held, not late
    run.core.add_setpoint(msg.Setpoint.of_ticks([traj_setpoint(j, traj) for j in range(3, 8)]))
    for _ in range(5):
        run.tick()  # ticks 3..7: their own
    assert run.core.status_detail(now=0.0)["late_setpoint_ticks"] == 0
    for _ in range(2):
        run.tick()  # ticks 8, 9: the newest (tick 7) extrapolated
    assert run.core.status_detail(now=0.0)["late_setpoint_ticks"] == 2
    assert run.core.status_detail(now=0.0)["late_setpoint_at"] == [8, 9]
    run.core.add_setpoint(msg.Setpoint.of_ticks([traj_setpoint(j, traj) for j in range(10, 15)]))
    for _ in range(5):
        run.tick()
    stale = int(CONFIG.controller.stale_s / DT) + 5
    for _ in range(stale):
        run.tick()
    detail = run.core.status_detail(now=0.0)
    assert run.core.holding.startswith("setpoint stale")
    assert detail["late_setpoint_ticks"] == 2 + int(CONFIG.controller.stale_s / DT)  # until stale, then a hold
    assert detail["late_setpoint_at"] == [8, 9] + list(range(15, 15 + LATE_SETPOINT_AT_KEPT - 2))  # the first ones
