"""Latency percentiles in constant memory and constant time per sample: a fixed-bin histogram.

A service that runs for hours cannot keep every sample (the sim's loop latency at 100 Hz is 360,000
samples an hour) nor sort them for every Status. :class:`LatencyHistogram` counts samples in bins of
``resolution_s`` (default 10 µs) up to ``range_s`` (default 0.1 s; longer ones land in the last
bin), keeps the exact maximum, and reads percentiles off the cumulative counts: a percentile is
the upper edge of its bin, never above the maximum, so it is exact to one bin width.
"""

from __future__ import annotations

import numpy as np


class LatencyHistogram:
    """Counts of latencies (s) since start; :meth:`summary_ms` gives p50, p99, max (ms) and n."""

    def __init__(self, resolution_s: float = 1e-5, range_s: float = 0.1) -> None:
        self.resolution_s = resolution_s
        self.counts = [0] * (int(round(range_s / resolution_s)) + 1)  # a list: no numpy call per sample
        self.n = 0
        self.max_s = 0.0

    def add(self, latency_s: float) -> None:
        """One sample (s; negative counts as 0)."""
        i = int(latency_s / self.resolution_s) if latency_s > 0 else 0
        self.counts[min(i, len(self.counts) - 1)] += 1
        self.n += 1
        if latency_s > self.max_s:
            self.max_s = latency_s

    def percentiles_s(self, qs: list[float]) -> list[float]:
        """The ``qs``-th percentiles (0-100, s): the upper edge of the bin that holds each, at most the max."""
        if not self.n:
            return [float("nan")] * len(qs)
        cumulative = np.cumsum(self.counts)
        ranks = [max(1, int(np.ceil(q / 100.0 * self.n))) for q in qs]
        return [min((int(i) + 1) * self.resolution_s, self.max_s) for i in np.searchsorted(cumulative, ranks)]

    def percentile_s(self, q: float) -> float:
        """The ``q``-th percentile (0-100, s); see :meth:`percentiles_s`."""
        return self.percentiles_s([q])[0]

    def summary_ms(self) -> dict:
        """``{"p50", "p99", "max", "n"}``, latencies in ms (rounded to 0.1 µs)."""
        p50, p99 = self.percentiles_s([50, 99])
        return {"p50": round(1e3 * p50, 4), "p99": round(1e3 * p99, 4), "max": round(1e3 * self.max_s, 4), "n": self.n}
