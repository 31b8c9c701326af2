"""The core loop's hot path as it was before the performance pass: a benchmark baseline.

Why it is kept, and here: `cuas bench --suite core` (sim_harness.bench.core) measures it in
the same run as the current code, so the speed-ups it reports are ratios on one machine at
one load, and tests/gcs_plugin/test_integration_aacs_perf.py checks the current code gives
its results (to float32 rounding). The per-pair reference in gcs_plugin.acoustic.aacs
covers the AACS part only, not the ring read, the localizer and the whole step timed below,
so it cannot take this role. It lives under bench/ because only the benchmark and that test
use it; it is never used at run time.

- `PreviousAcousticStateExtractor`: the first vectorised AACS (one rfft per channel and
  sub-probe, a full irfft per pair, fancy-index gathers, a Python loop over the lobe).
- `previous_ring_read`: RingBuffer.read with modulo index arrays.
- `PreviousClassicalLocalizer`: the classical localizer's localize() with the previous
  extractor and the boolean-mask band level.
- `previous_step`: one full step (probe read, cues, policy, window read, localize, tracker)
  made of those parts, timed like Pipeline's L_i.

Glossary: M microphones, P pairs, T triplets, N samples, F rfft bins, L lags, S sub-probes.
"""

from __future__ import annotations

import math
import time

import numpy as np
import scipy.fft as sfft

from gcs_plugin.acoustic.aacs import DEFAULT_ETA_C, _sinc_offset, pair_indices, triplet_indices
from gcs_plugin.acoustic.localizer import ClassicalLocalizer, plane_wave_direction
from gcs_plugin.loop.policy import Policy
from gcs_plugin.loop.ring_buffer import RingBuffer
from gcs_plugin.loop.tracker import Tracker
from gcs_plugin.types import AcousticState, ProbeCues


class PreviousAcousticStateExtractor:
    """gcs_plugin.acoustic.aacs.AcousticStateExtractor as it was before the performance pass.

    Args:
        mic_positions: (M, 3) metres, array frame.
        fs: sample rate, Hz.
        c: speed of sound, m/s.
        eta_c: closure sharpness of eq. 7.
        peak_exclusion_s: half-width of N(tau_hat), s; default 1/(2 bandwidth_hz).
        eps: the eps of eqs. 1, 5, 6, 7.
        bandwidth_hz: analysis bandwidth B, Hz; default fs/2.
    """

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
        self.triplets = triplet_indices(self.n_mics)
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
        self._feasible = np.abs(lags)[None, :] <= self.max_lag[:, None]  # (P, L+2)
        self._penalty = np.where(self._feasible, 0.0, -4.0).astype(np.float32)
        pidx = {p: k for k, p in enumerate(self.pairs)}
        self._tri = np.array([(pidx[(i, j)], pidx[(j, l)], pidx[(i, l)])
                              for i, j, l in self.triplets], dtype=int).reshape(-1, 3)
        self._nfft_cache: dict[int, int] = {}

    # -- helpers ------------------------------------------------------------------------
    def _nfft(self, n: int) -> int:
        if n not in self._nfft_cache:
            self._nfft_cache[n] = sfft.next_fast_len(n + self.Lmax + 2, real=True)
        return self._nfft_cache[n]

    def _check(self, probe: np.ndarray) -> np.ndarray:
        x = np.asarray(probe)
        if x.ndim != 2 or x.shape[0] != self.n_mics:
            raise ValueError(f"probe must have shape (M={self.n_mics}, N), got {x.shape}")
        if x.shape[1] < 4 * (self.Lmax + 2):
            raise ValueError(f"probe of {x.shape[1]} samples too short for max lag {self.Lmax}")
        return x

    def _peaks(self, G: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """G (S, P, L+2) correlation at self._lags -> tau (S, P) s, q (S, P)."""
        A = np.abs(G)
        feas = A + self._penalty  # infeasible lags pushed below any |G|
        k = np.argmax(feas, axis=-1)  # (S, P) index into lags
        si, pi = np.indices(k.shape, sparse=True)
        g1 = A[si, pi, k]
        nlag = A.shape[-1]
        for off in range(-self.excl, self.excl + 1):  # blank the main lobe N(tau_hat)
            feas[si, pi, np.clip(k + off, 0, nlag - 1)] = -2.0
        g2 = np.maximum(feas.max(axis=-1), 0.0)
        q = np.clip((g1 - g2) / (g1 + self.eps), 0.0, 1.0)
        frac = _sinc_offset(A[si, pi, k - 1], g1, A[si, pi, k + 1])
        tau = (self._lags[k] + frac) / self.fs
        tau = np.clip(tau, -self.tau_max, self.tau_max)
        return tau, q

    def _combine(self, tau: np.ndarray, q: np.ndarray) -> ProbeCues:
        """tau, q (3, P) for whole/half1/half2 -> ProbeCues (eqs. 5-7)."""
        Q = float(q[0].mean())
        d = np.clip(np.abs(tau[2] - tau[1]) / (2.0 * self.tau_max + self.eps), 0.0, 1.0)
        w = np.sqrt(q[1] * q[2])
        D = float((w * d).sum() / (w.sum() + self.eps))
        t0 = tau[0]
        ij, jl, il = self._tri[:, 0], self._tri[:, 1], self._tri[:, 2]
        r = np.abs(t0[ij] + t0[jl] - t0[il]) / (
            self.tau_max[ij] + self.tau_max[jl] + self.tau_max[il] + self.eps)
        C = float(np.exp(-self.eta_c * r.mean()))
        return ProbeCues(Q=Q, D=D, C_clo=C, tau=t0.astype(np.float64), q=q[0].astype(np.float64))

    # -- public ---------------------------------------------------------------------------
    def spectrum(self, x: np.ndarray) -> tuple[np.ndarray, int]:
        """rfft of one block x (M, N), zero-padded for linear correlation: (M, F) and nfft."""
        x = self._check(x)
        nfft = self._nfft(x.shape[1])
        return sfft.rfft(x.astype(np.float32, copy=False), n=nfft, axis=-1, workers=1), nfft

    def tdoa_from_spectrum(self, X: np.ndarray, nfft: int) -> tuple[np.ndarray, np.ndarray]:
        """GCC-PHAT delays from `spectrum` output: tau (P,) s (t_j - t_i) and q (P,)."""
        tau, q = self._peaks(self._gcc(X[None], nfft))
        return tau[0], q[0]

    def gcc_tdoa(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """GCC-PHAT delays of one block x (M, N): tau (P,) s (t_j - t_i) and q (P,)."""
        return self.tdoa_from_spectrum(*self.spectrum(x))

    def _gcc(self, X: np.ndarray, nfft: int) -> np.ndarray:
        """X (S, M, F) spectra -> G (S, P, L+2) at self._lags (eq. 1).

        PHAT weighting is applied per channel (X / (|X| + sqrt(eps))) before the pair
        products: |X_i X_j| = |X_i| |X_j|, so this equals eq. 1 up to where eps enters,
        and costs M normalisations instead of P.
        """
        w = np.abs(X)
        w += math.sqrt(self.eps)
        np.reciprocal(w, out=w)
        U = X * w  # complex * real: much cheaper than a complex division
        cross = np.conj(U[:, self._pi]) * U[:, self._pj]
        g = sfft.irfft(cross, n=nfft, axis=-1, workers=1)
        return g[..., self._lags % nfft]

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
        halves = np.zeros((2, self.n_mics, n - h), dtype=np.float32)
        halves[0, :, :h] = x[:, :h]
        halves[1] = x[:, h:]
        X = sfft.rfft(x, n=nfft, axis=-1, workers=1)
        Xh = sfft.rfft(halves, n=nfft_h, axis=-1, workers=1)
        G = np.concatenate([self._gcc(X[None], nfft), self._gcc(Xh, nfft_h)])
        tau, q = self._peaks(G)
        return self._combine(tau, q)


def previous_ring_read(rb: RingBuffer, a: int, b: int) -> tuple[np.ndarray, bool]:
    """Frames [a, b) as (M, b-a) float32 and whether all of them arrived.

    Missing samples (gaps, before the stream start, evicted) read as 0.

    Raises:
        ValueError: b > end (not received yet) or b < a.
    """
    if b < a:
        raise ValueError(f"read range [{a}, {b}) is reversed")
    if b > rb.end:
        raise ValueError(f"read range [{a}, {b}) runs past the newest sample {rb.end}")
    out = np.zeros((rb.n_channels, b - a), dtype=np.float32)
    lo = max(a, rb.oldest)
    complete = lo == a
    if lo < b:
        slots = np.arange(lo, b) % rb.capacity
        out[:, lo - a:] = rb._data[:, slots]
        valid = rb._valid[slots]
        if not valid.all():
            complete = False
            out[:, lo - a:][:, ~valid] = 0.0
    return out, complete


def _previous_level_db(fs: int, band_hz: tuple[float, float], full_scale_pa: float,
                       X: np.ndarray, nfft: int, n: int) -> float:
    """BandLevel.level_from_spectrum as it was: a boolean band mask and |X|^2 over it."""
    f = np.arange(X.shape[-1]) * (fs / nfft)
    band = (f >= band_hz[0]) & (f < band_hz[1])
    e = np.abs(X[:, band]) ** 2
    p2 = 2.0 * float(e.sum()) / X.shape[0] / nfft / n * full_scale_pa ** 2
    return 10.0 * math.log10(p2 / 20e-6 ** 2 + 1e-30)


class PreviousClassicalLocalizer(ClassicalLocalizer):
    """ClassicalLocalizer.localize (curvature off) as it was, on the previous extractor."""

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self._prev = PreviousAcousticStateExtractor(self.geometry.mic_positions, self.fs,
                                                    c=self.c)

    def localize(self, window: np.ndarray, alpha: float) -> np.ndarray:
        w = self._check_window(window)
        X, nfft = self._prev.spectrum(w)
        tau, q = self._prev.tdoa_from_spectrum(X, nfft)
        u = plane_wave_direction(tau, q, self._pair_vec, self.c, self._planar)
        lv = self._level
        r = self._range_from_level(_previous_level_db(lv.fs, lv.band_hz, lv.full_scale_pa,
                                                      X, nfft, w.shape[1]))
        return self._centre + u * r


def previous_step(buffer: RingBuffer, extractor: PreviousAcousticStateExtractor,
                  policy: Policy, localizer: PreviousClassicalLocalizer, tracker: Tracker,
                  t_k: float, centre: int, n_probe: int) -> tuple[np.ndarray, float]:
    """One full step of the previous code at reference sample `centre` (the probe and the
    policy's window centred on it, both already in `buffer`): (p (3,) m, L_i s)."""
    t0 = time.perf_counter()
    probe, _ = previous_ring_read(buffer, centre - n_probe // 2, centre - n_probe // 2 + n_probe)
    cues = extractor.probe_cues(probe)
    action = policy.act(AcousticState(Q=cues.Q, D=cues.D, C_clo=cues.C_clo,
                                      xi_bar=tracker.xi_bar))
    n = int(math.floor(extractor.fs * action.W + 1e-9))
    window, _ = previous_ring_read(buffer, centre - n // 2, centre - n // 2 + n)
    p = localizer.localize(window, action.alpha)
    tracker.step(t_k, p, cues)
    return p, time.perf_counter() - t0


__all__ = ["PreviousAcousticStateExtractor", "PreviousClassicalLocalizer", "ProbeCues",
           "previous_ring_read", "previous_step"]
