"""Range from the ground (or roof) reflection: the direct x image cross terms of GCC-PHAT.

A drone heard by an array standing at height h above a flat hard surface arrives twice
at every microphone: along the direct path and along the path mirrored in the surface
(the image source, Lloyd's mirror). The delay between the two,

    Delta(r, theta) = |p' - m| - |p - m|  ~  2 h sin(theta) + 2 h^2 cos^2(theta) / r   (m),

with p' the source mirrored in the plane z = z_plane (h = -z_plane) and theta the elevation,
depends on range through the second term. Level says little about range when the drone's
loudness is unknown; this delay says a lot near the array (h = 1.5 m, r = 10 m: 6 samples
at 48 kHz per metre) and little far away (r = 90 m: 0.08 samples per metre), so it is
fused with the level range as a log-normal prior.

Method: averaged cross-spectra of every ordered pair (i, j), i != j, over Hann frames,
PHAT-whitened in a band, inverse-FFT'd with zero padding (upsampled lags). For a candidate
position p, the cross term "direct at mic i, image at mic j" peaks at lag
(|p' - m_j| - |p - m_i|) / c; the score s(p) is the mean of the 12 (for M = 4) correlations
at those lags (linearly interpolated). The search runs over range (log grid) and small
azimuth / elevation offsets around a given direction (the classical direction is good to
about 0.5 deg; the cross terms refine elevation, to which Delta is sensitive). The grid
maximum is the reflection fix; it is fused with a prior range (the level range) by
inverse variance in log range (`ReflectionRanger.fuse_profile`), the fix's variance from
the width of its peak and from the geometry, so that the fix decides near the array and
the prior far away or overhead. Autocorrelations (i = j) are not used: PHAT whitens an
auto-spectrum to a constant.

Speed of sound: the delays are read in seconds and turned into metres with c. The fix
alone is sensitive to it (one M300 rooftop-test session, 1 s windows every 3 s: median
relative range error 0.07 with the true c, 0.15-0.16 with c off by 1 m/s); the fused
estimate much less (rooftop-test, 1 s windows, `docs/experiments/reflection_eval.py`: mean
E 3.02 m with the true temperature, 3.03 / 3.04 m with it off by -1.7 / +1.7 degC).
Give the site's air temperature (`speed_of_sound`).

Glossary: M mics, P = M (M - 1) ordered pairs, G grid positions, L upsampled lags.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.fft as sfft

RANGE_GRID_M: tuple[float, float, int] = (1.5, 200.0, 300)
"""(lo, hi, n): the default log-spaced range grid of the search, m."""


def speed_of_sound(temp_c: float) -> float:
    """Speed of sound in air, m/s, at temp_c degC (331.3 sqrt(1 + T / 273.15))."""
    if not -60.0 <= temp_c <= 60.0:
        raise ValueError(f"air temperature must be in [-60, 60] degC, got {temp_c}")
    return 331.3 * math.sqrt(1.0 + temp_c / 273.15)


@dataclass(frozen=True)
class ReflectorSite:
    """What the reflection ranging needs to know about where the array stands.

    Attributes:
        plane_z_m: height of the reflecting plane in the array frame, m (negative: below
            the array; -1.5 = the array 1.5 m above the roof or ground).
        speed_of_sound_m_s: c at the site, m/s (`speed_of_sound(temp_c)`).
    """

    plane_z_m: float
    speed_of_sound_m_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.plane_z_m) and -100.0 < self.plane_z_m < 0.0):
            raise ValueError(f"plane_z_m must be below the array (in (-100, 0) m), "
                             f"got {self.plane_z_m}")
        if not 300.0 <= self.speed_of_sound_m_s <= 380.0:
            raise ValueError(f"speed_of_sound_m_s must be in [300, 380] m/s, "
                             f"got {self.speed_of_sound_m_s}")


@dataclass(frozen=True)
class ReflectionFusion:
    """How a reflection fix is weighed against the prior range (fitted on validation,
    `models.train_classical`).

    Attributes:
        width_scale: log-range std of the fix per unit of its peak's half width in ln r.
        delay_sigma_m: path-difference error, m, turned into a log-range std through the
            geometry (0: off).
        min_peak_score: a fix whose score is below this is not used (the prior alone
            decides): on rooftop-val-levels at W = 0.23 s the correct fixes (within 10 %)
            had a median score of 0.054, the wrong ones 0.012. 0: off.
    """

    width_scale: float
    delay_sigma_m: float = 0.0
    min_peak_score: float = 0.0

    def __post_init__(self) -> None:
        if not (self.width_scale > 0 and self.delay_sigma_m >= 0 and self.min_peak_score >= 0):
            raise ValueError(f"need width_scale > 0, delay_sigma_m >= 0, min_peak_score >= 0, "
                             f"got {self.width_scale}, {self.delay_sigma_m}, "
                             f"{self.min_peak_score}")


@dataclass(frozen=True)
class RangeProfile:
    """Cross-term scores on the search grid.

    Attributes:
        positions: (D, R, 3) m, D direction offsets x R ranges.
        scores: (D, R) mean cross-term correlation.
    """

    positions: np.ndarray
    scores: np.ndarray


@dataclass(frozen=True)
class ReflectionFix:
    """One fused estimate.

    Attributes:
        position: (3,) m, array frame.
        range_m: |position|, m.
        score: s at the chosen position (mean PHAT correlation of the cross terms).
        peak_score: the largest s on the grid.
        fix_range_m: where the reflection alone puts it (the grid maximum), m.
        fix_weight: weight of the fix's log range against the prior's, in [0, 1].
    """

    position: np.ndarray
    range_m: float
    score: float
    peak_score: float
    fix_range_m: float
    fix_weight: float


class ReflectionRanger:
    """Direct x image cross-term search around a given direction.

    Args:
        mic_positions: (M, 3) m, array frame.
        fs: sample rate, Hz.
        site: reflecting plane and speed of sound.
        band_hz: PHAT band, Hz (the drone's broadband noise carries the delay).
        frame: STFT frame, samples (Hann, hop frame / 2; a shorter window is one frame).
        upsample: lag upsampling factor of the inverse FFT.
        ranges_m: (lo, hi, n) log-spaced range grid, m.
        el_half_deg, el_step_deg, az_half_deg, az_step_deg: direction offsets searched, deg.

    `profile` correlates the M(M-1) ordered pairs in blocks whose buffers take at most
    `BLOCK_BYTES` and sums their cross-terms block by block: memory O(M F K + G M + block),
    never the P x frame*upsample correlations of all pairs at once (time stays O(P)).
    """

    BLOCK_BYTES = 16 << 20

    def __init__(self, mic_positions: np.ndarray, fs: int, site: ReflectorSite,
                 band_hz: tuple[float, float] = (400.0, 6000.0), frame: int = 4096,
                 upsample: int = 8, ranges_m: tuple[float, float, int] = RANGE_GRID_M,
                 el_half_deg: float = 1.5, el_step_deg: float = 0.1,
                 az_half_deg: float = 0.0, az_step_deg: float = 0.25) -> None:
        self.mics = np.asarray(mic_positions, dtype=np.float64)
        if self.mics.ndim != 2 or self.mics.shape[1] != 3 or self.mics.shape[0] < 2:
            raise ValueError(f"mic_positions must have shape (M>=2, 3), got {self.mics.shape}")
        self.centre = self.mics.mean(axis=0)
        self.fs = int(fs)
        self.site = site
        lo, hi = band_hz
        if not 0 < lo < hi <= self.fs / 2:
            raise ValueError(f"band_hz must satisfy 0 < lo < hi <= fs/2, got {band_hz}")
        if frame < 64 or upsample < 1:
            raise ValueError(f"need frame >= 64 and upsample >= 1, got {frame}, {upsample}")
        self.frame, self.upsample = int(frame), int(upsample)
        r_lo, r_hi, n_r = ranges_m
        if not (0 < r_lo < r_hi and n_r >= 2):
            raise ValueError(f"ranges_m must be (lo > 0, hi > lo, n >= 2), got {ranges_m}")
        self.ranges = np.geomspace(r_lo, r_hi, int(n_r))
        self.el_offsets = np.radians(_offsets(el_half_deg, el_step_deg))
        self.az_offsets = np.radians(_offsets(az_half_deg, az_step_deg))
        f = np.fft.rfftfreq(self.frame, 1.0 / self.fs)
        band = np.flatnonzero((f >= lo) & (f <= hi))
        self._band = slice(int(band[0]), int(band[-1]) + 1)  # contiguous: a view, no copy
        self._window = np.hanning(self.frame).astype(np.float32)
        m = self.mics.shape[0]
        pairs = [(i, j) for i in range(m) for j in range(m) if i != j]
        self._pi = np.array([i for i, _ in pairs])
        self._pj = np.array([j for _, j in pairs])
        n_lag = self.frame * self.upsample
        self._lag_mask = n_lag - 1 if n_lag & (n_lag - 1) == 0 else None  # k & mask = k % n
        self._centre_to_mic = self.centre[None, :] - self.mics  # (M, 3)
        image_centre = self.centre.copy()
        image_centre[2] = 2.0 * site.plane_z_m - image_centre[2]
        self._image_to_mic = image_centre[None, :] - self.mics  # (M, 3)

    def _spectra(self, window: np.ndarray) -> np.ndarray:
        """window (M, N) -> (M, F, K_band) complex64 Hann-windowed STFT frames, in band
        (float32 throughout: the audio is float32; scipy.fft, one thread)."""
        x = np.asarray(window)
        if x.ndim != 2 or x.shape[0] != self.mics.shape[0]:
            raise ValueError(f"window must have shape (M={self.mics.shape[0]}, N), "
                             f"got {x.shape}")
        x = x.astype(np.float32, copy=False)
        n = x.shape[1]
        if n >= self.frame:
            fr = np.lib.stride_tricks.sliding_window_view(x, self.frame, axis=1)
            fr = fr[:, ::self.frame // 2] * self._window
        else:
            fr = (x * np.hanning(n).astype(np.float32))[:, None, :]
        X = sfft.rfft(fr, n=self.frame, axis=-1, workers=1, overwrite_x=True)
        return X[..., self._band]

    def _blocks(self, X: np.ndarray) -> list[slice]:
        """Slices of the P ordered pairs, each block's buffers at most BLOCK_BYTES."""
        per_pair = 16 * (2 * X.shape[1] * X.shape[2] + self.frame // 2 + 1) \
            + 8 * self.frame * self.upsample
        b = max(1, self.BLOCK_BYTES // per_pair)
        return [slice(p0, p0 + b) for p0 in range(0, len(self._pi), b)]

    def _pair_correlations(self, X: np.ndarray, sl: slice) -> np.ndarray:
        """Spectra (M, F, K_band) -> (B, L) PHAT correlations of the pairs in `sl`."""
        pi, pj = self._pi[sl], self._pj[sl]
        # frame-averaged cross-spectra of the block's pairs; the 1 / F of the average
        # cancels in the PHAT normalisation below
        S = np.einsum("pfk,pfk->pk", X[pi].conj(), X[pj])
        S *= self.upsample / (np.abs(S) + 1e-30)
        full = np.zeros((S.shape[0], self.frame // 2 + 1), dtype=np.complex64)
        full[:, self._band] = S
        return sfft.irfft(full, n=self.frame * self.upsample, axis=-1, workers=1,
                          overwrite_x=True)

    def correlations(self, window: np.ndarray) -> np.ndarray:
        """window (M, N) -> (P, L) PHAT correlations; lag k is k / (fs * upsample) s
        (circular: negative lags at the end). Row p is x_j against x_i for the p-th
        ordered pair (i, j): it peaks at t_j - t_i. (P L floats: `profile` never holds
        them all; this is for callers that reuse them, such as the survey.)"""
        X = self._spectra(window)
        return np.concatenate([self._pair_correlations(X, sl) for sl in self._blocks(X)])

    def candidates(self, direction: np.ndarray) -> np.ndarray:
        """(3,) unit vector -> (G, 3) grid positions, m: ranges (from the array centroid)
        x azimuth x elevation offsets around it."""
        U = self._directions(direction)
        return (self.centre + U[:, None, :] * self.ranges[None, :, None]).reshape(-1, 3)

    def _directions(self, direction: np.ndarray) -> np.ndarray:
        """(3,) vector -> (D, 3) unit vectors of the offsets searched around it (azimuth
        major, then elevation: the order of `candidates`)."""
        u = np.asarray(direction, dtype=np.float64)
        u = u / max(float(np.linalg.norm(u)), 1e-12)
        az0, el0 = math.atan2(u[1], u[0]), math.asin(max(-1.0, min(1.0, u[2])))
        A, E = np.meshgrid(az0 + self.az_offsets, el0 + self.el_offsets, indexing="ij")
        return np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)],
                        axis=-1).reshape(-1, 3)

    def _grid_path_lags(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Directions (D, 3) -> direct and image paths (G, M), lag units, of the candidates
        centre + u r (G = D x R, the order of `candidates`), without forming the (G, M, 3)
        differences: |c + u r - m|^2 = r^2 + 2 r u.(c - m) + |c - m|^2 (|u| = 1), and the
        image of c + u r is c' + u' r (c' the mirrored centroid, u' = u with -u_z)."""
        scale = self.fs * self.upsample / self.site.speed_of_sound_m_s
        r = self.ranges[None, :, None]  # (1, R, 1)
        Ui = U * np.array([1.0, 1.0, -1.0])

        def paths(dirs: np.ndarray, to_mic: np.ndarray) -> np.ndarray:
            proj = dirs @ to_mic.T  # (D, M)
            sq = (r + 2.0 * proj[:, None, :]) * r + (to_mic * to_mic).sum(axis=1)
            return (np.sqrt(np.maximum(sq, 0.0)) * scale).reshape(-1, to_mic.shape[0])

        return paths(U, self._centre_to_mic), paths(Ui, self._image_to_mic)

    def _path_lags(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G, 3) positions -> direct (G, M) and image (G, M) paths in lag units."""
        scale = self.fs * self.upsample / self.site.speed_of_sound_m_s
        img = positions.copy()
        img[:, 2] = 2.0 * self.site.plane_z_m - img[:, 2]
        d = np.linalg.norm(positions[:, None, :] - self.mics[None], axis=2) * scale
        e = np.linalg.norm(img[:, None, :] - self.mics[None], axis=2) * scale
        return d, e

    def _pair_values(self, cc: np.ndarray, d: np.ndarray, e: np.ndarray,
                     sl: slice) -> np.ndarray:
        """(B, L) correlations of the pairs in `sl`, paths (G, M) -> (G, B) cross-terms."""
        lag = e[:, self._pj[sl]] - d[:, self._pi[sl]]  # G, B
        k0f = np.floor(lag)
        frac = lag - k0f
        k0 = k0f.astype(np.intp)
        n_lag = cc.shape[1]
        k1 = k0 + 1
        if self._lag_mask is not None and n_lag == self.frame * self.upsample:
            k0 &= self._lag_mask  # circular lag index: & (n - 1) = mod n for a power of two
            k1 &= self._lag_mask
        else:
            k0 %= n_lag
            k1 %= n_lag
        rows = np.arange(cc.shape[0]) * n_lag  # flat row offsets: one 1-D take per end
        k0 += rows
        k1 += rows
        flat = cc.reshape(-1)
        v0 = flat.take(k0)
        v1 = flat.take(k1)
        v1 -= v0
        out = v1 * frac  # float64 from here: the sums over pairs do not depend on blocking
        out += v0
        return out

    def scores(self, cc: np.ndarray, positions: np.ndarray) -> np.ndarray:
        """(P, L) correlations, (G, 3) positions -> (G,) mean cross-term correlation."""
        return self._pair_values(cc, *self._path_lags(positions), slice(None)).mean(axis=1)

    def delay_slope(self, position: np.ndarray) -> float:
        """|d Delta / d r| at a position (3,): metres of direct-vs-image path difference
        (at the array centroid) per metre of range along the ray from the centroid."""
        v = np.asarray(position, dtype=np.float64) - self.centre
        r = float(np.linalg.norm(v))
        u = v / max(r, 1e-12)
        dz = self.centre[2] - self.site.plane_z_m  # height of the centroid above the plane
        r1, r2 = r * 0.995, r * 1.005

        def delta(rr: float) -> float:
            p = rr * u
            return math.hypot(math.hypot(p[0], p[1]), p[2] + 2 * dz) - rr

        return abs(delta(r2) - delta(r1)) / (r2 - r1)

    def profile(self, window: np.ndarray, direction: np.ndarray) -> RangeProfile:
        """The cross-term scores of a window (M, N) on the grid around `direction` (3,)."""
        U = self._directions(direction)
        n_r = len(self.ranges)
        P = (self.centre + U[:, None, :] * self.ranges[None, :, None]).reshape(-1, 3)
        X = self._spectra(window)
        d, e = self._grid_path_lags(U)
        total = np.zeros(len(P))
        for sl in self._blocks(X):  # pair blocks: memory O(M + block), not O(P L)
            total += self._pair_values(self._pair_correlations(X, sl), d, e, sl).sum(axis=1)
        grid = (total / len(self._pi)).reshape(-1, n_r)
        return RangeProfile(positions=P.reshape(-1, n_r, 3), scores=grid)

    def fuse(self, window: np.ndarray, direction: np.ndarray, r_prior: float,
             sigma_logr: float, fusion: ReflectionFusion) -> ReflectionFix:
        """The reflection fix of a window (M, N) around `direction` (3,), fused with a prior
        range r_prior (m, log std sigma_logr) as `fuse_profile` does."""
        return self.fuse_profile(self.profile(window, direction), r_prior, sigma_logr, fusion)

    def fuse_profile(self, prof: RangeProfile, r_prior: float, sigma_logr: float,
                     fusion: ReflectionFusion) -> ReflectionFix:
        """Fuse a profile with a prior range.

        1. The range profile: the best s over the direction offsets at each grid range;
           the reflection fix is its maximum.
        2. The fix's log-range std, the root sum of squares of (a) fusion.width_scale times
           the half width, in ln r, of the profile's peak at half height above the
           profile's median, and (b) fusion.delay_sigma_m / (r |d Delta / d r|) (the
           geometry: far away, or overhead, the path difference hardly changes with range).
        3. ln r = inverse-variance mean of the fix's and the prior's (r_prior m, log std
           sigma_logr); the prior alone when the fix scores below fusion.min_peak_score.
        4. The direction: the best-scoring offset at the grid range nearest that r.
        """
        if not (r_prior > 0 and sigma_logr > 0):
            raise ValueError(f"need r_prior > 0 and sigma_logr > 0, got {r_prior}, "
                             f"{sigma_logr}")
        grid, n_r = prof.scores, prof.scores.shape[1]
        profile = grid.max(axis=0)
        k = int(np.argmax(profile))
        half = 0.5 * (profile[k] + float(np.median(profile)))
        lo = k
        while lo > 0 and profile[lo - 1] >= half:
            lo -= 1
        hi = k
        while hi < n_r - 1 and profile[hi + 1] >= half:
            hi += 1
        log_r = np.log(self.ranges)
        step = log_r[1] - log_r[0]
        sig_fix = fusion.width_scale * 0.5 * (log_r[hi] - log_r[lo] + step)
        if fusion.delay_sigma_m > 0:
            p_fix = prof.positions[int(np.argmax(grid[:, k])), k]
            slope = self.delay_slope(p_fix)
            sig_fix = math.hypot(sig_fix, fusion.delay_sigma_m
                                 / max(float(self.ranges[k]) * slope, 1e-12))
        w = sigma_logr ** 2 / (sigma_logr ** 2 + sig_fix ** 2)
        if profile[k] < fusion.min_peak_score:
            w = 0.0
        r = math.exp(w * log_r[k] + (1 - w) * math.log(r_prior))
        i_r = int(np.argmin(np.abs(log_r - math.log(r))))
        i_dir = int(np.argmax(grid[:, i_r]))
        u = prof.positions[i_dir, i_r] - self.centre
        pos = self.centre + u / np.linalg.norm(u) * r
        return ReflectionFix(position=pos, range_m=r, score=float(grid[i_dir, i_r]),
                             peak_score=float(profile[k]), fix_range_m=float(self.ranges[k]),
                             fix_weight=w)


def site_from_scene(scene: dict[str, Any]) -> ReflectorSite | None:
    """The reflector site a simulated session records (`meta.toml [scene.scene_params]`:
    ground_z_m, temp_c; what a site survey and a thermometer would give), or None when the
    session records no reflecting plane (a recorded session, or the anechoic scene)."""
    params = scene.get("scene_params", {}) if isinstance(scene, dict) else {}
    z, t = params.get("ground_z_m"), params.get("temp_c")
    if z is None or t is None or float(params.get("reflection_coeff", 0.0)) <= 0.0:
        return None
    return ReflectorSite(plane_z_m=float(z), speed_of_sound_m_s=speed_of_sound(float(t)))


def _offsets(half: float, step: float) -> np.ndarray:
    if half < 0 or step <= 0:
        raise ValueError(f"need half-width >= 0 and step > 0 (deg), got {half}, {step}")
    n = int(round(half / step))
    return np.arange(-n, n + 1) * step
