"""Closed-loop check of the whole math chain in pure Python (no Zenoh), paper section VII.

One segment with the Table I parameters: n = 5, d = 0.01 m, l = 0.07 m, v_max = a_max = 0.01,
k_p = 10, dt = 10 ms, PT1 actuators with tau = 200 ms, uniform measurement noise of 0.1 mm. The
planner samples a goal (sec:sampling), the trajectory generator plans a heptic move on the manifold
(eq:trajectory_clarke, paper-mode limits), the controller with pre-compensation (tau_ff = tau)
acts on encoded noisy measurements (eq:forward), its output is decoded (eq:inverse) and drives
the PT1s.
"""

import math

import numpy as np
import pytest

from common.actuator import PT1, UniformNoise
from common.clarke import ON_MANIFOLD_TOL_M, JointLayout, residual
from common.control import ClarkeController
from common.sampling import is_feasible, sample_clarke
from common.trajectory import PlanMode, plan

N, D, L = 5, 0.01, 0.07
PHI_MAX, THETA_MAX = 2 * math.pi / 3, math.pi
V_MAX = A_MAX = 0.01
KP, DT, TAU = 10.0, 0.01, 0.2
NOISE_AMPLITUDE_M = 1e-4
SETTLE_S = 2.0


def run_closed_loop(seed, tau_ff, noise_amplitude, mode=PlanMode.PAPER):
    """Simulate one move; return times, desired and true Clarke coordinates, joints, goal."""
    rng = np.random.default_rng(seed)
    layout = JointLayout.symmetric(N, D)
    start, goal = sample_clarke(2, D, PHI_MAX, THETA_MAX, rng=rng)
    assert is_feasible(goal, D, PHI_MAX, THETA_MAX)
    t_sync, (traj,) = plan([start], [goal], [layout], V_MAX, A_MAX, mode=mode)
    actuators = PT1(TAU, DT, layout.decode(start))
    noise = UniformNoise(noise_amplitude, rng=rng)
    controller = ClarkeController(KP, tau_ff=tau_ff)
    steps = int(math.ceil((t_sync + SETTLE_S) / DT))
    desired, actual, joints = [], [], []
    for k in range(steps):
        rho_d, rho_dot_d, _ = traj.sample(k * DT)
        rho_m = layout.encode(noise.apply(actuators.x))
        command = layout.decode(controller.update(rho_d, rho_dot_d, rho_m))
        assert residual(command, layout) < ON_MANIFOLD_TOL_M  # always feasible
        x = actuators.step(command)
        desired.append(traj.sample((k + 1) * DT)[0])
        actual.append(layout.encode(x))
        joints.append(x)
    times = DT * np.arange(1, steps + 1)
    return times, np.array(desired), np.array(actual), np.array(joints), goal, layout, t_sync


@pytest.mark.parametrize("seed", [701, 702, 703])
def test_final_error_below_noise_level(seed):
    times, desired, actual, joints, goal, layout, t_sync = run_closed_loop(
        seed, tau_ff=TAU, noise_amplitude=NOISE_AMPLITUDE_M)
    assert t_sync > 1.0  # a real move, not a hold
    final_error = np.hypot(*(actual[-1] - goal))
    assert final_error < NOISE_AMPLITUDE_M
    # joint space: every joint within the noise amplitude of its goal value over the last 0.5 s
    settled = joints[times > t_sync + SETTLE_S - 0.5]
    assert np.abs(settled - layout.decode(goal)).max() < NOISE_AMPLITUDE_M
    # the executed joints stay on the manifold (equal PT1s of on-manifold commands)
    assert residual(joints, layout).max() < ON_MANIFOLD_TOL_M


def test_pre_compensation_tracks_better_than_plain_p():
    """Noise-free: with tau_ff = tau the tracking error during the move is several times smaller
    than with a plain P controller (tau_ff = 0), whose lag is about tau v/(1 + k_p)."""
    errors = {}
    for tau_ff in (0.0, TAU):
        times, desired, actual, _, _, _, t_sync = run_closed_loop(704, tau_ff, 0.0)
        moving = times <= t_sync
        errors[tau_ff] = np.hypot(*(actual[moving] - desired[moving]).T).max()
    assert errors[TAU] < errors[0.0] / 5
    assert errors[0.0] > 1e-5  # the plain P controller visibly lags


def test_tracking_error_with_noise_stays_small_in_exact_mode():
    """Exact-mode durations (faster) keep the noisy tracking error below the noise amplitude."""
    times, desired, actual, _, goal, _, t_sync = run_closed_loop(
        705, tau_ff=TAU, noise_amplitude=NOISE_AMPLITUDE_M, mode=PlanMode.EXACT)
    assert np.hypot(*(actual - desired).T).max() < NOISE_AMPLITUDE_M
    assert np.hypot(*(actual[-1] - goal)) < NOISE_AMPLITUDE_M


def test_state_steps_stay_within_the_fault_tests_sup():
    """The fault tests bound the actuator-state step by ``state_step_sup_m`` (derived in its
    docstring, for the demo's parameters, which are this file's): the pure chain stays below it over
    several moves, and noise-free it steps at most ``v_max dt`` (+ ``a_max dt^2``)."""
    from tests.integration.faults import CONFIG, STATE_STEP_SUP_M
    assert (CONFIG.sim.dt, CONFIG.sim.tau, CONFIG.sim.noise, CONFIG.controller.kp, CONFIG.limits.v_max) == \
        (DT, TAU, NOISE_AMPLITUDE_M, KP, V_MAX)
    assert {s.n for s in CONFIG.segments} == {N}
    steps = []
    for seed in range(710, 720):
        *_, joints, _, layout, _ = run_closed_loop(seed, tau_ff=TAU, noise_amplitude=NOISE_AMPLITUDE_M)
        steps.append(np.abs(np.diff(joints, axis=0)).max())
    assert max(steps) <= STATE_STEP_SUP_M, (max(steps), STATE_STEP_SUP_M)
    *_, quiet, _, _, _ = run_closed_loop(710, tau_ff=TAU, noise_amplitude=0.0)
    assert np.abs(np.diff(quiet, axis=0)).max() <= V_MAX * DT + A_MAX * DT ** 2
