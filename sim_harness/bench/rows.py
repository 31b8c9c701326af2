"""One figure of `cuas bench`: the row every suite returns (the table is cuas.bench)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class BenchRow:
    """One figure.

    Attributes:
        suite: area (e.g. "sim", "aacs").
        name: what was measured.
        value: the figure.
        unit: its unit (e.g. "ms", "x realtime").
        baseline_name: what it is compared against ("" if none).
        baseline_value: the baseline measured in the same run (NaN if none).
        goal: the goal in words (e.g. "< 0.3 ms").
        met: whether the goal holds (None when there is no goal).
    """

    suite: str
    name: str
    value: float
    unit: str
    baseline_name: str = ""
    baseline_value: float = float("nan")
    goal: str = ""
    met: bool | None = None

    @property
    def ratio(self) -> float:
        """baseline / value for times (higher is better for the candidate)."""
        if self.baseline_value != self.baseline_value or self.value == 0:
            return float("nan")
        return self.baseline_value / self.value
