"""tracks.csv: one row per step, the file `cuas replay` and `cuas run --tracks-csv` both write.

Columns (TRACKS_HEADER, in this order; later additions are appended after them):

    t_k, W, alpha             step centre (s, stream time), window used (s), feature weight
    Q, D, C_clo, xi_bar       probe cues and the smoothed temporal consistency
    x_hat, y_hat, z_hat       raw estimate, array frame m (`nan` when not localized)
    x, y, z, vx, vy, vz       tracked state, m and m/s (`nan` while there is no track)
    t_out, L_i                output time t_k + W/2 + L_i (s, stream time), compute (s)
    status                    none | tentative | confirmed | coasting | deleted
    x_gt, y_gt, z_gt          truth at t_k (empty without truth: live, real recordings)
    x_cue, y_cue, z_cue       the emitted cue: the confirmed track predicted with its
                              velocity from its time to t_out, m (`nan` when not confirmed)
    utc_k, utc_out            t_k and t_out in UTC, RFC 3339 with microseconds

`TracksCsvWriter` writes row by row (live: flushed after every row, so the file
can be read while the runner runs); `write_tracks_csv` writes a list of steps.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from gcs_plugin.loop.pipeline import StepResult
from gcs_plugin.types import TrackStatus

__all__ = ["TRACKS_HEADER", "TracksCsvWriter", "cue_position", "cue_positions",
           "emitted_positions", "tracks_row", "write_tracks_csv"]

TRACKS_HEADER = ["t_k", "W", "alpha", "Q", "D", "C_clo", "xi_bar", "x_hat", "y_hat", "z_hat",
                 "x", "y", "z", "vx", "vy", "vz", "t_out", "L_i", "status", "x_gt", "y_gt",
                 "z_gt", "x_cue", "y_cue", "z_cue", "utc_k", "utc_out"]


def _fmt(v: float) -> str:
    return "nan" if not np.isfinite(v) else f"{v:.6g}"


def emitted_positions(track_x: np.ndarray, track_t: np.ndarray, t_out: np.ndarray
                      ) -> np.ndarray:
    """(K, 3) cue positions, m: the track states (K, 6) [x, y, z, vx, vy, vz] (m, m/s) at
    track_t (K,) predicted with their velocity to t_out (K,), s (NaN rows stay NaN).

    The one definition of "the cue as emitted": tracks.csv's x_cue..z_cue and the
    cue metrics (sim_harness.eval.metrics) both use it.
    """
    x = np.asarray(track_x, dtype=np.float64)
    tt = np.asarray(track_t, dtype=np.float64)
    to = np.asarray(t_out, dtype=np.float64)
    K = x.shape[0]
    if x.shape != (K, 6) or tt.shape != (K,) or to.shape != (K,):
        raise ValueError(f"track_x must be (K, 6) and track_t, t_out (K,), got {x.shape}, "
                         f"{tt.shape}, {to.shape}")
    return x[:, :3] + x[:, 3:6] * (to - tt)[:, None]


def cue_positions(steps: list[StepResult]) -> np.ndarray:
    """(K, 3) the cue as emitted at each step, m: the confirmed track predicted with its
    velocity from its time to the step's t_out; NaN rows where no track is confirmed."""
    if not steps:
        return np.zeros((0, 3))
    x = np.array([s.track.x for s in steps], dtype=np.float64).reshape(-1, 6)
    cue = emitted_positions(x, np.array([s.track.t for s in steps], dtype=np.float64),
                            np.array([s.estimate.t_out for s in steps], dtype=np.float64))
    confirmed = np.array([s.track.status == TrackStatus.CONFIRMED for s in steps], dtype=bool)
    cue[~confirmed] = np.nan
    return cue


def cue_position(step: StepResult) -> np.ndarray:
    """(3,) the cue as emitted at one step (`cue_positions` of that step alone)."""
    return cue_positions([step])[0]


def tracks_row(step: StepResult, truth: np.ndarray | None = None) -> list[str]:
    """The row of one step; truth (3,) at t_k or None."""
    e, tr = step.estimate, step.track
    gt = ["", "", ""] if truth is None else [f"{v:.6g}" for v in truth]
    cue = cue_position(step)
    return [f"{step.t_k:.6f}", f"{e.W:.6g}", f"{e.alpha:.6g}", f"{step.cues.Q:.6g}",
            f"{step.cues.D:.6g}", f"{step.cues.C_clo:.6g}", f"{tr.xi_bar:.6g}",
            *[_fmt(v) for v in e.p], *[_fmt(v) for v in tr.x],
            f"{e.t_out:.6f}", f"{e.L_i:.6g}", tr.status.value, *gt,
            *[_fmt(v) for v in cue], step.utc_k.isoformat(6), step.utc_out.isoformat(6)]


class TracksCsvWriter:
    """Appends rows to a tracks.csv (header written on open; parent directories created).

    Args:
        path: the file (truncated if it exists).
        flush_each_row: flush after every row (live logs).
    """

    def __init__(self, path: str | Path, flush_each_row: bool = False) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: Any = open(self.path, "w", newline="")  # noqa: SIM115 - closed in close()
        self._w = csv.writer(self._fh)
        self._w.writerow(TRACKS_HEADER)
        self._flush = flush_each_row
        self.rows = 0

    def write(self, step: StepResult, truth: np.ndarray | None = None) -> None:
        """One step's row (truth (3,) at t_k or None)."""
        if self._fh is None:
            raise ValueError(f"{self.path}: tracks.csv already closed")
        self._w.writerow(tracks_row(step, truth))
        self.rows += 1
        if self._flush:
            self._fh.flush()

    def close(self) -> None:
        """Flush and close. Idempotent."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def write_tracks_csv(path: str | Path, steps: list[StepResult],
                     truth: np.ndarray | None) -> Path:
    """Write steps as tracks.csv; truth (K, 3) at the steps' t_k, or None."""
    w = TracksCsvWriter(path)
    try:
        for k, s in enumerate(steps):
            w.write(s, None if truth is None else truth[k])
    finally:
        w.close()
    return Path(path)
