"""The paired A/B tool (``python -m services.tools.bench.paired``): its arithmetic, and one short
real pair of the same checkout against itself (two real chains at once; nothing timed is checked)."""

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
                          "--pairs", "1", "--seconds", "2", "--segments", "2", "--n", "3"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "pair 1: chain A" in out.stdout and "median B/A" in out.stdout, out.stdout
