"""Range calibration for drones of unknown loudness: the formula and its fit (numpy only).

A single compact array takes range at 10-20 m mostly from the received level, and
a drone type it never heard has an unknown source level: an offset of Delta dB in
level scales every range read from level by 10^(-Delta / 20). With the source
level uncertain, the estimate that errs least pulls that range towards the range
of the flights the localizer was fitted on, by a factor that grows with the level
uncertainty (for log-normal level error and range prior it is the posterior mean
of log r). In log range:

    log r' = w log r + (1 - w) log r0,   p' = p r' / r,  r = |p|,

with p a position (ENU m, array frame; the classical localizer applies the same
map to its range about the array centroid), r0 the geometric-mean range of the
training flights and w in [0, 1] (1: no change). The direction is kept. w is
fitted on a validation benchmark carved from the training flights, by default
`rooftop-val-levels` (the validation spans heard at source levels from -8 to
+8 dB of the drone's), never on a test benchmark. Used by
`gcs_plugin.acoustic.localizer.ClassicalLocalizer` (its calibration JSON) and by the
learned localizer's graph (`models.range_calibration`).

Glossary: K windows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

WEIGHT_GRID = tuple(round(0.05 * i, 2) for i in range(21))  # 0.00 .. 1.00
R_FLOOR_M = 1e-3


@dataclass(frozen=True)
class RangeCalibration:
    """log r' = weight log r + (1 - weight) log prior_range_m (see the module docstring).

    Attributes:
        weight: w in [0, 1]; 1 leaves positions unchanged.
        prior_range_m: r0, metres (> 0).
    """

    weight: float
    prior_range_m: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.weight <= 1.0:
            raise ValueError(f"weight must be in [0, 1], got {self.weight}")
        if not self.prior_range_m > 0.0:
            raise ValueError(f"prior_range_m must be > 0, got {self.prior_range_m}")

    def range_m(self, r: float) -> float:
        """A range r (m, > 0) -> the calibrated range r' (m)."""
        r = max(float(r), R_FLOOR_M)
        return float(np.exp(self.weight * np.log(r)
                            + (1.0 - self.weight) * np.log(self.prior_range_m)))

    def apply(self, p: np.ndarray) -> np.ndarray:
        """(..., 3) positions, m -> (..., 3) calibrated positions, m (float64)."""
        q = np.asarray(p, dtype=np.float64)
        r = np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), R_FLOOR_M)
        scale = np.exp((1.0 - self.weight) * (np.log(self.prior_range_m) - np.log(r)))
        return q * scale

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> RangeCalibration:
        """From `to_json_dict` output (extra keys ignored); ValueError naming what is wrong."""
        try:
            return cls(weight=float(d["weight"]), prior_range_m=float(d["prior_range_m"]))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"not a range calibration: {d!r} ({exc})") from exc

    def to_json_dict(self) -> dict[str, Any]:
        return asdict(self)


def prior_range(ranges_m: np.ndarray) -> float:
    """r0: the geometric mean of (K,) ranges, m (> 0). ValueError if empty or not positive."""
    r = np.asarray(ranges_m, dtype=np.float64)
    if r.size == 0 or not np.all(r > 0):
        raise ValueError(f"prior_range needs positive ranges, got {r.size} values "
                         f"(min {r.min() if r.size else 'n/a'})")
    return float(np.exp(np.mean(np.log(r))))


def fit_weight(conditions: Sequence[tuple[np.ndarray, np.ndarray]], prior_range_m: float,
               grid: Sequence[float] = WEIGHT_GRID) -> tuple[float, dict[float, float]]:
    """The grid weight with the lowest mean error, and the error (m) at every grid weight.

    Args:
        conditions: one (raw positions (K, 3) m, truth (K, 3) m) pair per evaluated
            condition (a window length and alpha); K may differ between conditions.
        prior_range_m: r0, m.
        grid: candidate weights in [0, 1].

    The objective is the mean over conditions of each condition's mean Euclidean error.
    Ties go to the larger weight (the smaller change).
    """
    if not conditions:
        raise ValueError("fit_weight needs at least one condition")
    for p, gt in conditions:
        if np.shape(p) != np.shape(gt) or np.shape(p)[-1:] != (3,) or len(p) == 0:
            raise ValueError(f"each condition needs predictions and truth of the same shape "
                             f"(K>0, 3), got {np.shape(p)} and {np.shape(gt)}")
    table: dict[float, float] = {}
    for w in grid:
        cal = RangeCalibration(float(w), prior_range_m)
        table[float(w)] = float(np.mean([np.linalg.norm(cal.apply(p) - np.asarray(gt), axis=-1)
                                         .mean() for p, gt in conditions]))
    best = min(sorted(table, reverse=True), key=lambda w: table[w])
    return best, table
