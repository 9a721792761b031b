"""The paired A/B tool (``python -m services.tools.bench.paired``): its arithmetic, and two short
real pairs of the same checkout against itself, one in each start order (two real chains at once;
nothing timed is checked)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from services.tools.bench.paired import chain_total, figures

ROOT = Path(__file__).resolve().parents[2]


def test_the_chain_total_counts_every_encoder_and_controller():
    by_role = {role: {"main": 0.1, "python": 0.0, "zenoh": 0.1, "total": 0.2}
               for role in ("sim", "encoder", "controller", "trajectory", "planner")}
    assert chain_total(by_role, 4) == pytest.approx(0.2 * (1 + 4 + 4 + 1))  # the planner is an observer
    f = figures({"by_role": by_role, "missed": 3, "ticks": 100, "ticks_per_s": 99.94}, 4)
    assert f["chain"] == pytest.approx(2.0) and f["missed"] == 3 and f["sim.main"] == 0.1 and f["ticks_per_s"] == 99.9
    assert "planner.main" not in f


@pytest.mark.integration
@pytest.mark.slow
def test_a_short_pair_of_one_checkout_runs_both_chains():
    out = subprocess.run([sys.executable, "-m", "services.tools.bench.paired", str(ROOT), str(ROOT),
                          "--pairs", "2", "--seconds", "2", "--segments", "2", "--n", "3"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "pair 1 (A first): chain A" in out.stdout and "pair 2 (B first): chain A" in out.stdout, out.stdout
    assert "median B/A" in out.stdout and "a first" in out.stdout and "b first" in out.stdout, out.stdout


def test_medians_over_all_pairs_and_per_start_order():
    from services.tools.bench.paired import medians
    ratios = [(0.95, False), (1.05, True), (0.97, False), (1.03, True)]
    assert medians(ratios) == pytest.approx({"all": 1.0, "a_first": 0.96, "b_first": 1.04})
    assert medians([(0.9, False)]) == {"all": 0.9, "a_first": 0.9}  # an order without pairs is left out
