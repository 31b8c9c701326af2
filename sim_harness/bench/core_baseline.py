"""The hot path as it was before the second performance pass: the bench's same-run baseline.

`cuas bench --suite core` (sim_harness.bench.core) times these against the current code in
the same run (calls interleaved), so each speed-up is a ratio at one load on one machine.
Verbatim copies, renamed, of the classes at commit 7b10077:

- `BaselineAcousticStateExtractor`: gcs_plugin.acoustic.aacs.AcousticStateExtractor
  (a subclass of the current one only so that a Pipeline takes it: every method is the copy);
- `BaselineReflectionRanger`: gcs_plugin.acoustic.reflection_ranging.ReflectionRanger (same);
- `BaselineClassicalLocalizer`: gcs_plugin.acoustic.localizer.ClassicalLocalizer with those
  two inside (its localize() copied; the rest is the current class).

tests/gcs_plugin/test_integration_aacs_perf.py checks the current code gives their results
(to float32 rounding). Used only by the benchmark and that test, never at run time.

Glossary: M microphones, P pairs, T triplets, N samples, F rfft bins, L lags, S sub-probes,
G grid positions.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.fft as sfft

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.aacs import (
    DEFAULT_ETA_C,
    AcousticStateExtractor,
    _sinc_offset,
    pair_indices,
    triplet_pair_indices,
)
from gcs_plugin.acoustic.localizer import (
    ClassicalCalibration,
    ClassicalLocalizer,
    plane_wave_direction,
)
from gcs_plugin.acoustic.reflection_ranging import (
    RANGE_GRID_M,
    RangeProfile,
    ReflectionFix,
    ReflectionFusion,
    ReflectionRanger,
    ReflectorSite,
    _offsets,
)
from gcs_plugin.types import ProbeCues


class BaselineAcousticStateExtractor(AcousticStateExtractor):
    """Computes the label-free probe cues of eqs. 1-7 for one array.

    (`STREAM_BINS`: spectra with at least this many bins are correlated pair by pair;
    shorter ones in blocks of pairs whose cross-spectra and irfft outputs take at most
    `CORR_BLOCK_BYTES`, so that memory grows as M F + P L, never as P F.)

    Args:
        mic_positions: (M, 3) metres, array frame.
        fs: sample rate, Hz.
        c: speed of sound, m/s.
        eta_c: closure sharpness of eq. 7.
        peak_exclusion_s: half-width of N(tau_hat), s; default 1/(2 bandwidth_hz).
        eps: the eps of eqs. 1, 5, 6, 7.
        bandwidth_hz: analysis bandwidth B, Hz; default fs/2.
    """

    STREAM_BINS = 16384
    CORR_BLOCK_BYTES = 16 << 20

    def __init__(self, mic_positions: np.ndarray, fs: int, c: float = 343.0,
                 eta_c: float = DEFAULT_ETA_C, peak_exclusion_s: float | None = None,
                 eps: float = 1e-8, bandwidth_hz: float | None = None) -> None:
        pos = np.asarray(mic_positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 3:
            raise ValueError(f"mic_positions must have shape (M>=3, 3), got {pos.shape}")
        if fs <= 0 or c <= 0 or eta_c <= 0 or eps <= 0:
            raise ValueError(f"fs, c, eta_c, eps must be positive, got {fs}, {c}, {eta_c}, {eps}")
        self.mic_positions = pos
        self.fs = int(fs)
        self.c = float(c)
        self.eta_c = float(eta_c)
        self.eps = float(eps)
        self.bandwidth_hz = float(bandwidth_hz) if bandwidth_hz is not None else fs / 2.0
        if not 0 < self.bandwidth_hz <= fs / 2.0:
            raise ValueError(f"bandwidth_hz={bandwidth_hz} outside (0, fs/2={fs / 2}]")
        self.peak_exclusion_s = (float(peak_exclusion_s) if peak_exclusion_s is not None
                                 else 1.0 / (2.0 * self.bandwidth_hz))
        if self.peak_exclusion_s < 0:
            raise ValueError(f"peak_exclusion_s must be >= 0, got {peak_exclusion_s}")
        self.n_mics = pos.shape[0]
        self.pairs = pair_indices(self.n_mics)
        self._pi = np.array([p[0] for p in self.pairs])
        self._pj = np.array([p[1] for p in self.pairs])
        d = np.linalg.norm(pos[self._pj] - pos[self._pi], axis=1)
        if np.any(d <= 0):
            raise ValueError("two microphones share a position")
        self.tau_max = d / self.c  # (P,) s
        self.max_lag = np.ceil(self.tau_max * self.fs - 1e-9).astype(int)  # (P,)
        self.Lmax = int(self.max_lag.max())
        self.excl = max(1, int(math.ceil(self.peak_exclusion_s * self.fs - 1e-9)))
        lags = np.arange(-self.Lmax - 1, self.Lmax + 2)  # with one guard lag each side
        self._lags = lags
        self._nl = lags.size
        self._lobe = np.arange(-self.excl, self.excl + 1)  # offsets of the main lobe
        feasible = np.abs(lags)[None, :] <= self.max_lag[:, None]  # (P, L+2)
        self._penalty = np.where(feasible, 0.0, -4.0).astype(np.float32)[:, None, :]
        self._tri = triplet_pair_indices(self.n_mics)  # (T, 3): pairs ij, jl, il
        self._tri_scale = 1.0 / (self.tau_max[self._tri].sum(axis=1) + self.eps)  # (T,)
        self._d_scale = 1.0 / (2.0 * self.tau_max + self.eps)  # (P,)
        self._tau_max_col = self.tau_max[:, None]  # (P, 1)
        self._sqrt_eps = np.float32(math.sqrt(self.eps))
        self._nfft_cache: dict[int, int] = {}
        self._lag_idx_cache: dict[int, np.ndarray] = {}
        self._row_cache: dict[int, np.ndarray] = {}

    # -- helpers ------------------------------------------------------------------------
    def _nfft(self, n: int) -> int:
        if n not in self._nfft_cache:
            self._nfft_cache[n] = sfft.next_fast_len(n + self.Lmax + 2, real=True)
        return self._nfft_cache[n]

    def _lag_idx(self, nfft: int) -> np.ndarray:
        """(L+2,) positions of self._lags in an irfft output of length nfft (circular)."""
        idx = self._lag_idx_cache.get(nfft)
        if idx is None:
            idx = self._lag_idx_cache[nfft] = self._lags % nfft
        return idx

    def _rows(self, s: int) -> np.ndarray:
        """(P, S) offset of each (pair, sub-probe) row in a flattened (P, S, L+2) array."""
        r = self._row_cache.get(s)
        if r is None:
            p = len(self.pairs)
            r = self._row_cache[s] = (np.arange(p * s) * self._nl).reshape(p, s)
        return r

    def _check(self, probe: np.ndarray) -> np.ndarray:
        x = np.asarray(probe)
        if x.ndim != 2 or x.shape[0] != self.n_mics:
            raise ValueError(f"probe must have shape (M={self.n_mics}, N), got {x.shape}")
        if x.shape[1] < 4 * (self.Lmax + 2):
            raise ValueError(f"probe of {x.shape[1]} samples too short for max lag {self.Lmax}")
        return x

    def _peaks(self, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """G (P, S, L+2) correlation at self._lags -> tau (P, S) s, q (P, S) (eqs. 2-5).

        The lag window has one guard lag each side that is never feasible, so the
        neighbours k-1, k+1 of a feasible peak are always inside it.
        """
        A = np.abs(G)
        feas = A + self._penalty  # infeasible lags pushed below any |G|
        k = np.argmax(feas, axis=-1)  # (P, S) index into lags
        flat = k + self._rows(k.shape[1])
        Af = A.reshape(-1)
        g1, a, c = Af[flat], Af[flat - 1], Af[flat + 1]
        # blank the main lobe N(tau_hat) = |lag - k| <= excl (clipped to the row), then
        # the second peak
        lobe = np.clip(k[..., None] + self._lobe, 0, self._nl - 1)
        lobe += self._rows(k.shape[1])[..., None]
        feas.reshape(-1)[lobe] = -2.0
        g2 = np.maximum(feas.max(axis=-1), 0.0)
        q = np.clip((g1 - g2) / (g1 + self.eps), 0.0, 1.0)
        frac = _sinc_offset(a, g1, c)
        tau = (self._lags[k] + frac) / self.fs
        return np.clip(tau, -self._tau_max_col, self._tau_max_col), q

    def _combine(self, tau: np.ndarray, q: np.ndarray) -> ProbeCues:
        """tau, q (P, 3) for whole/half1/half2 -> ProbeCues (eqs. 5-7)."""
        t0, q0 = tau[:, 0], q[:, 0]
        d = np.minimum(np.abs(tau[:, 2] - tau[:, 1]) * self._d_scale, 1.0)
        w = np.sqrt(q[:, 1] * q[:, 2])
        D = float(w @ d) / (float(w.sum()) + self.eps)
        tri = t0[self._tri]  # (T, 3): tau_ij, tau_jl, tau_il
        r = np.abs(tri[:, 0] + tri[:, 1] - tri[:, 2]) @ self._tri_scale
        C = math.exp(-self.eta_c * float(r) / len(self._tri_scale))
        return ProbeCues(Q=float(q0.mean()), D=D, C_clo=C, tau=t0.astype(np.float64),
                         q=q0.astype(np.float64))

    def _corr(self, X: np.ndarray, nfft: int, overwrite: bool = False) -> np.ndarray:
        """X (M, ..., F) spectra -> G (P, ..., L+2): GCC-PHAT at self._lags (eq. 1).

        PHAT weighting is applied per channel (X / (|X| + sqrt(eps))) before the pair
        products: |X_i X_j| = |X_i| |X_j|, so this equals eq. 1 up to where eps enters,
        and costs M normalisations instead of P. Only the L+2 lags are kept of each irfft.
        Long blocks (F >= STREAM_BINS, a 2-D X; windows from about 0.7 s at 48 kHz) go
        pair by pair: one cross-spectrum row and its irfft at a time, which stays in cache
        (thread CPU on the loaded 2-core machine: 2 s windows 5.3-7.3 ms against 7.7-11.3
        ms batched); shorter ones in batched irffts (0.5 s: 0.93-1.23 ms against
        1.19-1.64 ms pair by pair; 1 s is a draw), in blocks of pairs of at most
        CORR_BLOCK_BYTES (one block for up to 87 pairs, 13 mics, at 0.5 s; memory stays
        O(M F + P L) where one batch of all P pairs would take O(P F)).
        `overwrite`: whiten X in place (the caller does not need it afterwards).
        """
        w = np.abs(X)
        w += self._sqrt_eps
        np.reciprocal(w, out=w)
        if overwrite:
            X *= w  # complex * real: much cheaper than a complex division
            U = X
        else:
            U = X * w
        idx = self._lag_idx(nfft)
        out = np.empty((len(self.pairs), *X.shape[1:-1], idx.size),
                       dtype=np.float32 if U.dtype == np.complex64 else np.float64)
        if X.ndim != 2 or X.shape[-1] < self.STREAM_BINS:
            # pairs in blocks whose cross-spectra take at most CORR_BLOCK_BYTES (with their
            # irfft output): memory O(M F + P L), not O(P F)
            row_bytes = U[0].nbytes + out.itemsize * nfft * math.prod(X.shape[1:-1])
            block = max(1, self.CORR_BLOCK_BYTES // row_bytes)
            Uc = np.conj(U)
            for p0 in range(0, len(self.pairs), block):
                sl = slice(p0, p0 + block)
                cross = Uc[self._pi[sl]]
                cross *= U[self._pj[sl]]
                g = sfft.irfft(cross, n=nfft, axis=-1, workers=1, overwrite_x=True)
                out[sl] = np.take(g, idx, axis=-1)
            return out
        row = np.empty_like(U[0])
        for p, (i, j) in enumerate(self.pairs):
            np.conjugate(U[i], out=row)
            row *= U[j]
            out[p] = sfft.irfft(row, n=nfft, workers=1, overwrite_x=True)[idx]
        return out

    # -- public ---------------------------------------------------------------------------
    def spectrum(self, x: np.ndarray) -> tuple[np.ndarray, int]:
        """rfft of one block x (M, N), zero-padded for linear correlation: (M, F) and nfft."""
        x = self._check(x)
        nfft = self._nfft(x.shape[1])
        return sfft.rfft(x.astype(np.float32, copy=False), n=nfft, axis=-1, workers=1), nfft

    def tdoa_from_spectrum(self, X: np.ndarray, nfft: int, overwrite: bool = False,
                           ) -> tuple[np.ndarray, np.ndarray]:
        """GCC-PHAT delays from `spectrum` output: tau (P,) s (t_j - t_i) and q (P,).

        `overwrite`: X may be whitened in place (saves a copy when the caller is done with it).
        """
        tau, q = self._peaks(self._corr(X, nfft, overwrite)[:, None, :])
        return tau[:, 0], q[:, 0]

    def gcc_tdoa(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GCC-PHAT delays of one block x (M, N): tau (P,) s (t_j - t_i) and q (P,)."""
        return self.tdoa_from_spectrum(*self.spectrum(x))

    def probe_cues(self, probe: np.ndarray) -> ProbeCues:
        """Cues of one probe.

        Args:
            probe: (M, N) float, the W_min window centred on t_k.

        Returns:
            ProbeCues with Q, D, C_clo in [0, 1], tau (P,) s and q (P,).
        """
        x = self._check(probe).astype(np.float32, copy=False)
        n = x.shape[1]
        h = n // 2
        nfft, nfft_h = self._nfft(n), self._nfft(n - h)
        X = sfft.rfft(x, n=nfft, axis=-1, workers=1)  # (M, F)
        if n == 2 * h:  # both halves in one rfft: (M, 2, h) is a view of x
            Xh = sfft.rfft(x.reshape(self.n_mics, 2, h), n=nfft_h, axis=-1, workers=1)
        else:  # the first half is one sample shorter: zero-padded like the second
            Xh = np.stack([sfft.rfft(x[:, :h], n=nfft_h, axis=-1, workers=1),
                           sfft.rfft(x[:, h:], n=nfft_h, axis=-1, workers=1)], axis=1)
        G = np.concatenate([self._corr(X, nfft, True)[:, None, :], self._corr(Xh, nfft_h, True)],
                           axis=1)
        tau, q = self._peaks(G)  # (P, 3): whole, first half, second half
        return self._combine(tau, q)


class BaselineReflectionRanger(ReflectionRanger):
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
        self._band = (f >= lo) & (f <= hi)  # type: ignore[assignment]  # the copy: a mask
        self._window = np.hanning(self.frame)  # type: ignore[assignment]  # the copy: float64
        m = self.mics.shape[0]
        pairs = [(i, j) for i in range(m) for j in range(m) if i != j]
        self._pi = np.array([i for i, _ in pairs])
        self._pj = np.array([j for _, j in pairs])

    def _spectra(self, window: np.ndarray) -> np.ndarray:
        """window (M, N) -> (M, F, K_band) Hann-windowed STFT frames, in band."""
        x = np.asarray(window, dtype=np.float64)
        if x.ndim != 2 or x.shape[0] != self.mics.shape[0]:
            raise ValueError(f"window must have shape (M={self.mics.shape[0]}, N), "
                             f"got {x.shape}")
        n = x.shape[1]
        if n >= self.frame:
            fr = np.lib.stride_tricks.sliding_window_view(x, self.frame, axis=1)
            fr = fr[:, ::self.frame // 2] * self._window
        else:
            fr = (x * np.hanning(n))[:, None, :]
        return np.fft.rfft(fr, n=self.frame, axis=-1)[..., self._band]

    def _blocks(self, X: np.ndarray) -> list[slice]:
        """Slices of the P ordered pairs, each block's buffers at most BLOCK_BYTES."""
        per_pair = 16 * (2 * X.shape[1] * X.shape[2] + self.frame // 2 + 1) \
            + 8 * self.frame * self.upsample
        b = max(1, self.BLOCK_BYTES // per_pair)
        return [slice(p0, p0 + b) for p0 in range(0, len(self._pi), b)]

    def _pair_correlations(self, X: np.ndarray, sl: slice) -> np.ndarray:
        """Spectra (M, F, K_band) -> (B, L) PHAT correlations of the pairs in `sl`."""
        pi, pj = self._pi[sl], self._pj[sl]
        S = np.einsum("pfk,pfk->pk", X[pi].conj(), X[pj]) / X.shape[1]
        S /= np.abs(S) + 1e-30
        full = np.zeros((S.shape[0], self.frame // 2 + 1), dtype=np.complex128)
        full[:, self._band] = S
        return np.fft.irfft(full, n=self.frame * self.upsample, axis=-1) * self.upsample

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
        u = np.asarray(direction, dtype=np.float64)
        u = u / max(float(np.linalg.norm(u)), 1e-12)
        az0, el0 = math.atan2(u[1], u[0]), math.asin(max(-1.0, min(1.0, u[2])))
        A, E, R = np.meshgrid(az0 + self.az_offsets, el0 + self.el_offsets, self.ranges,
                              indexing="ij")
        U = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1)
        return self.centre + (U * R[..., None]).reshape(-1, 3)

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
        k0 = np.floor(lag).astype(np.int64)
        frac = lag - k0
        n_lag = cc.shape[1]
        rows = np.arange(cc.shape[0])[None, :]
        return cc[rows, k0 % n_lag] * (1.0 - frac) + cc[rows, (k0 + 1) % n_lag] * frac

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
        P = self.candidates(direction)
        n_r = len(self.ranges)
        X = self._spectra(window)
        d, e = self._path_lags(P)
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


class BaselineClassicalLocalizer(ClassicalLocalizer):
    """ClassicalLocalizer with the baseline extractor and reflection ranger inside."""

    def __init__(self, geometry: ArrayGeometry, calibration: ClassicalCalibration | None = None,
                 full_scale_pa: float = 1.0, reflector: ReflectorSite | None = None) -> None:
        super().__init__(geometry, calibration, full_scale_pa=full_scale_pa, reflector=reflector)
        self._gcc = BaselineAcousticStateExtractor(geometry.mic_positions, geometry.fs,
                                                   c=self.c)
        self._ranger = (None if reflector is None else
                        BaselineReflectionRanger(geometry.mic_positions, self.fs, reflector,
                                                 ranges_m=(max(self.r_min, RANGE_GRID_M[0]),
                                                           min(self.r_max, RANGE_GRID_M[1]),
                                                           RANGE_GRID_M[2])))

    def localize(self, window: np.ndarray, alpha: float) -> np.ndarray:
        """window (M, N) -> (3,) ENU m; alpha is ignored (no temporal features here)."""
        w = self._check_window(window)
        X, nfft = self._gcc.spectrum(w)
        r = self._range_from_level(self._level.level_from_spectrum(X, nfft, w.shape[1]))
        tau, q = self._gcc.tdoa_from_spectrum(X, nfft, overwrite=True)  # X is ours
        u = plane_wave_direction(tau, q, self._pair_vec, self.c, self._planar)
        p0 = self._centre + u * r
        if self._ranger is not None:
            return self._ranger.fuse(w, u, r, self.sigma_logr, self._fusion).position
        if not self.curvature:
            return p0
        return self.refine(p0, tau, q, r)
