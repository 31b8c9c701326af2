"""Constant-velocity Kalman track of one target per array, with lifecycle and presence gate.

State x = [x, y, z, vx, vy, vz] (ENU m, m/s); F = [[I, dt I], [0, I]], H = [I 0],
R = sigma_r^2 I, Q = white-acceleration (continuous) with spectral density q
((m/s^2)^2 ... per Hz): Q = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]].

Temporal consistency (paper eq. 8), computed from the innovation *before* the
correction: nu = p_hat - H x_pred, S = H P_pred H^T + R, xi = exp(-0.5 nu^T S^-1 nu),
xi_bar = beta_xi xi_bar + (1 - beta_xi) xi.

Lifecycle (one step = one call of `Tracker.step`):

- none: no track. A step with an estimate whose cues pass the presence gate starts
  a tentative track at p_hat (zero velocity, velocity std `init_vel_std`); its
  xi_bar starts at `xi_bar_init` (0.5: no evidence either way).
- A *hit* is a step with an estimate that (a) passes the presence gate
  Q >= `q_min` and C_clo >= `c_min`, and (b) falls inside the validation gate
  nu^T S^-1 nu <= `gate_d2` (chi-square, 3 dof, 99.9 %). A hit is corrected into
  the filter. Anything else (no estimate, a gap, incoherent cues, an outlier) is a
  *miss*: predict only. xi is still computed for an outlier (and so falls);
  on a step without estimate xi and xi_bar keep their last values.
- tentative -> confirmed after `n_confirm` consecutive hits with xi_bar >= `xi_min`
  after the update. This is the presence gate of the issue: the cues must say a
  coherent source is there (Q, C_clo) and the estimates must be temporally
  consistent (xi_bar), for n_confirm consecutive steps, so ambient noise (low Q,
  random directions) does not produce a cue.
- tentative -> deleted after `max_tentative_misses` consecutive misses.
- confirmed -> coasting on a miss; coasting -> confirmed on a hit;
  coasting -> deleted after `max_coast` consecutive misses.
- deleted is reported on the step it happens; the next step starts from none.
  Track ids count up from 1 per Tracker.

When there is no track, `xi_bar` is 0 (no temporal consistency evidence).

Defaults: q_min 0.3, c_min 0.7, xi_min 0.5, n_confirm 3 (0.3 s at 10 Hz),
max_tentative_misses 2, max_coast 10 (1 s), gate_d2 16.27. Why these: on simulated
mmaud-rig sessions (probe of 0.1 s), a 60 s `rooftop` session without drone gave
Q median 0.10 (p90 0.16, every step < 0.3) and C_clo median 0.05 (99 % of steps < 0.7),
while rooftop flights (Mavic2, Avata; 10-40 s) gave Q median 0.47-0.71 (p10 0.32-0.62)
and C_clo median 0.98 (p10 >= 0.96): C_clo separates the two by far, Q adds a margin.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import KalmanFilter

from gcs_plugin.types import ProbeCues, Track, TrackStatus


def make_cv_filter(dt: float, q: float, sigma_r: float) -> KalmanFilter:
    """A complete 3D constant-velocity filter (dim_x 6, dim_z 3).

    Args:
        dt: step, s. q: white-acceleration spectral density, (m/s^2)^2 s.
        sigma_r: measurement std per axis, m.

    Returns:
        filterpy KalmanFilter with F, H, Q, R set; x = 0, P = I (set by the caller on init).
    """
    if dt <= 0 or q < 0 or sigma_r <= 0:
        raise ValueError(f"need dt > 0, q >= 0, sigma_r > 0; got {dt}, {q}, {sigma_r}")
    kf = KalmanFilter(dim_x=6, dim_z=3)
    eye = np.eye(3)
    kf.F = np.block([[eye, dt * eye], [np.zeros((3, 3)), eye]])
    kf.H = np.hstack([eye, np.zeros((3, 3))])
    kf.R = sigma_r ** 2 * eye
    kf.Q = q * np.block([[dt ** 3 / 3 * eye, dt ** 2 / 2 * eye], [dt ** 2 / 2 * eye, dt * eye]])
    kf.x = np.zeros((6, 1))
    kf.P = np.eye(6)
    return kf


class Tracker:
    """Single-target CV Kalman tracker with lifecycle; see the module docstring.

    Args:
        dt: step, s (the decision grid). q: white-acceleration density. sigma_r: m.
        beta_xi: smoothing of xi (eq. 8).
        q_min, c_min: presence gate on Q and C_clo.
        xi_min: xi_bar needed to confirm.
        n_confirm: consecutive hits to confirm.
        max_tentative_misses, max_coast: consecutive misses before deletion.
        gate_d2: validation gate on nu^T S^-1 nu.
        init_vel_std: initial velocity std, m/s. xi_bar_init: xi_bar of a new track.
    """

    def __init__(self, dt: float = 0.1, q: float = 1.0, sigma_r: float = 0.5,
                 beta_xi: float = 0.8, q_min: float = 0.3, c_min: float = 0.7,
                 xi_min: float = 0.5, n_confirm: int = 3, max_tentative_misses: int = 2,
                 max_coast: int = 10, gate_d2: float = 16.27, init_vel_std: float = 10.0,
                 xi_bar_init: float = 0.5) -> None:
        if not 0.0 <= beta_xi < 1.0:
            raise ValueError(f"beta_xi must be in [0, 1), got {beta_xi}")
        if n_confirm < 1 or max_coast < 1 or max_tentative_misses < 1:
            raise ValueError("n_confirm, max_coast, max_tentative_misses must be >= 1")
        self.dt, self.q, self.sigma_r = float(dt), float(q), float(sigma_r)
        make_cv_filter(self.dt, self.q, self.sigma_r)  # validates
        self.beta_xi = float(beta_xi)
        self.q_min, self.c_min, self.xi_min = float(q_min), float(c_min), float(xi_min)
        self.n_confirm = int(n_confirm)
        self.max_tentative_misses = int(max_tentative_misses)
        self.max_coast = int(max_coast)
        self.gate_d2 = float(gate_d2)
        self.init_vel_std = float(init_vel_std)
        self.xi_bar_init = float(xi_bar_init)
        self._next_id = 1
        self.reset()

    def reset(self) -> None:
        """Drop any track (new stream); ids keep counting."""
        self._kf: KalmanFilter | None = None
        self._status = TrackStatus.NONE
        self._id = 0
        self._xi = float("nan")
        self._xi_bar = 0.0
        self._hits = 0
        self._misses = 0
        self.last_d2 = float("nan")

    @property
    def xi_bar(self) -> float:
        """xi_bar after the last step (the xi_bar_{k-1} of the next state); 0 without track."""
        return self._xi_bar

    @property
    def status(self) -> TrackStatus:
        return self._status

    def presence(self, cues: ProbeCues | None) -> bool:
        """Whether the cues say a coherent source is there (Q >= q_min and C_clo >= c_min)."""
        return cues is not None and self.q_min <= cues.Q and cues.C_clo >= self.c_min

    def _start(self, t: float, p: np.ndarray) -> None:
        kf = make_cv_filter(self.dt, self.q, self.sigma_r)
        kf.x = np.concatenate([p, np.zeros(3)]).reshape(6, 1)
        kf.P = np.diag([self.sigma_r ** 2] * 3 + [self.init_vel_std ** 2] * 3)
        self._kf = kf
        self._id = self._next_id
        self._next_id += 1
        self._status = TrackStatus.TENTATIVE
        self._xi = float("nan")
        self._xi_bar = self.xi_bar_init
        self._hits = 1
        self._misses = 0

    def _snapshot(self, t: float) -> Track:
        if self._kf is None:
            return Track(track_id=0, t=t, x=np.full(6, np.nan), P=np.full((6, 6), np.nan),
                         xi=self._xi, xi_bar=self._xi_bar, status=self._status)
        return Track(track_id=self._id, t=t, x=self._kf.x[:, 0].copy(), P=self._kf.P.copy(),
                     xi=self._xi, xi_bar=self._xi_bar, status=self._status)

    def step(self, t: float, p_hat: np.ndarray | None, cues: ProbeCues | None) -> Track:
        """Advance one decision step.

        Args:
            t: step time, s (t_k).
            p_hat: (3,) raw estimate, ENU m; None for a missed step (gap, not localized).
            cues: the probe cues of the step (presence gate); None counts as no presence.

        Returns:
            The track after this step (status none with NaN state when there is none).
        """
        p = None
        if p_hat is not None:
            p = np.asarray(p_hat, dtype=np.float64).reshape(3)
            if not np.all(np.isfinite(p)):
                p = None
        if self._status == TrackStatus.DELETED:
            self.reset()
        present = self.presence(cues)
        if self._kf is None:
            if p is not None and present:
                self._start(t, p)
            return self._snapshot(t)
        kf = self._kf
        kf.predict()
        hit = False
        if p is not None:
            nu = p - (kf.H @ kf.x)[:, 0]
            S = kf.H @ kf.P @ kf.H.T + kf.R
            d2 = float(nu @ np.linalg.solve(S, nu))
            self.last_d2 = d2
            self._xi = math.exp(-0.5 * d2)
            self._xi_bar = self.beta_xi * self._xi_bar + (1.0 - self.beta_xi) * self._xi
            if present and d2 <= self.gate_d2:
                kf.update(p)
                hit = True
        self._lifecycle(hit)
        return self._snapshot(t)

    def next_status(self, status: TrackStatus, hits: int, misses: int, hit: bool,
                    xi_bar: float, xi_min: float | None = None
                    ) -> tuple[TrackStatus, int, int]:
        """The lifecycle rule, one step: (status, consecutive hits, consecutive misses) and
        whether this step was a hit -> the new (status, hits, misses). A tentative track is
        confirmed after `n_confirm` hits with xi_bar >= xi_min (default `self.xi_min`) and
        deleted after `max_tentative_misses` misses; a confirmed track coasts on a miss; a
        coasting one is confirmed again on a hit and deleted after `max_coast` misses. The
        site's FusionTracker applies the same rule per scan."""
        xi_min = self.xi_min if xi_min is None else xi_min
        hits, misses = (hits + 1, 0) if hit else (0, misses + 1)
        if status == TrackStatus.TENTATIVE:
            if hit and hits >= self.n_confirm and xi_bar >= xi_min:
                status = TrackStatus.CONFIRMED
            elif misses >= self.max_tentative_misses:
                status = TrackStatus.DELETED
        elif status == TrackStatus.CONFIRMED:
            if not hit:
                status = TrackStatus.COASTING
        elif status == TrackStatus.COASTING:
            if hit:
                status = TrackStatus.CONFIRMED
            elif misses >= self.max_coast:
                status = TrackStatus.DELETED
        return status, hits, misses

    def _lifecycle(self, hit: bool) -> None:
        status, self._hits, self._misses = self.next_status(
            self._status, self._hits, self._misses, hit, self._xi_bar)
        if status == TrackStatus.DELETED:
            self._delete()
        else:
            self._status = status

    def _delete(self) -> None:
        self._status = TrackStatus.DELETED
