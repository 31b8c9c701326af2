"""Multichannel log-Mel (+ per-pair GCC-PHAT) front-end in torch, exportable to ONNX.

Glossary of dimension letters:
    b  batch size
    M  microphones
    P  microphone pairs i < j, lexicographic, P = M (M - 1) / 2
    N  samples of a window
    T  STFT frames, T = 1 + (N - n_fft) // hop (no centre padding)
    F  one-sided DFT bins kept, 0 .. f_max
    B  Mel bands (n_mels)
    L  GCC lags kept, -K .. K, L = 2 K + 1
    f  features per frame: M * B (set "mel") or M * B + P * L (set "mel+gcc")

The STFT is a strided `conv1d` with a fixed Hann-windowed DFT basis, so the
ONNX graph is Conv + MatMul only and the sample axis N stays dynamic. Every
frame depends only on its own n_fft samples: the features of a window whose
first sample lies on the hop grid of a longer signal are exactly a slice of
the features of that signal (training uses this to pre-compute them once).

Defaults (fs 48 kHz): n_fft 1024 (46.9 Hz bins, resolves the blade-pass
harmonics of small multirotors), hop 480 (10 ms) -> 8 frames at W_min = 0.1 s
and 198 frames at W_max = 2.0 s; 64 Slaney Mel bands from 50 Hz to 12 kHz,
where nearly all of a drone's received energy lies; bins above f_max are not
computed. The GCC-PHAT variant (as in the DCASE SELD baselines) adds, per
frame and pair, the PHAT-weighted cross-correlation at integer lags
|tau| <= K / fs with K = ceil(d_max fs / c), d_max the largest microphone
distance of the array the model is built for.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from itertools import combinations
from typing import Any

import numpy as np
import torch
from torch import nn

FEATURE_SETS = ("mel", "mel+gcc")
SPEED_OF_SOUND = 343.0


@dataclass(frozen=True)
class FeatureConfig:
    """Front-end parameters (written into the model card).

    Attributes:
        feature_set: "mel" (the paper) or "mel+gcc" (log-Mel + per-pair GCC-PHAT).
        fs: sample rate, Hz.
        n_fft: STFT frame length, samples.
        hop: STFT hop, samples.
        n_mels: number of Mel bands B.
        f_min: lowest Mel edge, Hz.
        f_max: highest Mel edge, Hz; DFT bins above it are not computed.
        log_eps: floor added to Mel power before the natural log (full-scale units^2).
        gcc_half_lags: K, lags -K..K kept per pair (0 for "mel"); from `gcc_half_lags_for`.
        phat_eps: floor of the PHAT magnitude normalisation.
    """

    feature_set: str = "mel"
    fs: int = 48000
    n_fft: int = 1024
    hop: int = 480
    n_mels: int = 64
    f_min: float = 50.0
    f_max: float = 12000.0
    log_eps: float = 1e-10
    gcc_half_lags: int = 0
    phat_eps: float = 1e-8

    def __post_init__(self) -> None:
        if self.feature_set not in FEATURE_SETS:
            raise ValueError(f"feature_set must be one of {FEATURE_SETS}, got {self.feature_set!r}")
        if self.n_fft <= 0 or self.hop <= 0 or self.n_mels <= 0:
            raise ValueError(f"n_fft, hop, n_mels must be positive, got "
                             f"{self.n_fft}, {self.hop}, {self.n_mels}")
        if not 0.0 <= self.f_min < self.f_max <= self.fs / 2:
            raise ValueError(f"need 0 <= f_min < f_max <= fs/2, got f_min={self.f_min}, "
                             f"f_max={self.f_max}, fs={self.fs}")
        if self.feature_set == "mel+gcc" and self.gcc_half_lags <= 0:
            raise ValueError(f"feature_set 'mel+gcc' needs gcc_half_lags > 0, "
                             f"got {self.gcc_half_lags}")

    @property
    def n_bins(self) -> int:
        """F, one-sided DFT bins kept (0 .. f_max)."""
        return int(math.floor(self.f_max * self.n_fft / self.fs)) + 1

    def n_frames(self, n_samples: int) -> int:
        """T for a window of N samples (0 if shorter than one frame)."""
        return 0 if n_samples < self.n_fft else 1 + (n_samples - self.n_fft) // self.hop

    def n_features(self, n_mics: int) -> int:
        """f, features per frame for M microphones."""
        f = n_mics * self.n_mels
        if self.feature_set == "mel+gcc":
            f += n_mics * (n_mics - 1) // 2 * (2 * self.gcc_half_lags + 1)
        return f

    def to_json_dict(self) -> dict[str, Any]:
        return asdict(self) | {"n_bins": self.n_bins}


def gcc_half_lags_for(mic_positions: np.ndarray, fs: int, c: float = SPEED_OF_SOUND) -> int:
    """K = ceil(d_max fs / c): the largest physically feasible lag in samples (d_max in m)."""
    pos = np.asarray(mic_positions, dtype=np.float64)
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
    return max(1, int(math.ceil(float(d.max()) * fs / c)))


def hz_to_mel(f: np.ndarray | float) -> np.ndarray:
    """Slaney mel scale: linear below 1 kHz (200/3 Hz per mel), logarithmic above."""
    f = np.asarray(f, dtype=np.float64)
    f_sp = 200.0 / 3
    min_log_hz = 1000.0
    min_log_mel = min_log_hz / f_sp
    logstep = math.log(6.4) / 27.0
    return np.where(f >= min_log_hz, min_log_mel + np.log(np.maximum(f, 1e-12) / min_log_hz)
                    / logstep, f / f_sp)


def mel_to_hz(m: np.ndarray | float) -> np.ndarray:
    """Inverse of `hz_to_mel`."""
    m = np.asarray(m, dtype=np.float64)
    f_sp = 200.0 / 3
    min_log_hz = 1000.0
    min_log_mel = min_log_hz / f_sp
    logstep = math.log(6.4) / 27.0
    return np.where(m >= min_log_mel, min_log_hz * np.exp(logstep * (m - min_log_mel)), f_sp * m)


def mel_filterbank(fs: int, n_fft: int, n_bins: int, n_mels: int, f_min: float, f_max: float
                   ) -> np.ndarray:
    """(F, B) float64 Slaney-normalised triangular Mel filters on DFT bins 0..F-1.

    Filter b rises from edge b to edge b+1 and falls to edge b+2 (B + 2 edges
    equally spaced in Slaney mel between f_min and f_max), scaled by
    2 / (edge_{b+2} - edge_b) so each has unit area in Hz (librosa norm="slaney").
    """
    freqs = np.arange(n_bins) * fs / n_fft  # (F,)
    edges = mel_to_hz(np.linspace(hz_to_mel(f_min), hz_to_mel(f_max), n_mels + 2))  # (B+2,)
    fdiff = np.diff(edges)  # (B+1,)
    ramps = edges[:, None] - freqs[None, :]  # (B+2, F)
    lower = -ramps[:-2] / fdiff[:-1, None]
    upper = ramps[2:] / fdiff[1:, None]
    w = np.maximum(0.0, np.minimum(lower, upper))  # (B, F)
    w *= (2.0 / (edges[2:] - edges[:-2]))[:, None]
    return w.T.copy()


def mic_pairs(n_mics: int) -> list[tuple[int, int]]:
    """Pairs (i, j), i < j, lexicographic (the TDOA convention of the project)."""
    return list(combinations(range(n_mics), 2))


class FrontEnd(nn.Module):
    """Audio (b, M, N) float32 full-scale -> features (b, T, f) float32.

    Log-Mel per microphone (natural log of Mel power + log_eps), then for
    "mel+gcc" the GCC-PHAT of every pair at lags -K..K, normalised to [-1, 1].
    Fixed (non-trainable) buffers only.
    """

    dft_basis: torch.Tensor
    mel_fb: torch.Tensor
    pair_i: torch.Tensor
    pair_j: torch.Tensor
    gcc_cos: torch.Tensor
    gcc_sin: torch.Tensor

    def __init__(self, cfg: FeatureConfig, n_mics: int) -> None:
        super().__init__()
        if n_mics < 2:
            raise ValueError(f"n_mics must be >= 2, got {n_mics}")
        self.cfg = cfg
        self.n_mics = n_mics
        Fb = cfg.n_bins
        n = np.arange(cfg.n_fft)
        k = np.arange(Fb)
        win = 0.5 - 0.5 * np.cos(2 * np.pi * n / cfg.n_fft)  # periodic Hann
        ang = 2 * np.pi * np.outer(k, n) / cfg.n_fft  # (F, n_fft)
        basis = np.concatenate([np.cos(ang) * win, -np.sin(ang) * win], axis=0)  # (2F, n_fft)
        self.register_buffer("dft_basis", torch.tensor(basis[:, None, :], dtype=torch.float32))
        fb = mel_filterbank(cfg.fs, cfg.n_fft, Fb, cfg.n_mels, cfg.f_min, cfg.f_max)
        self.register_buffer("mel_fb", torch.tensor(fb, dtype=torch.float32))  # (F, B)
        pairs = mic_pairs(n_mics)
        self.register_buffer("pair_i", torch.tensor([p[0] for p in pairs], dtype=torch.long))
        self.register_buffer("pair_j", torch.tensor([p[1] for p in pairs], dtype=torch.long))
        K = cfg.gcc_half_lags
        lags = np.arange(-K, K + 1)  # (L,)
        wk = np.where((k == 0) | (2 * k == cfg.n_fft), 1.0, 2.0) / (2.0 * (Fb - 1) + 1.0)
        ang_l = 2 * np.pi * np.outer(k, lags) / cfg.n_fft  # (F, L)
        self.register_buffer("gcc_cos", torch.tensor(wk[:, None] * np.cos(ang_l),
                                                     dtype=torch.float32))
        self.register_buffer("gcc_sin", torch.tensor(wk[:, None] * np.sin(ang_l),
                                                     dtype=torch.float32))

    @property
    def n_features(self) -> int:
        return self.cfg.n_features(self.n_mics)

    def forward(self, audio: torch.Tensor) -> torch.Tensor:
        """audio (b, M, N) -> (b, T, f)."""
        b, M, N = audio.shape
        Fb = self.cfg.n_bins
        spec = torch.nn.functional.conv1d(audio.reshape(b * M, 1, N), self.dft_basis,
                                          stride=self.cfg.hop)  # (bM, 2F, T)
        T = spec.shape[-1]
        spec = spec.reshape(b, M, 2 * Fb, T)
        re, im = spec[:, :, :Fb], spec[:, :, Fb:]  # (b, M, F, T)
        power = re * re + im * im
        mel = torch.einsum("bmft,fk->btmk", power, self.mel_fb)  # (b, T, M, B)
        feats = torch.log(mel + self.cfg.log_eps).reshape(b, T, M * self.cfg.n_mels)
        if self.cfg.feature_set == "mel":
            return feats
        ri, ii = re[:, self.pair_i], im[:, self.pair_i]  # (b, P, F, T)
        rj, ij = re[:, self.pair_j], im[:, self.pair_j]
        cr = ri * rj + ii * ij  # Re(X_i conj X_j)
        ci = ii * rj - ri * ij  # Im(X_i conj X_j)
        mag = torch.sqrt(cr * cr + ci * ci) + self.cfg.phat_eps
        cr, ci = cr / mag, ci / mag
        gcc = (torch.einsum("bpft,fl->btpl", cr, self.gcc_cos)
               - torch.einsum("bpft,fl->btpl", ci, self.gcc_sin))  # (b, T, P, L)
        P, L = gcc.shape[2], gcc.shape[3]
        return torch.cat([feats, gcc.reshape(b, T, P * L)], dim=-1)
