"""The sim's rate-limited resume after a hold (``services.sim.ResumeLimiter``), without processes."""

import numpy as np

from common.wire.config import load_config
from services.sim import ResumeLimiter
from tests.integration.harness import DEMO_CONFIG


def test_resume_respects_v_max_a_max_and_stays_on_manifold():
    config = load_config(DEMO_CONFIG)
    v_max, a_max, dt = config.limits.v_max, config.limits.a_max, config.sim.dt
    layout = config.segments[0].layout()
    held = layout.decode(np.array([0.0, 0.0]))
    rng = np.random.default_rng(71)
    lim = ResumeLimiter(v_max, a_max, dt)
    lim.start()
    applied, speed, steps = held, 0.0, 0
    while lim.active and steps < 10_000:
        # a moving, noisy target (what a restarted controller commands): 15 mm away, drifting
        target = layout.decode(np.array([0.015, 0.005]) + 2e-4 * rng.uniform(-1, 1, 2))
        nxt = np.array(lim.follow(applied, target))  # n floats
        step = float(np.max(np.abs(nxt - applied)))
        if lim.active:
            assert step <= v_max * dt * (1 + 1e-9), step
            assert step / dt - speed <= a_max * dt * (1 + 1e-9)
            speed = step / dt
        np.testing.assert_allclose(layout.encode(layout.decode(layout.encode(nxt))), layout.encode(nxt), atol=1e-15)
        assert abs(float(np.sum(nxt))) < 1e-12  # on the manifold: joints sum to zero
        applied, steps = nxt, steps + 1
    assert not lim.active and steps < 10_000
    np.testing.assert_allclose(applied, target)
    # the hand-over ends inside the catch radius: the final pass-through step is at most catch_m
    assert step <= lim.catch_m + v_max * dt
