"""AACS probe cues (paper eqs. 1-7): Q, D, C_clo and the pairwise TDOAs of a probe.

Glossary of dimension letters:
    M  microphones            P  pairs (i, j), i < j, lexicographic; P = M(M-1)/2
    T  triplets (i, j, l)     N  samples of the probe
    F  rfft bins (nfft//2+1)  L  lags of the feasible window, 2*Lmax+1
    S  sub-probes: 0 = whole probe, 1 = first half, 2 = second half

Computation (vectorised: one rfft per channel and sub-probe, never per pair):

1. GCC-PHAT, eq. 1: G_ij = IFFT(conj(X_i) X_j / (|X_i X_j| + eps)), zero-padded to
   nfft >= N + Lmax + 2 so the correlation at the lags we read is linear, not circular.
   The conjugate sits on X_i (the paper writes X_i X_j*, whose peak is at t_i - t_j), so
   that G_ij peaks at lag tau_ij = t_j - t_i, the DESIGN convention.
2. Feasible lags |l| <= ceil(tau_max_ij fs), tau_max_ij = d_ij / c (eq. 2).
3. Dominant peak: argmax of |G| over the feasible lags (eq. 3).
4. Second peak: max |G| over feasible lags outside the main lobe
   N(tau_hat) = +-1/(2B) s, B = bandwidth_hz (default fs/2, i.e. +-1 sample; eq. 4).
5. q_ij = clip((g1 - g2) / (g1 + eps), 0, 1); Q = mean q (eq. 5).
6. D from the delays of the two halves, weighted by sqrt(q1 q2) (eq. 6).
7. C_clo = exp(-eta_c R), R = mean triplet closure residual (eq. 7);
   eta_c = ln 2 / 0.05 (C_clo = 0.5 at R = 0.05, method defaults).

Sub-sample refinement: the whitened (PHAT) correlation of a broadband delay is a
sampled sinc, for which the three samples around the peak determine the fractional
offset exactly: with a = |G(l-1)|, b = |G(l)|, c = |G(l+1)|, the offset is
c / (b + c) if c >= a else -a / (a + b). This "sinc interpolation" is unbiased for a
flat whitened band (a parabola through the same three points is biased by up to
~0.1 sample). The refined delay is clipped to +-tau_max_ij.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import scipy.fft as sfft

from gcs_plugin.types import ProbeCues

DEFAULT_ETA_C = math.log(2.0) / 0.05
"""C_clo = exp(-eta_c R) is 0.5 at R = 0.05 (method defaults)."""


def pair_indices(n_mics: int) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, in lexicographic order (P of them)."""
    return list(itertools.combinations(range(n_mics), 2))


def triplet_indices(n_mics: int) -> list[tuple[int, int, int]]:
    """Triplets (i, j, l), i < j < l, in lexicographic order (T of them)."""
    return list(itertools.combinations(range(n_mics), 3))


def pair_index(i: np.ndarray, j: np.ndarray, n_mics: int) -> np.ndarray:
    """Index of pair (i, j), i < j, in `pair_indices(n_mics)` order (any matching shapes)."""
    return i * (2 * n_mics - i - 1) // 2 + (j - i - 1)


def triplet_pair_indices(n_mics: int) -> np.ndarray:
    """(T, 3) int32: for each triplet (i, j, l) of `triplet_indices`, the pair indices of
    (i, j), (j, l), (i, l). Built without a Python tuple per triplet (T grows as M^3 / 6:
    41 664 at 64 mics, 2.8 million at 256)."""
    m = int(n_mics)
    t = m * (m - 1) * (m - 2) // 6
    flat = np.fromiter(itertools.chain.from_iterable(itertools.combinations(range(m), 3)),
                       dtype=np.int32, count=3 * t)
    i, j, l = flat.reshape(-1, 3).T
    return np.stack([pair_index(i, j, m), pair_index(j, l, m), pair_index(i, l, m)],
                    axis=1).astype(np.int32)


def _sinc_offset(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Fractional peak offset in samples from |G| at l-1, l, l+1 (any matching shapes)."""
    right = c / (b + c + 1e-30)
    left = -a / (a + b + 1e-30)
    return np.where(c >= a, right, left)


class AcousticStateExtractor:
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
        self._pad_cache: dict[tuple[int, ...], np.ndarray] = {}
        self._lags_f = self._lags.astype(np.float64)

    # -- helpers ------------------------------------------------------------------------
    def _nfft(self, n: int) -> int:
        if n not in self._nfft_cache:
            self._nfft_cache[n] = sfft.next_fast_len(n + self.Lmax + 2, real=True)
        return self._nfft_cache[n]

    def _padded(self, shape: tuple[int, ...], used: tuple[int, ...]) -> np.ndarray:
        """A float32 scratch array of `shape` whose samples past `used` (per sub-probe, along
        the last axis) are zero: the rfft input zero-padded in place, so scipy.fft does not
        copy it into a padded temporary (measured: 71 -> 53 us for a 4 x 5000 rfft). The
        caller fills [..., :used] and must not keep the array."""
        buf = self._pad_cache.get(shape)
        if buf is None:
            buf = self._pad_cache[shape] = np.zeros(shape, dtype=np.float32)
        else:
            for s, u in enumerate(used):
                (buf[:, s] if len(used) > 1 else buf)[..., u:] = 0.0
        return buf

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
        n = x.shape[1]
        nfft = self._nfft(n)
        buf = self._padded((self.n_mics, nfft), (n,))
        buf[:, :n] = x
        return sfft.rfft(buf, axis=-1, workers=1), nfft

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
        x = self._check(probe)
        n = x.shape[1]
        h = n // 2
        nfft, nfft_h = self._nfft(n), self._nfft(n - h)
        buf = self._padded((self.n_mics, nfft), (n,))
        buf[:, :n] = x
        X = sfft.rfft(buf, axis=-1, workers=1)  # (M, F)
        # both halves in one rfft (M, 2, nfft_h); an odd first half is one sample shorter,
        # zero-padded like the second
        bh = self._padded((self.n_mics, 2, nfft_h), (h, n - h))
        bh[:, 0, :h] = x[:, :h]
        bh[:, 1, :n - h] = x[:, h:]
        Xh = sfft.rfft(bh, axis=-1, workers=1)
        G = np.concatenate([self._corr(X, nfft, True)[:, None, :], self._corr(Xh, nfft_h, True)],
                           axis=1)
        tau, q = self._peaks(G)  # (P, 3): whole, first half, second half
        return self._combine(tau, q)


def probe_cues_reference(probe: np.ndarray, mic_positions: np.ndarray, fs: int,
                         c: float = 343.0, eta_c: float = DEFAULT_ETA_C,
                         peak_exclusion_s: float | None = None, eps: float = 1e-8,
                         bandwidth_hz: float | None = None) -> ProbeCues:
    """Plain per-pair implementation of eqs. 1-7 (loops, one FFT pair per pair, float64).

    The reference for tests and the baseline of the benchmark; same conventions,
    FFT length (nfft = next_fast_len(N + Lmax + 2): the PHAT-whitened correlation
    depends on the frequency grid) and refinement as `AcousticStateExtractor.probe_cues`.

    Args:
        probe: (M, N) float.
        mic_positions: (M, 3) m.
    """
    x = np.asarray(probe, dtype=np.float64)
    pos = np.asarray(mic_positions, dtype=np.float64)
    m = pos.shape[0]
    bw = fs / 2.0 if bandwidth_hz is None else bandwidth_hz
    excl_s = 1.0 / (2.0 * bw) if peak_exclusion_s is None else peak_exclusion_s
    excl = max(1, int(math.ceil(excl_s * fs - 1e-9)))
    pairs = pair_indices(m)
    tmax = {p: float(np.linalg.norm(pos[p[1]] - pos[p[0]]) / c) for p in pairs}
    lmax = max(int(math.ceil(t * fs - 1e-9)) for t in tmax.values())

    def one_pair(xi: np.ndarray, xj: np.ndarray, tm: float) -> tuple[float, float]:
        n = xi.shape[0]
        L = int(math.ceil(tm * fs - 1e-9))
        nfft = sfft.next_fast_len(n + lmax + 2, real=True)  # PHAT depends on nfft
        cross = np.conj(np.fft.rfft(xi, nfft)) * np.fft.rfft(xj, nfft)
        g = np.fft.irfft(cross / (np.abs(cross) + eps), nfft)
        best_l, g1 = 0, -1.0
        for lag in range(-L, L + 1):
            v = abs(g[lag % nfft])
            if v > g1:
                best_l, g1 = lag, v
        g2 = 0.0
        for lag in range(-L, L + 1):
            if abs(lag - best_l) > excl:
                g2 = max(g2, abs(g[lag % nfft]))
        q = min(max((g1 - g2) / (g1 + eps), 0.0), 1.0)
        a, cc = abs(g[(best_l - 1) % nfft]), abs(g[(best_l + 1) % nfft])
        frac = cc / (g1 + cc + 1e-30) if cc >= a else -a / (a + g1 + 1e-30)
        tau = min(max((best_l + frac) / fs, -tm), tm)
        return tau, q

    n = x.shape[1]
    h = n // 2
    res = {}
    for p in pairs:
        full = one_pair(x[p[0]], x[p[1]], tmax[p])
        first = one_pair(x[p[0], :h], x[p[1], :h], tmax[p])
        second = one_pair(x[p[0], h:], x[p[1], h:], tmax[p])
        res[p] = (full, first, second)
    Q = float(np.mean([res[p][0][1] for p in pairs]))
    num = den = 0.0
    for p in pairs:
        (_, _), (t1, q1), (t2, q2) = res[p][0], res[p][1], res[p][2]
        d = min(max(abs(t2 - t1) / (2 * tmax[p] + eps), 0.0), 1.0)
        w = math.sqrt(q1 * q2)
        num += w * d
        den += w
    D = num / (den + eps)
    rs = []
    for i, j, l in triplet_indices(m):
        t = {pp: res[pp][0][0] for pp in ((i, j), (j, l), (i, l))}
        rs.append(abs(t[(i, j)] + t[(j, l)] - t[(i, l)])
                  / (tmax[(i, j)] + tmax[(j, l)] + tmax[(i, l)] + eps))
    C = math.exp(-eta_c * float(np.mean(rs)))
    return ProbeCues(Q=Q, D=float(D), C_clo=C,
                     tau=np.array([res[p][0][0] for p in pairs]),
                     q=np.array([res[p][0][1] for p in pairs]))
