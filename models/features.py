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
    f  features per frame: M * B (set "mel"), M * B + P * L (set "mel+gcc") or
       P * L (set "gcc": no level at all, so range can only come from geometry)

The STFT is computed from the framed signal by two matrix products with a
fixed basis, so the ONNX graph is Gather + MatMul + elementwise only and the
sample axis N stays dynamic. Every frame depends only on its own n_fft
samples: the features of a window whose first sample lies on the hop grid of
a longer signal are exactly a slice of the features of that signal (training
uses this to pre-compute them once).

Why not conv1d or an FFT: this front-end dominates the localizer's latency in
onnxruntime (one thread), and there the plain DFT-basis Conv (im2col + GEMM,
2F x n_fft MACs per frame) cost 7-9 ms at W = 2 s, while the ONNX DFT and
STFT kernels (what `torch.fft.rfft` / `torch.stft` export to) were slower
still (18-23 ms) and framing by an element-wise Gather cost 4 ms alone. What
is done instead, with the same numbers up to float32 round-off:

- Framing by whole chunks: g = gcd(hop, n_fft / 2) samples (even n_fft; 32
  for the defaults) divide the hop and the half frame, so a half frame is a
  Gather of n_fft / (2 g) contiguous chunks (fast copies) of the signal viewed
  as (N / g, g); no frame tensor is materialised.
- Symmetric folding: the periodic Hann window satisfies w[n] = w[n_fft - n],
  so with a[n] = y[n] and r[n] = y[n_fft - n] (n = 1 .. n_fft / 2)
  Re Y[k] = sum_n w[n] cos(2 pi k n / n_fft) (a + r)[n] and
  Im Y[k] = -sum_n w[n] sin(2 pi k n / n_fft) (a - r)[n] (w[0] = 0): two GEMMs
  of n_fft / 2 x F, half the MACs of the full basis. r is the second half
  frame reversed: its chunks are gathered in reverse order and each chunk is
  reversed by a (g, g) exchange-matrix MatMul (onnxruntime's negative-step
  Slice is several times slower); a is gathered from the signal delayed by
  one sample.
- GCC-PHAT: |X_i conj X_j| = |X_i| |X_j| is taken from the per-microphone
  power, and because the lag basis is even (cos) / odd (sin) in the lag, lags
  0..K are computed and mirrored: half the MACs of the -K..K projection, as
  plain (P T, F) x (F, K + 1) GEMMs in a (.., T, F) layout (the einsum over
  (F, T) cost 3x more).

The reference (the former strided `conv1d` with the 2F x n_fft windowed DFT
basis) is kept in tests/models/test_features.py: the same function to 1e-12
in float64, ~1e-6 of the feature scale in float32. Checkpoints saved with
that basis as buffer `dft_basis` still load (it is checked and dropped).

The floors log_eps and phat_eps are not written as `x + eps`: the optimiser
of torch.onnx.export (onnxscript's "x + 0 -> x" rule, which treats |c| <= 1e-8
as 0) deleted them, so the exported graph computed log(mel) and PHAT without
a floor (NaN for a silent microphone). log(mel + eps) is computed as
log1p(mel / eps) + log(eps), and 1 / (|X_i| |X_j| + eps) with magnitudes in
units of sqrt(eps); tests/models/test_export.py runs silent and quiet audio
through the exported graph.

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

FEATURE_SETS = ("mel", "mel+gcc", "gcc")
SPEED_OF_SOUND = 343.0


@dataclass(frozen=True)
class FeatureConfig:
    """Front-end parameters (written into the model card).

    Attributes:
        feature_set: "mel" (the paper), "mel+gcc" (log-Mel + per-pair GCC-PHAT) or "gcc"
            (GCC-PHAT only: level-free).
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
        if "gcc" in self.feature_set and self.gcc_half_lags <= 0:
            raise ValueError(f"feature_set {self.feature_set!r} needs gcc_half_lags > 0, "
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
        f = n_mics * self.n_mels if "mel" in self.feature_set else 0
        if "gcc" in self.feature_set:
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


def _periodic_hann(n_fft: int) -> np.ndarray:
    """(n_fft,) float64 periodic Hann window; symmetric: w[n] = w[n_fft - n], w[0] = 0."""
    return 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n_fft) / n_fft)


def _legacy_dft_basis(cfg: FeatureConfig) -> np.ndarray:
    """(2F, 1, n_fft) float64: the Hann-windowed [cos; -sin] basis of the former conv1d STFT
    (checkpoints saved before the folded STFT carry it as buffer `dft_basis`)."""
    n = np.arange(cfg.n_fft)
    ang = 2 * np.pi * np.outer(np.arange(cfg.n_bins), n) / cfg.n_fft  # (F, n_fft)
    win = _periodic_hann(cfg.n_fft)
    return np.concatenate([np.cos(ang) * win, -np.sin(ang) * win], axis=0)[:, None, :]


class FrontEnd(nn.Module):
    """Audio (b, M, N) float32 full-scale -> features (b, T, f) float32.

    Log-Mel per microphone (natural log of Mel power + log_eps) for "mel" and
    "mel+gcc", then for "mel+gcc" and "gcc" the GCC-PHAT of every pair at lags
    -K..K, normalised to [-1, 1] ("gcc": that alone, no Mel branch computed).
    Fixed (non-trainable) buffers only, built in `dtype` (float64 to check the
    algebra without float32 round-off); the STFT bases are not saved in the
    state dict (they follow from cfg). See the module docstring for the folded
    STFT.
    """

    mel_fb: torch.Tensor
    pair_i: torch.Tensor
    pair_j: torch.Tensor
    gcc_cos: torch.Tensor
    gcc_sin: torch.Tensor
    fold_cos: torch.Tensor
    fold_sin: torch.Tensor
    chunk_flip: torch.Tensor

    def __init__(self, cfg: FeatureConfig, n_mics: int,
                 dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        if n_mics < 2:
            raise ValueError(f"n_mics must be >= 2, got {n_mics}")
        self.cfg = cfg
        self.n_mics = n_mics
        Fb = cfg.n_bins
        k = np.arange(Fb)
        # folded STFT: rows n = 1 .. h of the windowed basis (w[0] = 0 drops n = 0); for even
        # n_fft, n = h is its own mirror (a = r = y[h]), so its cos row is halved
        h = cfg.n_fft // 2
        n = np.arange(1, h + 1)
        win = _periodic_hann(cfg.n_fft)[n, None]
        ang = 2 * np.pi * np.outer(n, k) / cfg.n_fft  # (h, F)
        fold_cos = win * np.cos(ang)
        if cfg.n_fft % 2 == 0:
            fold_cos[-1] *= 0.5
        self.register_buffer("fold_cos", torch.tensor(fold_cos, dtype=dtype),
                             persistent=False)  # (h, F)
        self.register_buffer("fold_sin", torch.tensor(-win * np.sin(ang), dtype=dtype),
                             persistent=False)  # (h, F)
        # chunk length: divides the hop (frame starts), h (a) and n_fft - h (start of r)
        self.chunk = math.gcd(cfg.hop, h, cfg.n_fft - h)
        self.register_buffer("chunk_flip", torch.eye(self.chunk, dtype=dtype).flip(0).contiguous(),
                             persistent=False)  # (g, g) exchange matrix
        fb = mel_filterbank(cfg.fs, cfg.n_fft, Fb, cfg.n_mels, cfg.f_min, cfg.f_max)
        self.register_buffer("mel_fb", torch.tensor(fb, dtype=dtype))  # (F, B)
        pairs = mic_pairs(n_mics)
        self.register_buffer("pair_i", torch.tensor([p[0] for p in pairs], dtype=torch.long))
        self.register_buffer("pair_j", torch.tensor([p[1] for p in pairs], dtype=torch.long))
        K = cfg.gcc_half_lags
        lags = np.arange(-K, K + 1)  # (L,)
        wk = np.where((k == 0) | (2 * k == cfg.n_fft), 1.0, 2.0) / (2.0 * (Fb - 1) + 1.0)
        ang_l = 2 * np.pi * np.outer(k, lags) / cfg.n_fft  # (F, L)
        self.register_buffer("gcc_cos", torch.tensor(wk[:, None] * np.cos(ang_l), dtype=dtype))
        self.register_buffer("gcc_sin", torch.tensor(wk[:, None] * np.sin(ang_l), dtype=dtype))

    @property
    def n_features(self) -> int:
        return self.cfg.n_features(self.n_mics)

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any,
                              **kwargs: Any) -> None:
        # checkpoints from the conv1d STFT carry its basis: check it is the same function, drop it
        key = prefix + "dft_basis"
        if key in state_dict:
            old = state_dict.pop(key)
            ref = torch.tensor(_legacy_dft_basis(self.cfg), dtype=old.dtype)
            if old.shape != ref.shape or not torch.allclose(old, ref, rtol=0.0, atol=1e-6):
                raise ValueError(f"{key}: the checkpoint's STFT basis {tuple(old.shape)} is not "
                                 f"the Hann DFT basis of {self.cfg}")
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def stft(self, audio: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """audio (b, M, N), N >= n_fft -> (re, im), each (b, M, T, F): the Hann-windowed
        one-sided DFT of frames y_t[n] = audio[..., t hop + n], bins 0 .. F-1."""
        b, M, N = audio.shape
        cfg = self.cfg
        if cfg.n_fft > N:
            raise ValueError(f"need N >= n_fft = {cfg.n_fft} samples, got {N}")
        T = 1 + (N - cfg.n_fft) // cfg.hop
        g, h = self.chunk, cfg.n_fft // 2
        dev = audio.device
        starts = (torch.arange(T, device=dev) * (cfg.hop // g))[:, None]  # (T, 1) chunk index
        # a[n] = y_t[n], n = 1 .. h: h / g chunks of the signal delayed by one sample
        n1 = (N - 1) // g
        x1 = audio[..., 1: 1 + n1 * g].reshape(b, M, n1, g)
        ia = (starts + torch.arange(h // g, device=dev)).reshape(-1)  # (T h / g,)
        a = torch.index_select(x1, 2, ia).reshape(b, M, T, h)
        # r[n] = y_t[n_fft - n], n = 1 .. h: the chunks of y_t[n_fft - h:] last to first,
        # each reversed by the exchange matrix
        n0 = N // g
        x0 = audio[..., : n0 * g].reshape(b, M, n0, g)
        ir = (starts + torch.arange(cfg.n_fft // g - 1, (cfg.n_fft - h) // g - 1, -1,
                                    device=dev)).reshape(-1)
        r = (torch.index_select(x0, 2, ir) @ self.chunk_flip).reshape(b, M, T, h)
        return (a + r) @ self.fold_cos, (a - r) @ self.fold_sin

    def forward(self, audio: torch.Tensor) -> torch.Tensor:
        """audio (b, M, N) -> (b, T, f)."""
        b, M, _ = audio.shape
        re, im = self.stft(audio)  # (b, M, T, F)
        T = re.shape[2]
        power = re * re + im * im
        feats: torch.Tensor | None = None
        if "mel" in self.cfg.feature_set:
            mel = (power @ self.mel_fb).transpose(1, 2)  # (b, T, M, B)
            # log(mel + eps) written as log1p(mel / eps) + log(eps): no tiny additive constant,
            # which the ONNX export's optimizer deletes ("x + 0" rule, |c| <= 1e-8), see the
            # module doc
            eps = self.cfg.log_eps
            feats = (torch.log1p(mel / eps) + math.log(eps)).reshape(b, T, M * self.cfg.n_mels)
            if self.cfg.feature_set == "mel":
                return feats
        pi, pj = self.pair_i, self.pair_j
        ri, ii = torch.index_select(re, 1, pi), torch.index_select(im, 1, pi)  # (b, P, T, F)
        rj, ij = torch.index_select(re, 1, pj), torch.index_select(im, 1, pj)
        cr = ri * rj + ii * ij  # Re(X_i conj X_j)
        ci = ii * rj - ri * ij  # Im(X_i conj X_j)
        # 1 / (|X_i conj X_j| + eps) with |X_i conj X_j| = |X_i| |X_j|, in units of eps so that
        # the floor is 1 (not a tiny constant the export would delete)
        eps = self.cfg.phat_eps
        mag = torch.sqrt(power * (1.0 / eps))  # |X| / sqrt(eps)
        inv = (1.0 / eps) / (torch.index_select(mag, 1, pi) * torch.index_select(mag, 1, pj)
                             + 1.0)
        # cos is even and sin odd in the lag: project on lags 0..K and mirror
        K = self.cfg.gcc_half_lags
        even = (cr * inv) @ self.gcc_cos[:, K:]  # (b, P, T, K + 1), lags 0..K
        odd = (ci * inv) @ self.gcc_sin[:, K + 1:]  # (b, P, T, K), lags 1..K
        gcc = torch.cat([torch.flip(even[..., 1:] + odd, dims=[-1]), even[..., :1],
                         even[..., 1:] - odd], dim=-1)  # (b, P, T, L), lags -K..K
        P, L = gcc.shape[1], gcc.shape[3]
        gcc_feats = gcc.transpose(1, 2).reshape(b, T, P * L)
        if feats is None:
            return gcc_feats
        return torch.cat([feats, gcc_feats], dim=-1)
