"""Propagation from a moving source to the microphones.

For each path (the direct path, and the image source in a reflecting plane
z = ground_z, Allen & Berkley 1979) and each microphone m the received pressure is

    p_m(t) = g / r(tau) * q_abs(tau),   tau = t - r(tau) / c   (retarded time)

with q the source signal at 1 m (Pa), r the emission-time distance, g = 1 for the
direct path and the reflection coefficient for the image path, and q_abs the
source filtered by ISO 9613-1 air absorption for that path's distance. tau is
solved by fixed-point iteration on a 1 kHz grid and interpolated linearly to the
audio rate (the delay curve is smooth: the error is ~1e-9 s). q(tau) at the
fractional sample tau fs is read with a Lagrange interpolator of order 7 in
Farrow form (Laakso et al., "Splitting the unit delay", IEEE SPM 1996); reading
a moving delay is what produces Doppler. Lagrange-7 phase-delay error is below
0.01 sample up to 8 kHz at 48 kHz (see tests/sim_harness/test_sim_acoustics.py).

Air absorption: the attenuation alpha(f) r of ISO 9613-1:1993 (eqs. 3-5, via
Bass et al. 1995) is applied as a zero-phase gain per STFT frame (1024-point
sqrt-Hann frames, hop 512: the per-path filter is updated every 10.7 ms), using
the distance from the array centre at the frame's emission time (the spread of
distances across one array, <= 3 m, changes it by < 0.3 dB at 8 kHz).

The convective amplification of a moving monopole, 1/(1 - M_r)^2, is left out
(|M_r| < 0.03 for these drones, i.e. < 0.3 dB).

Glossary: M microphones, N samples, G grid points, F frames, B bins.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

PositionFn = Callable[[np.ndarray], np.ndarray]  # session times (G,) -> positions (G, 3) m

LAGRANGE_ORDER = 7
GRID_STEP = 48  # samples between exact retarded-time solutions
ABS_NFFT = 1024
ABS_HOP = ABS_NFFT // 2


def speed_of_sound(temp_c: float) -> float:
    """Speed of sound in air, m/s, at temperature temp_c (dry-air approximation)."""
    return 331.3 * float(np.sqrt(1.0 + temp_c / 273.15))


def air_absorption_db_per_m(f_hz: np.ndarray, temp_c: float, rh_pct: float,
                            pressure_kpa: float = 101.325) -> np.ndarray:
    """ISO 9613-1 pure-tone atmospheric absorption coefficient alpha, dB/m.

    Args:
        f_hz: (...,) frequencies, Hz. temp_c: deg C. rh_pct: relative humidity, %.
        pressure_kpa: ambient pressure, kPa.
    """
    f = np.asarray(f_hz, dtype=np.float64)
    T = temp_c + 273.15
    T0, T01 = 293.15, 273.16
    pa = pressure_kpa / 101.325
    psat = 10 ** (-6.8346 * (T01 / T) ** 1.261 + 4.6151)
    h = rh_pct * psat / pa
    frO = pa * (24 + 4.04e4 * h * (0.02 + h) / (0.391 + h))
    frN = pa * (T / T0) ** -0.5 * (9 + 280 * h * np.exp(-4.170 * ((T / T0) ** (-1 / 3) - 1)))
    return 8.686 * f**2 * (
        1.84e-11 / pa * (T / T0) ** 0.5
        + (T / T0) ** -2.5 * (0.01275 * np.exp(-2239.1 / T) / (frO + f**2 / frO)
                              + 0.1068 * np.exp(-3352.0 / T) / (frN + f**2 / frN))
    )


def _farrow_matrix(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Lagrange interpolation in Farrow form.

    Returns (offsets (P+1,) int, C (P+1 taps, P+1 powers)): the value at k + mu is
    sum_p mu^p sum_j C[j, p] x[k + offsets[j]].
    """
    offs = np.arange(-(order // 2), order - order // 2 + 1)
    C = np.zeros((order + 1, order + 1))
    for j, oj in enumerate(offs):
        poly = np.array([1.0])
        for oi in offs:
            if oi != oj:
                poly = np.convolve(poly, np.array([1.0, -oi]) / (oj - oi))  # (mu - oi)/(oj - oi)
        C[j] = poly[::-1]  # ascending powers
    return offs, C


_OFFS, _FARROW = _farrow_matrix(LAGRANGE_ORDER)
_FARROW32 = _FARROW.astype(np.float32)


def fractional_read(x: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Read x at fractional sample positions with Lagrange-7 interpolation (Farrow form).

    The P+1 coefficient signals c_p = x * C[:, p] are computed once for the span
    of all positions and shared by every row of `pos` (every mic of a path).

    Args:
        x: (S,) signal. pos: (..., N) positions in samples of x; every tap
            (floor(pos) - 3 .. floor(pos) + 4) must lie inside x.

    Returns:
        (..., N) float32 interpolated values (float32 arithmetic: ~1e-7 relative error).
    """
    k = np.floor(pos).astype(np.int64)
    mu = pos - k
    lo = int(k.min()) + int(_OFFS[0])
    hi = int(k.max()) + int(_OFFS[-1]) + 1
    if lo < 0 or hi > x.size:
        raise ValueError(f"fractional read outside the signal: taps {lo}..{hi} of {x.size}")
    seg = np.asarray(x[lo:hi], dtype=np.float32)
    n = seg.size - (int(_OFFS[-1]) - int(_OFFS[0]))
    # c_p[i] = sum_j C[j, p] seg[i + j]; row i belongs to k = i + lo - offs[0]
    coef = np.empty((n, _FARROW.shape[1]), dtype=np.float32)
    for p in range(_FARROW.shape[1]):
        coef[:, p] = np.convolve(seg, _FARROW32[::-1, p], "valid")
    idx = (k - lo + int(_OFFS[0])).reshape(-1, k.shape[-1])
    mu32 = mu.astype(np.float32).reshape(idx.shape)
    out = np.empty(idx.shape, dtype=np.float32)
    for m in range(idx.shape[0]):  # one row at a time: the gathered taps stay in cache
        rows = np.take(coef, idx[m], axis=0)  # (N, P+1)
        acc = rows[:, -1].copy()
        for p in range(_FARROW.shape[1] - 2, -1, -1):
            acc *= mu32[m]
            acc += rows[:, p]
        out[m] = acc
    return out.reshape(pos.shape)


def retarded_time(pos_fn: PositionFn, mics: np.ndarray, t: np.ndarray, c: float,
                  iters: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Solve tau = t - |p(tau) - mic| / c by fixed-point iteration, for every mic at once.

    Args:
        pos_fn: source position at session times, (G,) -> (G, 3) m.
        mics: (M, 3) m, or (3,) for one mic. t: (G,) receive times, s.
        c: speed of sound, m/s. iters: iterations (the error shrinks by |v|/c each).

    Returns:
        (tau, r), each (M, G) (or (G,) for one mic): emission times, s, and
        emission-time distances, m.
    """
    mic = np.atleast_2d(mics)
    M, G = mic.shape[0], t.size
    p0 = pos_fn(t)
    tau = t[None, :] - np.linalg.norm(p0[None, :, :] - mic[:, None, :], axis=-1) / c
    for _ in range(iters + 1):
        p = pos_fn(tau.reshape(-1)).reshape(M, G, 3)
        r = np.linalg.norm(p - mic[:, None, :], axis=-1)
        tau = t[None, :] - r / c
    if np.ndim(mics) == 1:
        return tau[0], r[0]
    return tau, r


def _frames_gain_ola(x: np.ndarray, gains: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """Zero-phase time-varying filter by STFT overlap-add (sqrt-Hann, 50 % overlap).

    Args:
        x: (S,) signal. gains: frame-centre sample indices (F,) -> (F, B) real gains.

    Returns:
        (S,) float32 filtered signal.
    """
    S = x.size
    n_frames = S // ABS_HOP + 2
    pad = np.zeros((n_frames + 1) * ABS_HOP, dtype=np.float32)
    pad[ABS_HOP:ABS_HOP + S] = x
    win = np.sqrt(0.5 - 0.5 * np.cos(2 * np.pi * np.arange(ABS_NFFT) / ABS_NFFT)).astype(
        np.float32)
    out = np.zeros_like(pad)
    step = 512
    view = np.lib.stride_tricks.sliding_window_view(pad, ABS_NFFT)
    for f0 in range(0, n_frames, step):
        f1 = min(f0 + step, n_frames)
        idx = np.arange(f0, f1)
        spec = np.fft.rfft(view[idx * ABS_HOP] * win, axis=1)
        spec *= gains(idx * ABS_HOP).astype(np.float32)  # frame i centred on x sample i * hop
        y = np.fft.irfft(spec, n=ABS_NFFT, axis=1) * win
        T = f1 - f0
        out[f0 * ABS_HOP:(f0 + T) * ABS_HOP] += y[:, :ABS_HOP].reshape(-1)
        out[(f0 + 1) * ABS_HOP:(f0 + 1 + T) * ABS_HOP] += y[:, ABS_HOP:].reshape(-1)
    return out[ABS_HOP:ABS_HOP + S].astype(np.float32)


def absorb(q: np.ndarray, t0_s: float, fs: int, dist_fn: Callable[[np.ndarray], np.ndarray],
           temp_c: float, rh_pct: float, pressure_kpa: float) -> np.ndarray:
    """Apply ISO 9613-1 air absorption for a path whose length at emission time
    t is dist_fn(t) (m) to the source signal q (S,), whose sample 0 is at t0_s."""
    freqs = np.fft.rfftfreq(ABS_NFFT, 1.0 / fs)
    alpha = air_absorption_db_per_m(freqs, temp_c, rh_pct, pressure_kpa)

    def gains(centres: np.ndarray) -> np.ndarray:
        r = dist_fn(t0_s + centres / fs)
        return np.asarray(10 ** (-alpha[None, :] * r[:, None] / 20))

    return _frames_gain_ola(np.asarray(q, dtype=np.float32), gains)


@dataclass(frozen=True)
class PathSpec:
    """One propagation path.

    Attributes:
        name: "direct" or "reflection".
        pos_fn: the (image) source position at session times, (G,) -> (G, 3) m.
        gain: amplitude factor (1 direct, reflection coefficient for the image).
    """

    name: str
    pos_fn: PositionFn
    gain: float


def _blocks(n: int, block: int) -> Iterator[tuple[int, int]]:
    for i0 in range(0, n, block):
        yield i0, min(i0 + block, n)


def _lerp_grid(v: np.ndarray, step: int) -> np.ndarray:
    """Linear interpolation of (M, G) grid values spaced `step` samples: (M, (G-1) step)."""
    frac = np.arange(step) / step
    d = np.diff(v, axis=1)
    return (v[:, :-1, None] + d[:, :, None] * frac[None, None, :]).reshape(v.shape[0], -1)


def propagate(q: np.ndarray, q_t0_s: float, fs: int, paths: list[PathSpec], mics: np.ndarray,
              n_out: int, c: float, absorption: tuple[float, float, float] | None,
              block: int = 48000, on_block: Callable[[], None] | None = None) -> np.ndarray:
    """Received pressure at each microphone from a source signal over several paths.

    Args:
        q: (S,) source pressure at 1 m, Pa; sample 0 at session time q_t0_s. It must
            start early enough for the largest delay (pre-roll) and end after n_out / fs.
        fs: sample rate, Hz.
        paths: the paths (direct, reflection, ...).
        mics: (M, 3) mic positions, m.
        n_out: N output samples (session time 0 .. N / fs).
        c: speed of sound, m/s.
        absorption: (temp_c, rh_pct, pressure_kpa) for ISO 9613-1, or None for none.
        block: output samples per processing block (bounds memory).
        on_block: called after each block (progress bars).

    Returns:
        (M, N) float32 pressure, Pa.
    """
    M = mics.shape[0]
    out = np.zeros((M, n_out), dtype=np.float32)
    centre = mics.mean(axis=0)
    sources = []
    for path in paths:
        if absorption is None:
            sources.append(q)
        else:
            def dist(t: np.ndarray, fn: PositionFn = path.pos_fn) -> np.ndarray:
                return np.asarray(np.linalg.norm(fn(t) - centre, axis=-1))
            sources.append(absorb(q, q_t0_s, fs, dist, *absorption))
    for i0, i1 in _blocks(n_out, block):
        g0 = i0 - i0 % GRID_STEP
        grid_t = np.arange(g0, i1 + GRID_STEP, GRID_STEP) / fs
        for path, src in zip(paths, sources, strict=True):
            tau_g, r_g = retarded_time(path.pos_fn, mics, grid_t, c)
            inv_r = path.gain / r_g
            tau = _lerp_grid(tau_g, GRID_STEP)[:, i0 - g0:i1 - g0]
            amp = _lerp_grid(inv_r, GRID_STEP)[:, i0 - g0:i1 - g0]
            val = fractional_read(src, (tau - q_t0_s) * fs)
            val *= amp
            out[:, i0:i1] += val
        if on_block is not None:
            on_block()
    return out
