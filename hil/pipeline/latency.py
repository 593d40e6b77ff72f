"""Processing-latency statistics of the pipeline [ms]: per health interval and over a whole run.

The latency of a sample is the monotonic time [ns] from the receipt of its completing frame to its
state record.  :func:`latency_stats` summarises a window of them (n, mean, p50, p99, max in ms);
:class:`LatencyTotal` keeps a whole run in constant memory, so a service that runs for weeks does not
grow.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["LATENCY_TOTAL_KEEP", "LatencyTotal", "latency_stats"]

#: Whole-run latency: n, mean and max over every sample; p50/p99 over the latest this many samples
#: (a fixed ring buffer, so a service that runs for weeks keeps constant memory: ~9 days at 12 s).
LATENCY_TOTAL_KEEP = 65536


def latency_stats(values_ns: Sequence[int]) -> dict[str, float]:
    """n, mean, p50, p99 and max [ms] of latencies given in ns (NaN statistics when there are none)."""
    if not values_ns:
        return {"n": 0, "mean": math.nan, "p50": math.nan, "p99": math.nan, "max": math.nan}
    a = np.asarray(values_ns, dtype=np.float64) * 1e-6
    p50, p99 = np.percentile(a, [50.0, 99.0])
    return {"n": int(a.size), "mean": float(a.mean()), "p50": float(p50), "p99": float(p99),
            "max": float(a.max())}


class LatencyTotal:
    """Whole-run latency statistics in constant memory: exact n, mean and max; p50/p99 over the
    latest :data:`LATENCY_TOTAL_KEEP` values (a ring buffer of ns)."""

    __slots__ = ("ring", "n", "sum_ns", "max_ns")

    def __init__(self) -> None:
        self.ring = np.zeros(LATENCY_TOTAL_KEEP, dtype=np.int64)
        self.n = 0
        self.sum_ns = 0
        self.max_ns = 0

    def add(self, lat_ns: int) -> None:
        """Count one latency [ns]."""
        self.ring[self.n % LATENCY_TOTAL_KEEP] = lat_ns
        self.n += 1
        self.sum_ns += lat_ns
        if lat_ns > self.max_ns:
            self.max_ns = lat_ns

    def stats(self) -> dict[str, float]:
        """n, mean, p50, p99 and max [ms] (the form of :func:`latency_stats`)."""
        if self.n == 0:
            return latency_stats(())
        kept = self.ring[:min(self.n, LATENCY_TOTAL_KEEP)].astype(np.float64) * 1e-6
        p50, p99 = np.percentile(kept, [50.0, 99.0])
        return {"n": self.n, "mean": self.sum_ns / self.n * 1e-6, "p50": float(p50), "p99": float(p99),
                "max": self.max_ns * 1e-6}
