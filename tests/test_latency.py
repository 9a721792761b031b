"""The constant-memory latency histogram against numpy's exact percentiles."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from common.runtime.latency import LatencyHistogram


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 0.2, allow_nan=False), min_size=1, max_size=400), st.sampled_from([50, 90, 99]))
def test_percentiles_are_exact_to_one_bin(samples, q):
    h = LatencyHistogram(resolution_s=1e-5, range_s=0.1)
    for s in samples:
        h.add(s)
    x = np.sort(np.asarray(samples))
    exact = x[max(1, int(np.ceil(q / 100 * x.size))) - 1]  # the nearest-rank percentile
    got = h.percentile_s(q)
    assert h.n == len(samples) and h.max_s == x[-1]
    assert got <= x[-1]
    if exact < 0.1:  # within range: the upper edge of the sample's bin (or the max, if lower)
        assert exact - 1e-12 <= got <= exact + 1e-5 + 1e-12
    else:  # beyond the range: the last bin, at most the max
        assert got >= 0.1 - 1e-12


def test_summary_and_constant_memory():
    h = LatencyHistogram()
    assert np.isnan(h.percentile_s(50))
    size = len(h.counts)
    rng = np.random.default_rng(1)
    for s in rng.exponential(0.002, 200_000):
        h.add(float(s))
    h.add(-1.0)  # a clock step backwards counts as 0
    assert len(h.counts) == size and h.n == 200_001  # one count per bin, whatever the samples
    summary = h.summary_ms()
    assert summary["p50"] == pytest.approx(1e3 * 0.002 * np.log(2), rel=0.02)
    assert summary["p99"] == pytest.approx(1e3 * 0.002 * np.log(100), rel=0.02)
    assert summary["n"] == 200_001 and summary["max"] >= summary["p99"]
