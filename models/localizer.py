"""The Mamba localizer f_Theta (paper Sec. III-D).

Glossary of dimension letters:
    b  batch size
    M  microphones
    N  samples of the window
    l  frames (T of `models.features`)
    f  features per frame
    m  d_model, the token width

    audio (b, M, N) -> FrontEnd -> (b, l, f) -> standardise -> Embed -> Z (b, l, m)
    Y <- Y + Dropout(Mamba(LN(Y)))            L residual blocks, Y_0 = Z
    Y  = (1 - alpha) Z + alpha Y_mb           feature control, alpha (b,)
    p  = MLP(Pool(LN(Y))) * pos_scale + pos_mean     (b, 3) ENU metres

Pool is the mean over valid frames (a mask from per-window frame counts);
the Mamba blocks are causal, so frames after the valid ones (padding) change
nothing before the pool. The feature standardisation and the output scaling
are buffers fitted on the training set, so the graph consumes full-scale
audio and outputs metres.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from models.features import FeatureConfig, FrontEnd
from models.mamba import MambaBlock, ScanImpl


@dataclass(frozen=True)
class LocalizerConfig:
    """Architecture (written into the model card).

    Attributes:
        n_mics: M.
        features: the front-end parameters.
        d_model: token width m.
        n_layers: number of residual Mamba blocks L.
        d_state: SSM state size n.
        expand: d_inner = expand * d_model.
        d_conv: causal depthwise conv kernel.
        dropout: dropout on each block's output (training only).
        mlp_hidden: hidden width of the output MLP.
    """

    n_mics: int
    features: FeatureConfig
    d_model: int = 64
    n_layers: int = 2
    d_state: int = 16
    expand: int = 2
    d_conv: int = 4
    dropout: float = 0.1
    mlp_hidden: int = 128

    def to_json_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["features"] = self.features.to_json_dict()
        return d

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> LocalizerConfig:
        fd = {k: v for k, v in d["features"].items() if k != "n_bins"}
        rest = {k: v for k, v in d.items() if k != "features"}
        return cls(features=FeatureConfig(**fd), **rest)


class MambaLocalizer(nn.Module):
    """Audio window + alpha -> position. See the module docstring for the equations."""

    feat_mean: torch.Tensor
    feat_std: torch.Tensor
    pos_mean: torch.Tensor
    pos_scale: torch.Tensor

    def __init__(self, cfg: LocalizerConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.frontend = FrontEnd(cfg.features, cfg.n_mics)
        nf = self.frontend.n_features
        self.register_buffer("feat_mean", torch.zeros(nf))
        self.register_buffer("feat_std", torch.ones(nf))
        self.register_buffer("pos_mean", torch.zeros(3))
        self.register_buffer("pos_scale", torch.ones(3))
        self.embed = nn.Linear(nf, cfg.d_model)
        self.norms = nn.ModuleList([nn.LayerNorm(cfg.d_model) for _ in range(cfg.n_layers)])
        self.blocks = nn.ModuleList([
            MambaBlock(cfg.d_model, d_state=cfg.d_state, expand=cfg.expand, d_conv=cfg.d_conv)
            for _ in range(cfg.n_layers)])
        self.drop = nn.Dropout(cfg.dropout)
        self.norm_f = nn.LayerNorm(cfg.d_model)
        self.head = nn.Sequential(nn.Linear(cfg.d_model, cfg.mlp_hidden), nn.GELU(),
                                  nn.Linear(cfg.mlp_hidden, 3))

    def set_normalisation(self, feat_mean: np.ndarray, feat_std: np.ndarray,
                          pos_mean: np.ndarray, pos_scale: np.ndarray) -> None:
        """Fit-time constants: feature mean/std (f,), position mean/scale (3,) metres."""
        with torch.no_grad():
            self.feat_mean.copy_(torch.as_tensor(feat_mean, dtype=torch.float32))
            self.feat_std.copy_(torch.as_tensor(np.maximum(feat_std, 1e-3), dtype=torch.float32))
            self.pos_mean.copy_(torch.as_tensor(pos_mean, dtype=torch.float32))
            self.pos_scale.copy_(torch.as_tensor(np.maximum(pos_scale, 1e-3),
                                                 dtype=torch.float32))

    def forward(self, audio: torch.Tensor, alpha: torch.Tensor,
                scan_impl: ScanImpl = "ref") -> torch.Tensor:
        """audio (b, M, N) float32 full scale, alpha (b,) in [0, 1] -> (b, 3) metres."""
        return self.forward_features(self.frontend(audio), alpha, None, scan_impl)

    def forward_features(self, feats: torch.Tensor, alpha: torch.Tensor,
                         n_valid: torch.Tensor | None = None,
                         scan_impl: ScanImpl = "ref") -> torch.Tensor:
        """feats (b, l, f) from `FrontEnd`, alpha (b,), n_valid (b,) frame counts or None
        (all l valid) -> (b, 3) metres."""
        x = (feats - self.feat_mean) / self.feat_std
        Z = self.embed(x)  # (b, l, m)
        Y = Z
        for norm, block in zip(self.norms, self.blocks, strict=True):
            Y = Y + self.drop(block(norm(Y), scan_impl))
        a = alpha.reshape(-1, 1, 1)
        Y = self.norm_f((1.0 - a) * Z + a * Y)
        if n_valid is None:
            pooled = Y.mean(dim=1)  # (b, m)
        else:
            mask = (torch.arange(Y.shape[1], device=Y.device)[None, :]
                    < n_valid[:, None]).to(Y.dtype)  # (b, l)
            pooled = (Y * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp_min(1.0)
        return self.head(pooled) * self.pos_scale + self.pos_mean


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
