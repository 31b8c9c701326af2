"""Fixed-size latency statistics: a log-spaced histogram (no list grows with run time).

`LatencyHistogram` keeps counts in `N_BINS` bins spaced by a factor `RATIO` from
`LOW_S` (1 us) up to ~`LOW_S * RATIO**N_BINS` (~100 s; later values land in the last
bin), plus the exact count and maximum. Percentiles are the upper edge of the bin that
holds the rank, so a reported p50/p99 is at most 2 % above the true value (never
below it). Memory: N_BINS ints per histogram, whatever the run's length.
"""

from __future__ import annotations

import math
from typing import Any

LOW_S = 1e-6
RATIO = 1.02
N_BINS = int(math.ceil(math.log(1e8) / math.log(RATIO)))  # 1 us .. 100 s: 931 bins
_LOG_RATIO = math.log(RATIO)


class LatencyHistogram:
    """Counts of non-negative durations (s) in fixed log-spaced bins."""

    def __init__(self) -> None:
        self.counts = [0] * N_BINS
        self.n = 0
        self.max_s = 0.0

    def add(self, value_s: float) -> None:
        """Count one duration (negative or NaN counts as 0)."""
        v = float(value_s) if value_s > 0 else 0.0
        i = 0 if v <= LOW_S else min(int(math.log(v / LOW_S) / _LOG_RATIO) + 1, N_BINS - 1)
        self.counts[i] += 1
        self.n += 1
        self.max_s = max(self.max_s, v)

    def merge(self, other: LatencyHistogram) -> None:
        """Add `other`'s counts to this one."""
        for i, c in enumerate(other.counts):
            self.counts[i] += c
        self.n += other.n
        self.max_s = max(self.max_s, other.max_s)

    def percentile_s(self, q: float) -> float | None:
        """The q-th percentile (0..100), s: upper edge of its bin (capped at max); None if
        empty."""
        if self.n == 0:
            return None
        rank = max(1, int(math.ceil(q / 100.0 * self.n)))
        seen = 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= rank:
                return min(LOW_S * RATIO ** i, self.max_s)
        return self.max_s

    def summary_ms(self) -> dict[str, Any]:
        """{"n", "p50", "p99", "max"} in ms (None when empty)."""
        if self.n == 0:
            return {"n": 0, "p50": None, "p99": None, "max": None}
        p50, p99 = self.percentile_s(50), self.percentile_s(99)
        return {"n": self.n, "p50": round(float(p50 or 0.0) * 1e3, 4),
                "p99": round(float(p99 or 0.0) * 1e3, 4), "max": round(self.max_s * 1e3, 4)}

    def to_json(self) -> dict[str, Any]:
        """Sparse form for another process: {"bins": {index: count}, "n", "max_s"}."""
        return {"bins": {str(i): c for i, c in enumerate(self.counts) if c},
                "n": self.n, "max_s": self.max_s}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> LatencyHistogram:
        h = cls()
        for k, c in d.get("bins", {}).items():
            i = int(k)
            if 0 <= i < N_BINS:
                h.counts[i] += int(c)
        h.n = int(d.get("n", sum(h.counts)))
        h.max_s = float(d.get("max_s", 0.0))
        return h
