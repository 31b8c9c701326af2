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
    p  = MLP(Pool(LN(Y))) * pos_scale + pos_mean     (b, 3) ENU metres   (head "position")

With head "direction+range" the direction comes from a fixed layer on the GCC-PHAT
features (`models.direction.GccDirection`: frame-averaged GCC peak lags, plane-wave
least squares) and the network gives only the range:

    u  = GccDirection(features)               (b, 3) unit vectors, no parameters
    r  = exp(MLP([Pool(LN(Y)), u]) * range_log_std + range_log_mean)     (b,) metres
    p  = centre + r u                          (b, 3) ENU metres

Pool is the mean over valid frames (a mask from per-window frame counts);
the Mamba blocks are causal, so frames after the valid ones (padding) change
nothing before the pool. The feature standardisation and the output scaling
are buffers fitted on the training set, so the graph consumes full-scale
audio and outputs metres.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from models.direction import GccDirection
from models.features import FeatureConfig, FrontEnd
from models.mamba import MambaBlock, ScanImpl

HEADS = ("position", "direction+range")
LOG_R_MIN, LOG_R_MAX = math.log(0.5), math.log(1000.0)  # ln range clip of the range head, m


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
        head: "position" (the MLP gives p) or "direction+range" (the direction from the
            fixed GCC layer, the MLP gives log range; needs GCC features and mic_positions).
        mic_positions: (M, 3) m of the training array ("direction+range" only).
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
    head: str = "position"
    mic_positions: tuple[tuple[float, ...], ...] = ()

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if self.head == "direction+range":
            if "gcc" not in self.features.feature_set:
                raise ValueError(f"head 'direction+range' needs GCC features, got feature set "
                                 f"{self.features.feature_set!r}")
            if np.asarray(self.mic_positions).shape != (self.n_mics, 3):
                raise ValueError(f"head 'direction+range' needs mic_positions of shape "
                                 f"({self.n_mics}, 3), got {np.asarray(self.mic_positions).shape}")

    def to_json_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["features"] = self.features.to_json_dict()
        return d

    @classmethod
    def from_json_dict(cls, d: dict[str, Any]) -> LocalizerConfig:
        fd = {k: v for k, v in d["features"].items() if k != "n_bins"}
        rest = {k: v for k, v in d.items() if k not in ("features", "mic_positions")}
        mics = tuple(tuple(float(x) for x in row) for row in d.get("mic_positions", ()))
        return cls(features=FeatureConfig(**fd), mic_positions=mics, **rest)


class MambaLocalizer(nn.Module):
    """Audio window + alpha -> position. See the module docstring for the equations."""

    feat_mean: torch.Tensor
    feat_std: torch.Tensor
    pos_mean: torch.Tensor
    pos_scale: torch.Tensor
    range_log_mean: torch.Tensor  # "direction+range" head only
    range_log_std: torch.Tensor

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
        self.direction: GccDirection | None = None
        n_out, n_in = 3, cfg.d_model
        if cfg.head == "direction+range":
            self.direction = GccDirection(np.asarray(cfg.mic_positions),
                                          cfg.features.gcc_half_lags, cfg.features.fs)
            self.register_buffer("range_log_mean", torch.zeros(()))
            self.register_buffer("range_log_std", torch.ones(()))
            n_out, n_in = 1, cfg.d_model + 3
        self.head = nn.Sequential(nn.Linear(n_in, cfg.mlp_hidden), nn.GELU(),
                                  nn.Linear(cfg.mlp_hidden, n_out))

    def set_normalisation(self, feat_mean: np.ndarray, feat_std: np.ndarray,
                          pos_mean: np.ndarray, pos_scale: np.ndarray,
                          range_log_stats: tuple[float, float] | None = None) -> None:
        """Fit-time constants: feature mean/std (f,), position mean/scale (3,) metres and,
        for the "direction+range" head, mean and std of ln(range / 1 m) (ValueError if
        missing)."""
        if self.direction is not None:
            if range_log_stats is None:
                raise ValueError("head 'direction+range' needs range_log_stats (mean, std of "
                                 "ln range)")
            with torch.no_grad():
                self.range_log_mean.fill_(float(range_log_stats[0]))
                self.range_log_std.fill_(max(float(range_log_stats[1]), 1e-3))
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
        u = self.direction_of(feats, n_valid)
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
        return self.readout(pooled, u)

    def direction_of(self, feats: torch.Tensor, n_valid: torch.Tensor | None = None
                     ) -> torch.Tensor | None:
        """feats (b, l, f) raw front-end features -> (b, 3) unit vectors of the fixed GCC
        direction layer ("direction+range" head), or None ("position" head)."""
        if self.direction is None:
            return None
        return self.direction(feats[..., feats.shape[-1] - self.direction.n_features:], n_valid)

    def readout(self, pooled: torch.Tensor, u: torch.Tensor | None) -> torch.Tensor:
        """pooled (b, m) tokens and the layer's directions u (b, 3) (None for the "position"
        head) -> (b, 3) metres."""
        if self.direction is None or u is None:
            return self.head(pooled) * self.pos_scale + self.pos_mean
        h = self.head(torch.cat([pooled, u], dim=-1))  # (b, 1)
        r = torch.exp((h * self.range_log_std + self.range_log_mean).clamp(LOG_R_MIN, LOG_R_MAX))
        return self.direction.centre + r * u


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
