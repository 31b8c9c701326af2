"""Front-end: Mel filterbank vs an independent reference, STFT vs numpy, GCC lag convention,
frame counts, and grid-aligned windows equal to slices of a session's features."""

from __future__ import annotations

import math

import numpy as np
import torch

from models.dataset import session_features
from models.features import FeatureConfig, FrontEnd, gcc_half_lags_for, mel_filterbank


def _slaney_mel(f: float) -> float:
    # independent: written from the Slaney Auditory Toolbox definition
    if f < 1000.0:
        return 3.0 * f / 200.0
    return 15.0 + 27.0 * math.log(f / 1000.0) / math.log(6.4)


def _slaney_hz(m: float) -> float:
    if m < 15.0:
        return 200.0 * m / 3.0
    return 1000.0 * 6.4 ** ((m - 15.0) / 27.0)


def _reference_fb(fs: int, n_fft: int, n_bins: int, n_mels: int, fmin: float, fmax: float
                  ) -> np.ndarray:
    m0, m1 = _slaney_mel(fmin), _slaney_mel(fmax)
    edges = [_slaney_hz(m0 + (m1 - m0) * i / (n_mels + 1)) for i in range(n_mels + 2)]
    out = np.zeros((n_bins, n_mels))
    for b in range(n_mels):
        lo, c, hi = edges[b], edges[b + 1], edges[b + 2]
        for k in range(n_bins):
            f = k * fs / n_fft
            if lo < f <= c:
                v = (f - lo) / (c - lo)
            elif c < f < hi:
                v = (hi - f) / (hi - c)
            else:
                v = 0.0
            out[k, b] = v * 2.0 / (hi - lo)
    return out


def test_mel_filterbank_matches_independent_reference() -> None:
    cfg = FeatureConfig()
    fb = mel_filterbank(cfg.fs, cfg.n_fft, cfg.n_bins, cfg.n_mels, cfg.f_min, cfg.f_max)
    ref = _reference_fb(cfg.fs, cfg.n_fft, cfg.n_bins, cfg.n_mels, cfg.f_min, cfg.f_max)
    assert fb.shape == (257, 64)
    np.testing.assert_allclose(fb, ref, rtol=1e-9, atol=1e-12)
    assert np.all(fb.sum(axis=0) > 0), "every Mel band must cover at least one DFT bin"


def test_frame_counts_at_window_limits() -> None:
    cfg = FeatureConfig()
    assert cfg.n_frames(int(0.1 * 48000)) == 8
    assert cfg.n_frames(int(2.0 * 48000)) == 198
    front = FrontEnd(cfg, 4)
    assert front(torch.zeros(1, 4, 4800)).shape == (1, 8, 4 * 64)


def test_stft_power_matches_numpy_rfft() -> None:
    cfg = FeatureConfig(n_mels=32)
    front = FrontEnd(cfg, 2)
    rng = np.random.default_rng(1)
    x = (0.1 * rng.standard_normal((1, 2, 3000))).astype(np.float32)
    # the Mel power of frame 1, mic 0, from numpy
    frame = x[0, 0, cfg.hop: cfg.hop + cfg.n_fft].astype(np.float64)
    win = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(cfg.n_fft) / cfg.n_fft)
    p = np.abs(np.fft.rfft(frame * win))[: cfg.n_bins] ** 2
    fb = mel_filterbank(cfg.fs, cfg.n_fft, cfg.n_bins, cfg.n_mels, cfg.f_min, cfg.f_max)
    want = np.log(p @ fb + cfg.log_eps)
    got = front(torch.from_numpy(x))[0, 1, : cfg.n_mels].numpy()
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_gcc_peak_at_the_physical_lag() -> None:
    pos = np.array([[0.0, 0, 0], [0.3, 0, 0], [0, 0.3, 0]])
    half_lags = gcc_half_lags_for(pos, 48000)
    assert half_lags == math.ceil(0.3 * math.sqrt(2) * 48000 / 343.0)
    K = half_lags
    cfg = FeatureConfig(feature_set="mel+gcc", gcc_half_lags=K, n_mels=16)
    front = FrontEnd(cfg, 3)
    rng = np.random.default_rng(2)
    s = rng.standard_normal(6000)
    d1, d2 = 17, -9  # mic 1 hears 17 samples after mic 0, mic 2 hears 9 before
    x = np.stack([s[100:5100], s[100 - d1:5100 - d1], s[100 - d2:5100 - d2]])[None]
    feats = front(torch.from_numpy(x.astype(np.float32)))[0].numpy()  # (T, f)
    L = 2 * K + 1
    gcc = feats[:, 3 * 16:].reshape(-1, 3, L).mean(0)  # pairs (0,1), (0,2), (1,2)
    lags = np.arange(-K, K + 1)
    # documented convention: the peak sits at lag (t_i - t_j) fs = -tau_ij fs
    assert lags[np.argmax(gcc[0])] == -d1
    assert lags[np.argmax(gcc[1])] == -d2
    assert lags[np.argmax(gcc[2])] == -(d2 - d1)
    assert gcc.max() <= 1.0 + 1e-5


def test_grid_aligned_window_equals_slice_of_session_features() -> None:
    pos = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
    cfg = FeatureConfig(feature_set="mel+gcc", gcc_half_lags=gcc_half_lags_for(pos, 48000))
    front = FrontEnd(cfg, 4)
    rng = np.random.default_rng(3)
    audio = (0.05 * rng.standard_normal((4, 48000 * 3))).astype(np.float32)
    full = session_features(front, audio, block_frames=64)
    assert full.shape == (cfg.n_frames(audio.shape[1]), front.n_features)
    a, N = 37, int(0.73 * 48000)
    win = audio[:, a * cfg.hop: a * cfg.hop + N]
    with torch.no_grad():
        direct = front(torch.from_numpy(win)[None])[0].numpy()
    np.testing.assert_allclose(direct, full[a: a + cfg.n_frames(N)], rtol=1e-4, atol=2e-4)
