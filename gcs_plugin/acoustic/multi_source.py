"""Several sources in one window: SRP-PHAT over a direction grid, strongest first.

Glossary: M microphones, P = M(M-1)/2 pairs (i < j, lexicographic), N samples of the
window, F rfft bins in the analysis band, G grid directions, K lags of the feasible window.

The learned and classical localizers give one position per window (the loudest drone).
`MultiSourceFrontEnd.detect(window)` gives every source it can tell apart, each a unit
vector (array frame) with a sigma, a detection score and the band level towards it:

1. One rfft per channel (zero-padded to nfft >= N + K); per pair the PHAT cross-spectrum
   C_ij(f) = conj(X_i) X_j / |X_i X_j| on the band bins only (`band_hz`, default 200-8000
   Hz: the drones' harmonics, above most wind noise). Each band bin then carries the phase
   of the source that dominates it; drones with different rotor harmonics own different
   bins.
2. GCC per pair: g_ij(l) = irfft(C_ij) normalised so that one coherent source owning every
   band bin peaks at 1. SRP(u) = mean over pairs of g_ij(tau_ij(u)),
   tau_ij(u) = -(m_j - m_i) . u / c, by linear interpolation of the GCCs at the grid's
   delays (the band stops at fs/6, so the GCC is three times oversampled).
3. Grid: a Fibonacci sphere of `n_grid` directions (default 20000: 1.4 deg spacing),
   elevation >= `min_elevation_deg` (default 0: the drone is above the array plane; this
   drops the ground-reflection image, which is below it, and a planar array's mirror).
4. Peak refinement: Newton steps on the band-limited SRP itself (value, gradient and
   Hessian in closed form from C_ij, exact, no grid quantisation) in the tangent plane of
   the peak, at most `refine_steps`, each at most one grid spacing.
5. Detection score (the test that decides the number of sources): the SRP peak over the
   background, score = SRP(u_peak) / (std_bg / sqrt(P)), std_bg the RMS of the pairs'
   GCCs over the lags no source can make (|l| > K, the whole rest of the correlation):
   a peak-to-background ratio in noise sigmas. A source is kept when score >=
   `threshold` (10) and, for the second and later sources, score >= `relative_threshold`
   (0.4) times the strongest source's score: what the suppression leaves of a loud source
   (sidelobes of the 4-mic SRP, 40-57 deg away, score 8-16 next to its 30-60) fails the
   second test.
6. Suppression: the band bins whose phase agrees with the found source (mean over pairs
   of Re(C_ij(f) e^{j 2 pi f tau_ij(u)}) >= `mask_coherence`) are removed from every
   pair's C_ij, the GCCs recomputed, and the search repeated, at most `max_sources` times.
   A candidate within `min_separation_deg` of a kept source, or whose elevation mirror
   (u_z -> -u_z) is, is a leftover of that source (its sidelobe or its reflection) and
   ends the search.
7. sigma_u = clip(SIGMA_U_K / score, SIGMA_U_MIN, SIGMA_U_MAX) rad per source.
   level_db: the band level of the delay-and-sum beam towards the source over the bins
   the source owns, dB SPL (needs `full_scale_pa`; NaN without).

Chosen and measured on validation sessions only (0.5 s windows every 0.5 s, defaults),
`python -m sim_harness.eval.multi_source_eval data_cache/rooftop-val-pair/*/` and the same
on `data_cache/rooftop-val/*/` (the six one-drone sessions):

- the thresholds: with the test at score >= 3, the further detections that matched no drone
  were SRP sidelobes of the loud one 40-57 deg away (score 8-16, 0.2-0.4 of the strongest)
  and, for a drone near the horizon, its ground image just below it at the grid's floor;
  score >= 10 with the 0.4 ratio kept 51 of the 64 true second drones (1 s steps) and 1 of
  466 false further detections on the one-drone sessions.
- rooftop-val-pair (2 sessions, 142 steps): per-drone direction error median 0.30 / 0.69
  deg (Mavic2 + Mavic3), 0.48 / 0.28 deg (Phantom4 + Mavic2); pooled median 0.38, P90 1.32
  deg; when the drones are >= 15 deg apart median 0.50, P90 1.39 deg; detect 100 / 88 %
  and 91 / 63 % (the second pair is < 15 deg apart in a good part of its span);
  4 detections matched to no drone (0.028 per step).
- extra-source false-alarm rate on the one-drone sessions: 0.9 % of the steps (4 of 468)
  have a second detection; direction error median 0.53, P90 1.68 deg.
- sigma_u: SIGMA_U_K chosen so that the RMS of err / (sqrt(2) sigma_u) is near 1: 0.73
  (rooftop-val-pair), 1.01 (the one-drone sessions).
- cost: 30-70 ms per call on a 0.5 s window of the 4-mic mmaud-rig on the shared 2-core
  development machine (the evaluation prints its mean; up to 130 ms while other jobs ran);
  most of it the per-pair irfft of each suppression round and the grid interpolation.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft as sfft

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.aacs import pair_indices
from gcs_plugin.types import DirectionDetection

__all__ = ["DEFAULT_RELATIVE_THRESHOLD", "DEFAULT_THRESHOLD", "DOMINANT_SEPARATION_DEG",
           "MultiSourceFrontEnd",
           "angle_deg", "fibonacci_directions"]

P_REF = 20e-6  # Pa, reference pressure of dB SPL
DEFAULT_BAND_HZ = (200.0, 8000.0)
DEFAULT_THRESHOLD = 10.0
"""Peak-to-background score a source must reach (step 5 of the module docstring)."""
DEFAULT_RELATIVE_THRESHOLD = 0.4
"""Score a further source must reach as a fraction of the strongest one's (step 5)."""
DOMINANT_SEPARATION_DEG = 8.0
"""A detection within this angle of the localizer's direction is the dominant source
(`gcs_plugin.loop.measurement.measurements_from_step`, which gives it the localizer's range)."""
SIGMA_U_K = 0.4
SIGMA_U_MIN = math.radians(0.5)
SIGMA_U_MAX = math.radians(20.0)


def fibonacci_directions(n: int, min_elevation_deg: float = -90.0) -> np.ndarray:
    """(G, 3) float64 unit vectors of an n-point Fibonacci sphere with elevation >= the
    limit (deg); G <= n."""
    if n < 10:
        raise ValueError(f"a direction grid needs at least 10 points, got {n}")
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    u = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return u[z >= math.sin(math.radians(min_elevation_deg)) - 1e-12]


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two (3,) vectors, deg."""
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    c = float(np.dot(a, b)) / max(na * nb, 1e-300)
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


class MultiSourceFrontEnd:
    """Finds up to `max_sources` sources in a window (module docstring).

    Args:
        geometry: the array (mic positions, fs).
        max_sources: most sources per window (>= 1).
        threshold: detection score a source needs (peak-to-background, noise sigmas).
        relative_threshold: the fraction of the strongest source's score a further
            source needs.
        band_hz: (lo, hi) analysis band, Hz (hi <= fs/2).
        n_grid: points of the full Fibonacci sphere the grid is cut from.
        min_elevation_deg: lowest elevation searched, deg (array frame).
        min_separation_deg: a candidate this close to a kept source (or to its elevation
            mirror) is that source's leftover.
        mask_coherence: phase agreement above which a band bin belongs to a found source.
        refine_steps: Newton steps per peak.
        full_scale_pa: pascals at digital full scale (for level_db); None: level NaN.
        c: speed of sound, m/s.
    """

    def __init__(self, geometry: ArrayGeometry, max_sources: int = 3,
                 threshold: float = DEFAULT_THRESHOLD,
                 relative_threshold: float = DEFAULT_RELATIVE_THRESHOLD,
                 band_hz: tuple[float, float] = DEFAULT_BAND_HZ, n_grid: int = 20000,
                 min_elevation_deg: float = 0.0, min_separation_deg: float = 8.0,
                 mask_coherence: float = 0.5, refine_steps: int = 6,
                 full_scale_pa: float | None = None,
                 c: float = 343.0) -> None:
        pos = np.asarray(geometry.mic_positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 3:
            raise ValueError(f"mic_positions must have shape (M>=3, 3), got {pos.shape}")
        if max_sources < 1:
            raise ValueError(f"max_sources must be >= 1, got {max_sources}")
        lo, hi = band_hz
        if not 0 < lo < hi <= geometry.fs / 2:
            raise ValueError(f"band {band_hz} Hz must satisfy 0 < lo < hi <= fs/2 = "
                             f"{geometry.fs / 2}")
        if not threshold > 0:
            raise ValueError(f"threshold must be > 0, got {threshold}")
        if full_scale_pa is not None and not full_scale_pa > 0:
            raise ValueError(f"full_scale_pa must be positive, got {full_scale_pa}")
        self.geometry = geometry
        self.fs = int(geometry.fs)
        self.n_mics = pos.shape[0]
        self.c = float(c)
        self.max_sources = int(max_sources)
        self.threshold = float(threshold)
        self.relative_threshold = float(relative_threshold)
        self.band_hz = (float(lo), float(hi))
        self.min_elevation_deg = float(min_elevation_deg)
        self.min_separation_deg = float(min_separation_deg)
        self.mask_coherence = float(mask_coherence)
        self.refine_steps = int(refine_steps)
        self.full_scale_pa = None if full_scale_pa is None else float(full_scale_pa)
        pairs = pair_indices(self.n_mics)
        self._pi = np.array([i for i, _ in pairs])
        self._pj = np.array([j for _, j in pairs])
        self._d = pos[self._pj] - pos[self._pi]  # (P, 3) m
        self._pos = pos - pos.mean(axis=0)
        self.planar = bool(np.linalg.svd(self._pos, compute_uv=False)[-1] < 1e-3)
        self.max_lag = int(math.ceil(np.linalg.norm(self._d, axis=1).max() / self.c
                                     * self.fs)) + 2
        self.grid = fibonacci_directions(n_grid, self.min_elevation_deg)  # (G, 3)
        self.grid_step_rad = math.sqrt(4 * math.pi / n_grid)
        # grid delays in samples, as fractional indices into the lag window [-K, K]
        lag = -(self.grid @ self._d.T) / self.c * self.fs + self.max_lag  # (G, P)
        self._i0 = np.floor(lag).astype(np.int64)
        self._w1 = lag - self._i0
        self._rows = np.arange(len(pairs)) * (2 * self.max_lag + 1)

    # -- spectra ------------------------------------------------------------------------
    def _spectra(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """x (M, N) -> X (M, F) band rfft bins, C (P, F) PHAT cross-spectra, f (F,) Hz,
        nfft."""
        n = x.shape[1]
        nfft = sfft.next_fast_len(n + self.max_lag + 2, real=True)
        X = sfft.rfft(x, nfft, axis=-1)
        f = np.arange(X.shape[1]) * (self.fs / nfft)
        band = np.flatnonzero((f >= self.band_hz[0]) & (f < self.band_hz[1]))
        X, f = X[:, band], f[band]
        cross = np.conj(X[self._pi]) * X[self._pj]
        C = cross / (np.abs(cross) + 1e-30)
        return X, C, f, nfft

    def _gcc(self, C: np.ndarray, band0: int, nfft: int, n_band: int
             ) -> tuple[np.ndarray, np.ndarray]:
        """C (P, F) masked cross-spectra -> (P, 2K+1) GCC at lags -K..K and (P,) the RMS of
        the GCC at the lags no source can make."""
        full = np.zeros((C.shape[0], nfft // 2 + 1), dtype=np.complex128)
        full[:, band0:band0 + C.shape[1]] = C
        g = sfft.irfft(full, nfft, axis=-1) * (nfft / (2.0 * n_band))
        K = self.max_lag
        seg = np.concatenate([g[:, -K:], g[:, :K + 1]], axis=1)
        rest = g[:, K + 1:nfft - K]
        bg = np.sqrt(np.mean(rest * rest, axis=1)) if rest.shape[1] else np.ones(len(g))
        return seg, bg

    def _srp_grid(self, seg: np.ndarray) -> np.ndarray:
        """(P, 2K+1) GCC -> (G,) SRP of every grid direction (linear interpolation)."""
        flat = seg.reshape(-1)
        idx = self._i0 + self._rows
        v = flat[idx] * (1.0 - self._w1) + flat[idx + 1] * self._w1
        return v.mean(axis=1)

    def _srp_exact(self, C: np.ndarray, f: np.ndarray, u: np.ndarray, n_band: int
                   ) -> tuple[float, np.ndarray, np.ndarray]:
        """Band-limited SRP at u: value, gradient (3,) and Hessian (3, 3) in u."""
        tau = -(self._d @ u) / self.c  # (P,) s
        w = 2j * math.pi * f  # (F,)
        e = C * np.exp(w[None, :] * tau[:, None])  # (P, F)
        scale = 1.0 / n_band
        g0 = e.real.sum(axis=1) * scale
        g1 = (e * w).real.sum(axis=1) * scale  # d g / d tau
        g2 = (e * w * w).real.sum(axis=1) * scale
        dt = -self._d / self.c  # (P, 3) d tau / d u
        P = len(g0)
        val = float(g0.mean())
        grad = (g1[:, None] * dt).sum(axis=0) / P
        hess = np.einsum("p,pi,pj->ij", g2, dt, dt) / P
        return val, grad, hess

    def _refine(self, C: np.ndarray, f: np.ndarray, u: np.ndarray, n_band: int
                ) -> tuple[np.ndarray, float]:
        """Newton steps on the sphere from grid peak u -> (refined u, SRP there)."""
        best_u, best_v = u, self._srp_exact(C, f, u, n_band)[0]
        for _ in range(self.refine_steps):
            v, g, H = self._srp_exact(C, f, u, n_band)
            a = np.array([0.0, 0.0, 1.0]) if abs(u[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
            e1 = np.cross(u, a)
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(u, e1)
            B = np.stack([e1, e2], axis=1)  # (3, 2)
            g2 = B.T @ g
            H2 = B.T @ H @ B - float(u @ g) * np.eye(2)
            lam = 1e-3 * max(float(np.abs(H2).max()), 1e-12)
            try:
                step = np.linalg.solve(-H2 + lam * np.eye(2), g2)
            except np.linalg.LinAlgError:
                break
            if not np.all(np.isfinite(step)) or float(step @ g2) <= 0:
                step = g2 / max(float(np.abs(H2).max()), 1e-12)
            n = float(np.linalg.norm(step))
            if n > self.grid_step_rad:
                step *= self.grid_step_rad / n
            un = u + B @ step
            un /= np.linalg.norm(un)
            zmin = math.sin(math.radians(self.min_elevation_deg))
            if un[2] < zmin:
                un[2] = zmin
                un[:2] *= math.sqrt(max(0.0, 1 - zmin * zmin)) / max(np.hypot(*un[:2]), 1e-12)
            vn = self._srp_exact(C, f, un, n_band)[0]
            halvings = 0
            while vn < v and halvings < 6:  # backtrack: Newton overshot the main lobe
                step *= 0.5
                un = u + B @ step
                un /= np.linalg.norm(un)
                vn = self._srp_exact(C, f, un, n_band)[0]
                halvings += 1
            if vn < v:
                break
            u = un
            if vn > best_v:
                best_u, best_v = un, vn
            if n < 1e-5:
                break
        return best_u, best_v

    def _level(self, X: np.ndarray, f: np.ndarray, u: np.ndarray, owned: np.ndarray,
               nfft: int, n: int) -> float:
        if self.full_scale_pa is None or not owned.any():
            return math.nan
        delay = -(self._pos @ u) / self.c  # (M,) arrival time of each mic, s
        steer = np.exp(2j * math.pi * f[None, owned] * delay[:, None])
        beam = (X[:, owned] * steer).mean(axis=0)
        p2 = 2.0 * float(np.vdot(beam, beam).real) / nfft / n * self.full_scale_pa ** 2
        return 10.0 * math.log10(p2 / P_REF ** 2 + 1e-30)

    # -- public -------------------------------------------------------------------------
    def detect(self, window: np.ndarray) -> tuple[DirectionDetection, ...]:
        """window (M, N) full-scale units -> the sources found, strongest first (maybe none).
        """
        x = np.asarray(window, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] != self.n_mics:
            raise ValueError(f"window must have shape (M={self.n_mics}, N), got {x.shape}")
        if x.shape[1] < 4 * self.max_lag:
            raise ValueError(f"window of {x.shape[1]} samples too short for max lag "
                             f"{self.max_lag}")
        n = x.shape[1]
        X, C, f, nfft = self._spectra(x)
        if C.shape[1] == 0:
            return ()
        band0 = int(round(f[0] * nfft / self.fs))
        n_band = C.shape[1]
        alive = np.ones(n_band, dtype=bool)
        P = C.shape[0]
        found: list[DirectionDetection] = []
        for _ in range(self.max_sources):
            Cm = C * alive
            seg, bg = self._gcc(Cm, band0, nfft, n_band)
            srp = self._srp_grid(seg)
            u0 = self.grid[int(np.argmax(srp))]
            u, val = self._refine(Cm, f, u0, n_band)
            noise = float(np.sqrt(np.mean(bg * bg))) / math.sqrt(P)
            score = val / max(noise, 1e-12)
            if score < self.threshold or (
                    found and score < self.relative_threshold * found[0].score):
                break
            mirror = u * np.array([1.0, 1.0, -1.0])
            if any(min(angle_deg(u, d.u), angle_deg(mirror, d.u)) < self.min_separation_deg
                   for d in found):
                break
            tau = -(self._d @ u) / self.c
            coh = (Cm * np.exp(2j * math.pi * f[None, :] * tau[:, None])).real.mean(axis=0)
            owned = alive & (coh >= self.mask_coherence)
            sigma = min(max(SIGMA_U_K / score, SIGMA_U_MIN), SIGMA_U_MAX)
            found.append(DirectionDetection(u=u, sigma_u_rad=sigma, score=score,
                                            level_db=self._level(X, f, u, owned, nfft, n)))
            alive &= ~owned
            if not alive.any():
                break
        return tuple(found)
