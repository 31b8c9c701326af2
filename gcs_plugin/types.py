"""Core types passed between the parts of the runtime (DESIGN section 4).

Plain frozen dataclasses with numpy arrays. Glossary: M microphones,
P = M(M-1)/2 microphone pairs (i < j, lexicographic order).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from adapters.clock import Utc

__all__ = [
    "AcousticState",
    "Action",
    "Estimate",
    "ProbeCues",
    "Track",
    "TrackStatus",
]


@dataclass(frozen=True)
class ProbeCues:
    """Label-free cues of one probe window (paper eqs. 1-7).

    Attributes:
        Q: peak-dominance quality in [0, 1] (eq. 5).
        D: TDOA drift between the probe halves in [0, 1] (eq. 6).
        C_clo: TDOA closure consistency in [0, 1] (eq. 7).
        tau: (P,) float64, tau_ij = t_j - t_i in seconds, pairs i < j lexicographic.
        q: (P,) float64, per-pair peak dominance in [0, 1].
    """

    Q: float
    D: float
    C_clo: float
    tau: np.ndarray
    q: np.ndarray


@dataclass(frozen=True)
class AcousticState:
    """The AACS state s_k = [Q_k, D_k, C_clo_k, xi_bar_{k-1}] in [0, 1]^4."""

    Q: float
    D: float
    C_clo: float
    xi_bar: float

    def as_vector(self) -> np.ndarray:
        """(4,) float32 [Q, D, C_clo, xi_bar]."""
        return np.array([self.Q, self.D, self.C_clo, self.xi_bar], dtype=np.float32)


@dataclass(frozen=True)
class Action:
    """A policy decision: window length W (seconds) and temporal feature weight alpha."""

    W: float
    alpha: float


@dataclass(frozen=True)
class Estimate:
    """One localization step.

    Attributes:
        t_k: target centre time, s on the array clock.
        W: window length used, s.
        alpha: feature weight used.
        p: (3,) float64 raw position estimate, ENU metres (NaN if not localized).
        t_out: output time t_k + W/2 + L_i, s.
        L_i: measured wall-clock compute of the whole step, s.
    """

    t_k: float
    W: float
    alpha: float
    p: np.ndarray
    t_out: float
    L_i: float


class TrackStatus(StrEnum):
    """Track lifecycle (see gcs_plugin.loop.tracker for the thresholds)."""

    TENTATIVE = "tentative"
    CONFIRMED = "confirmed"
    COASTING = "coasting"
    DELETED = "deleted"
    NONE = "none"


@dataclass(frozen=True)
class Track:
    """A Kalman track of one target.

    Attributes:
        track_id: stable integer id of the track within its array's pipeline.
        t: time of the state, s on the array clock.
        x: (6,) float64 state [x, y, z, vx, vy, vz], ENU m and m/s.
        P: (6, 6) float64 state covariance.
        xi: temporal consistency of the last update (eq. 8), in (0, 1].
        xi_bar: smoothed xi.
        status: lifecycle status.
        utc: UTC of `t` (the same instant on the one clock every sink uses); None only for
            the tracker's own output, before the pipeline places it on its stream's clock.
            Every cue sink needs it (tslc = floor(now - utc), the gimbal lead, ...) and
            refuses a track without it.
    """

    track_id: int
    t: float
    x: np.ndarray
    P: np.ndarray
    xi: float
    xi_bar: float
    status: TrackStatus
    utc: Utc | None = None

    def require_utc(self) -> Utc:
        """`utc`, or ValueError naming the track when it has none."""
        if self.utc is None:
            raise ValueError(f"track {self.track_id} at t={self.t:.3f} s has no UTC: place it "
                             "on its stream's clock (Pipeline, or Track(..., utc=...)) "
                             "before handing it to a cue sink")
        return self.utc
