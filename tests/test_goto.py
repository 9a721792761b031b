"""Tests for ``clarkeflow goto``'s pure parts (services.tools.goto): goal sets and the seq to use."""

import math
from pathlib import Path

import numpy as np
import pytest

from common.kinematics import bending
from common.wire import messages as msg
from common.wire.config import load_config
from services.tools.goto import current_goals, goal_rhos, parser

ROOT = Path(__file__).resolve().parents[1]
CONFIG = load_config(ROOT / "deploy" / "demo.toml").with_values(
    segments={"1": {"psi": [0.1, 1.9, 3.0, 4.4], "d": [0.008, 0.012, 0.009, 0.011]}})


def test_named_segments_go_to_phi_theta_with_their_own_layout_and_the_others_keep_their_goal():
    current = np.arange(8.0).reshape(4, 2) * 1e-3
    out = goal_rhos(CONFIG, current, [1, 3], [0.7], [1.2])
    for k in (1, 3):
        phi, theta = bending(out[k], CONFIG.layouts()[k].d_ref)
        assert phi == pytest.approx(0.7, rel=1e-12) and theta == pytest.approx(1.2, rel=1e-12)
    np.testing.assert_array_equal(out[[0, 2]], current[[0, 2]])
    per_segment = goal_rhos(CONFIG, current, [0, 2], [0.5, 1.0], [0.0, -math.pi / 2])
    np.testing.assert_allclose(per_segment[2], [0.0, -0.01], atol=1e-15)
    np.testing.assert_allclose(per_segment[0], [0.005, 0.0], atol=1e-15)


@pytest.mark.parametrize("segments, phi, theta, match", [([0, 1], [0.1, 0.2, 0.3], [0.0], "--phi has 3"),
                                                         ([7], [0.1], [0.0], "--segment 7")])
def test_bad_requests_are_refused(segments, phi, theta, match):
    with pytest.raises(ValueError, match=match):
        goal_rhos(CONFIG, np.zeros((4, 2)), segments, phi, theta)


def test_current_goals_and_the_next_seq():
    starts = np.array([s.start for s in CONFIG.segments])
    goals, newest = current_goals(CONFIG, {}, None)
    np.testing.assert_array_equal(goals, starts)
    assert newest == 0
    latched = {2: {k: (0.001 * k, 0.0) for k in range(4)}, 3: {0: (0.009, 0.0)}}  # set 3 incomplete
    goals, newest = current_goals(CONFIG, latched, None)
    np.testing.assert_allclose(goals[:, 0], [0.0, 0.001, 0.002, 0.003])
    assert newest == 3
    seg = msg.PlanSegment(start=(0.0, 0.0), goal=(0.004, 0.004), T_own=1.0)
    plan = msg.Plan(seq=7, t=0.0, t0=0.0, T=1.0, goal_seq=5, segments=(seg,) * 4)
    goals, newest = current_goals(CONFIG, latched, plan)
    np.testing.assert_allclose(goals, 0.004)
    assert newest == 7


def test_the_command_line():
    args = parser("goto").parse_args(["--phi", "0.5", "0.6", "--theta", "1", "--segment", "0", "--segment", "2"])
    assert args.phi == [0.5, 0.6] and args.theta == [1.0] and args.segment == [0, 2] and not args.stop
    assert parser("goto").parse_args(["--stop"]).stop
