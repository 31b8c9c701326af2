"""Front-end: Mel filterbank vs an independent reference, STFT vs numpy, GCC lag convention,
frame counts, grid-aligned windows equal to slices of a session's features, and the folded
STFT / half-lag GCC equal to the former conv1d formulation (kept here as the reference)."""

from __future__ import annotations

import math

import numpy as np
import pytest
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


def _conv_reference(cfg: FeatureConfig, n_mics: int, audio: torch.Tensor) -> torch.Tensor:
    """The former front-end, written independently: strided conv1d with the Hann-windowed
    [cos; -sin] DFT basis, Mel and GCC-PHAT by einsum over (F, T). Runs in audio's dtype."""
    dt = audio.dtype
    Fb, K = cfg.n_bins, cfg.gcc_half_lags
    n, k = np.arange(cfg.n_fft), np.arange(Fb)
    win = 0.5 - 0.5 * np.cos(2 * np.pi * n / cfg.n_fft)
    ang = 2 * np.pi * np.outer(k, n) / cfg.n_fft
    basis = torch.tensor(np.concatenate([np.cos(ang) * win, -np.sin(ang) * win])[:, None], dtype=dt)
    fb = torch.tensor(mel_filterbank(cfg.fs, cfg.n_fft, Fb, cfg.n_mels, cfg.f_min, cfg.f_max),
                      dtype=dt)
    b, M, N = audio.shape
    spec = torch.nn.functional.conv1d(audio.reshape(b * M, 1, N), basis, stride=cfg.hop)
    T = spec.shape[-1]
    spec = spec.reshape(b, M, 2 * Fb, T)
    re, im = spec[:, :, :Fb], spec[:, :, Fb:]
    mel = torch.einsum("bmft,fk->btmk", re * re + im * im, fb)
    feats = torch.log(mel + cfg.log_eps).reshape(b, T, M * cfg.n_mels)
    if cfg.feature_set == "mel":
        return feats
    pi, pj = zip(*[(i, j) for i in range(n_mics) for j in range(i + 1, n_mics)], strict=True)
    ri, ii, rj, ij = re[:, list(pi)], im[:, list(pi)], re[:, list(pj)], im[:, list(pj)]
    cr, ci = ri * rj + ii * ij, ii * rj - ri * ij
    mag = torch.sqrt(cr * cr + ci * ci) + cfg.phat_eps
    wk = np.where((k == 0) | (2 * k == cfg.n_fft), 1.0, 2.0) / (2.0 * (Fb - 1) + 1.0)
    ang_l = 2 * np.pi * np.outer(k, np.arange(-K, K + 1)) / cfg.n_fft
    gc = torch.tensor(wk[:, None] * np.cos(ang_l), dtype=dt)
    gs = torch.tensor(wk[:, None] * np.sin(ang_l), dtype=dt)
    gcc = (torch.einsum("bpft,fl->btpl", cr / mag, gc)
           - torch.einsum("bpft,fl->btpl", ci / mag, gs))
    return torch.cat([feats, gcc.reshape(b, T, -1)], dim=-1)


def _noise_and_tone(n_mics: int, N: int, seed: int, fs: int = 48000) -> np.ndarray:
    """(1, M, N) float32: -40 dBFS noise plus a 180 Hz tone (the export parity signal)."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) / fs
    return (0.01 * rng.standard_normal((1, n_mics, N))
            + 0.05 * np.sin(2 * np.pi * 180.0 * t)).astype(np.float32)


@pytest.mark.parametrize(("kw", "n_mics"), [
    ({"feature_set": "mel+gcc", "gcc_half_lags": 119}, 4),  # shipped: chunk 32
    ({"feature_set": "mel+gcc", "gcc_half_lags": 9, "n_fft": 512, "hop": 160,
      "f_max": 8000.0}, 3),
    ({"feature_set": "mel+gcc", "gcc_half_lags": 5, "n_fft": 1023, "hop": 333}, 2),  # odd, chunk 1
    ({"n_fft": 400, "hop": 400, "fs": 16000, "f_max": 8000.0}, 2),  # hop = n_fft, all bins
])
def test_folded_stft_is_the_conv_reference_in_float64(kw: dict, n_mics: int) -> None:
    cfg = FeatureConfig(**kw)
    front = FrontEnd(cfg, n_mics, dtype=torch.float64)
    for N in (cfg.n_fft, cfg.n_fft + 1, 3 * cfg.hop + cfg.n_fft - 1, 9000):
        x = torch.from_numpy(_noise_and_tone(n_mics, N, N, cfg.fs)).double()
        with torch.no_grad():
            got, want = front(x), _conv_reference(cfg, n_mics, x)
        assert got.shape == want.shape == (1, cfg.n_frames(N), front.n_features)
        np.testing.assert_allclose(got.numpy(), want.numpy(), rtol=0, atol=1e-9)


def test_features_match_the_conv_reference_in_float32() -> None:
    pos = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
    cfg = FeatureConfig(feature_set="mel+gcc", gcc_half_lags=gcc_half_lags_for(pos, 48000))
    front = FrontEnd(cfg, 4)
    B = 4 * cfg.n_mels
    for W in (0.1, 0.23, 0.5, 1.0, 2.0):
        N = int(W * 48000) + 7  # off the hop grid
        x = torch.from_numpy(_noise_and_tone(4, N, int(1e3 * W)))
        with torch.no_grad():
            got, want = front(x).numpy(), _conv_reference(cfg, 4, x).numpy()
        # log-Mel (|.| up to ~25), GCC (in [-1, 1]); measured: <= 6e-6 and 3e-6 of the scale,
        # as large as the conv formulation's own float32 error against float64
        for part in (slice(0, B), slice(B, None)):
            scale = max(1.0, float(np.abs(want[..., part]).max()))
            err = float(np.abs(got[..., part] - want[..., part]).max())
            assert err <= 2e-5 * scale, (W, part, err, scale)


def test_legacy_checkpoint_with_the_conv_basis_loads() -> None:
    cfg = FeatureConfig(feature_set="mel+gcc", gcc_half_lags=7)
    front = FrontEnd(cfg, 3)
    state = front.state_dict()
    assert not any(k.startswith(("fold_", "chunk_", "dft_")) for k in state)
    n, k = np.arange(cfg.n_fft), np.arange(cfg.n_bins)
    win = 0.5 - 0.5 * np.cos(2 * np.pi * n / cfg.n_fft)
    ang = 2 * np.pi * np.outer(k, n) / cfg.n_fft
    basis = torch.tensor(np.concatenate([np.cos(ang) * win, -np.sin(ang) * win])[:, None],
                         dtype=torch.float32)
    FrontEnd(cfg, 3).load_state_dict({**state, "dft_basis": basis})  # strict: no leftovers
    with pytest.raises(ValueError, match="dft_basis"):
        FrontEnd(cfg, 3).load_state_dict({**state, "dft_basis": basis * 1.01})


def test_window_shorter_than_a_frame_is_rejected() -> None:
    front = FrontEnd(FeatureConfig(), 2)
    with pytest.raises(ValueError, match="n_fft"):
        front(torch.zeros(1, 2, 1023))


def test_gcc_set_is_the_level_free_half_of_mel_gcc() -> None:
    pos = np.array([[0.0, 0, 0], [0.3, 0, 0], [0, 0.3, 0], [0.2, 0.2, 0.1]])
    K = gcc_half_lags_for(pos, 48000)
    both = FrontEnd(FeatureConfig(feature_set="mel+gcc", gcc_half_lags=K, n_mels=16), 4)
    gcc = FrontEnd(FeatureConfig(feature_set="gcc", gcc_half_lags=K, n_mels=16), 4)
    assert gcc.n_features == 6 * (2 * K + 1) == both.n_features - 4 * 16
    x = torch.from_numpy(np.random.default_rng(5).standard_normal((1, 4, 9000)).astype(np.float32))
    f_both, f_gcc = both(x), gcc(x)
    assert torch.allclose(f_gcc, f_both[..., 4 * 16:], atol=1e-6)
    # no level in it: 20 dB louder audio gives the same features
    assert torch.allclose(gcc(10.0 * x), f_gcc, atol=1e-4)
    with pytest.raises(ValueError, match="gcc_half_lags"):
        FeatureConfig(feature_set="gcc")
