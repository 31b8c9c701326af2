"""Core types passed between the parts of the runtime (docs/architecture.md).

Plain frozen dataclasses with numpy arrays. Glossary: M microphones,
P = M(M-1)/2 microphone pairs (i < j, lexicographic order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from adapters.clock import Utc

__all__ = [
    "AcousticState",
    "Action",
    "DirectionDetection",
    "Estimate",
    "Measurement",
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


@dataclass(frozen=True)
class DirectionDetection:
    """One source a multi-source direction front-end found in a window (array frame).

    Made by `gcs_plugin.acoustic.multi_source.MultiSourceFrontEnd.detect`.

    Attributes:
        u: (3,) float64 unit vector from the array's reference point towards the source,
            array frame.
        sigma_u_rad: 1-sigma direction error per axis of the tangent plane, rad (> 0).
        score: the detection score the source passed (peak-to-background ratio of its
            SRP-PHAT peak, dimensionless, >= the front-end's threshold).
        level_db: band level steered towards the source (delay-and-sum), dB SPL; NaN
            when not computed.
    """

    u: np.ndarray
    sigma_u_rad: float
    score: float
    level_db: float = float("nan")

    def __post_init__(self) -> None:
        u = np.asarray(self.u, dtype=np.float64).reshape(-1)
        if u.shape != (3,) or not np.all(np.isfinite(u)) or abs(np.linalg.norm(u) - 1) > 1e-6:
            raise ValueError(f"DirectionDetection: u = {self.u!r} is not a finite (3,) unit "
                             "vector")
        object.__setattr__(self, "u", u)
        for name in ("sigma_u_rad", "score", "level_db"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if not (np.isfinite(self.sigma_u_rad) and self.sigma_u_rad > 0):
            raise ValueError(f"DirectionDetection: sigma_u_rad = {self.sigma_u_rad} must be "
                             "finite and > 0")
        if not np.isfinite(self.score):
            raise ValueError(f"DirectionDetection: score = {self.score} is not finite")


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


@dataclass(frozen=True)
class Measurement:
    """What one array saw at one step, in the site frame: the input of the fusion tracker.

    Built from a pipeline step by `gcs_plugin.loop.measurement.measurement_from_step`; the
    uncertainties come from `gcs_plugin.acoustic.uncertainty` (calibrated on validation).

    Attributes:
        array_id: the array that heard it.
        t_k: step time, s on that array's stream clock.
        utc: t_k in UTC (the one clock every array shares).
        u: (3,) float64 unit vector from the array's origin towards the source, site ENU.
        origin: (3,) float64 the array's origin in the site frame, m.
        sigma_u_rad: 1-sigma direction error per axis of the 2-D tangent plane, rad (> 0).
        range_m: range from the array's origin, m; NaN when the localizer gave none.
        sigma_log_range: 1-sigma of ln(range), dimensionless; inf when there is no range.
        W: window length used, s. alpha: feature weight used.
        cues: the step's cues (ProbeCues or AcousticState: Q and C_clo are read).
        source_index: 0 for the step's dominant source (the localizer's estimate); 1, 2, ...
            for the further sources a multi-source front-end found in the same step
            (`gcs_plugin.loop.measurement.measurements_from_step`: bearings only).
        detection_score: the multi-source front-end's detection score of this bearing
            (peak over background, passed its detection test); NaN: not from a detection
            (the localizer's own direction), whose presence the step's cues decide.
    """

    array_id: str
    t_k: float
    utc: Utc
    u: np.ndarray
    origin: np.ndarray
    sigma_u_rad: float
    range_m: float
    sigma_log_range: float
    W: float
    alpha: float
    cues: ProbeCues | AcousticState
    source_index: int = 0
    detection_score: float = math.nan

    def __post_init__(self) -> None:
        if not self.array_id:
            raise ValueError("Measurement.array_id must be a non-empty string")
        si = self.source_index
        if isinstance(si, bool) or not isinstance(si, int | np.integer) or si < 0:
            raise ValueError(f"measurement of {self.array_id!r}: source_index = "
                             f"{self.source_index!r} must be an integer >= 0")
        object.__setattr__(self, "source_index", int(self.source_index))
        if not isinstance(self.utc, Utc):
            raise TypeError(f"Measurement.utc must be a Utc, got {self.utc!r}")
        u = np.asarray(self.u, dtype=np.float64).reshape(-1)
        if u.shape != (3,) or not np.all(np.isfinite(u)) or abs(np.linalg.norm(u) - 1) > 1e-6:
            raise ValueError(f"measurement of {self.array_id!r}: u = {self.u!r} is not a "
                             "finite (3,) unit vector")
        origin = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"measurement of {self.array_id!r}: origin = {self.origin!r} is "
                             "not a finite (3,) position")
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "origin", origin)
        for name in ("t_k", "sigma_u_rad", "range_m", "sigma_log_range", "W", "alpha"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if not np.isfinite(self.t_k):
            raise ValueError(f"measurement of {self.array_id!r}: t_k = {self.t_k} is not finite")
        if not (np.isfinite(self.sigma_u_rad) and self.sigma_u_rad > 0):
            raise ValueError(f"measurement of {self.array_id!r}: sigma_u_rad = "
                             f"{self.sigma_u_rad} must be finite and > 0")
        if np.isnan(self.range_m):
            if self.sigma_log_range != float("inf"):
                raise ValueError(f"measurement of {self.array_id!r}: no range (NaN) needs "
                                 f"sigma_log_range = inf, got {self.sigma_log_range}")
        elif not (np.isfinite(self.range_m) and self.range_m > 0):
            raise ValueError(f"measurement of {self.array_id!r}: range_m = {self.range_m} "
                             "must be > 0 (or NaN for none)")
        elif not self.sigma_log_range > 0:
            raise ValueError(f"measurement of {self.array_id!r}: sigma_log_range = "
                             f"{self.sigma_log_range} must be > 0 (inf: range not used)")
        if not self.W > 0:
            raise ValueError(f"measurement of {self.array_id!r}: W = {self.W} must be > 0")

    @property
    def has_range(self) -> bool:
        """Whether the range is usable (finite range and finite sigma_log_range)."""
        return bool(np.isfinite(self.range_m) and np.isfinite(self.sigma_log_range))

    @property
    def position(self) -> np.ndarray:
        """(3,) origin + range u, site m (NaN without range)."""
        return self.origin + self.range_m * self.u
