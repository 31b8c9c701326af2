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

With `sigma_head` ("direction+range" only) a second MLP gives the model's own 1-sigma
errors, heteroscedastic, from what the window shows (no gradient reaches the position
path: its inputs are detached):

    [sigma_u, sigma_log_range] = exp(clip(MLP_s([Pool(LN(Y)), u, g, ln l, h])))   (b, 2)

with g (b, P) the heights of the frame-averaged GCC-PHAT peaks (`GccDirection.peaks`),
l the valid frame count and h the range head's standardised output; sigma_u (rad) is the
per-axis std of the direction error in the plane perpendicular to the true direction,
sigma_log_range the std of ln(r_hat / r_true) (the conventions of
`gcs_plugin.acoustic.uncertainty`), clipped to that module's bounds. They are trained by
the Gaussian negative log-likelihood of the detached residuals (`sigma_nll`).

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
SIGMA_U_BOUNDS = (1e-3, 0.6)  # rad; = gcs_plugin.acoustic.uncertainty's clip
SIGMA_LOGR_BOUNDS = (0.02, 3.0)  # = gcs_plugin.acoustic.uncertainty's clip
SIGMA_U_INIT, SIGMA_LOGR_INIT = 0.02, 0.3  # the sigma head's starting output
SIGMA_HIDDEN = 64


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
        sigma_head: also output sigma_u and sigma_log_range ("direction+range" only).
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
    sigma_head: bool = False

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if self.sigma_head and self.head != "direction+range":
            raise ValueError(f"sigma_head needs head 'direction+range', got {self.head!r}")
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
        self.sigma_net: nn.Sequential | None = None
        if cfg.sigma_head and self.direction is not None:
            n_s = cfg.d_model + 3 + self.direction.n_pairs + 2
            self.sigma_net = nn.Sequential(nn.Linear(n_s, SIGMA_HIDDEN), nn.GELU(),
                                           nn.Linear(SIGMA_HIDDEN, 2))
            with torch.no_grad():
                last = self.sigma_net[2]
                assert isinstance(last, nn.Linear)
                last.weight.mul_(0.1)
                last.bias.copy_(torch.tensor([math.log(SIGMA_U_INIT), math.log(SIGMA_LOGR_INIT)]))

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
        return self.forward_features_with_sigma(feats, alpha, n_valid, scan_impl)[0]

    def forward_with_sigma(self, audio: torch.Tensor, alpha: torch.Tensor,
                           scan_impl: ScanImpl = "ref"
                           ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """audio (b, M, N), alpha (b,) -> ((b, 3) metres, (b, 2) [sigma_u rad,
        sigma_log_range] or None without a sigma head)."""
        return self.forward_features_with_sigma(self.frontend(audio), alpha, None, scan_impl)

    def forward_features_with_sigma(self, feats: torch.Tensor, alpha: torch.Tensor,
                                    n_valid: torch.Tensor | None = None,
                                    scan_impl: ScanImpl = "ref"
                                    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """As `forward_features`, and the sigma head's (b, 2) [sigma_u, sigma_log_range]
        (None without one)."""
        u, heights = None, None
        if self.direction is not None:
            u, heights = self.direction.forward_with_heights(
                feats[..., feats.shape[-1] - self.direction.n_features:], n_valid)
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
        if self.sigma_net is None or u is None or heights is None:
            return self.readout(pooled, u), None
        h = self.head(torch.cat([pooled, u], dim=-1))  # (b, 1) standardised ln range
        if n_valid is None:
            n_frames = torch.ones_like(feats[:, :, 0]).sum(dim=1, keepdim=True)  # (b, 1)
        else:
            n_frames = n_valid.to(feats.dtype)[:, None]
        z = torch.cat([pooled.detach(), u, heights, torch.log(n_frames.clamp_min(1.0)),
                       h.detach()], dim=-1)
        raw = self.sigma_net(z)  # (b, 2) ln sigmas
        lo = torch.tensor([math.log(SIGMA_U_BOUNDS[0]), math.log(SIGMA_LOGR_BOUNDS[0])])
        hi = torch.tensor([math.log(SIGMA_U_BOUNDS[1]), math.log(SIGMA_LOGR_BOUNDS[1])])
        sig = torch.exp(torch.maximum(torch.minimum(raw, hi), lo))
        return self._position_from_h(h, u), sig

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
        return self._position_from_h(self.head(torch.cat([pooled, u], dim=-1)), u)

    def _position_from_h(self, h: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """(b, 1) standardised ln range and (b, 3) directions -> (b, 3) metres."""
        assert self.direction is not None
        r = torch.exp((h * self.range_log_std + self.range_log_mean).clamp(LOG_R_MIN, LOG_R_MAX))
        return self.direction.centre + r * u


def sigma_nll(p: torch.Tensor, sigma: torch.Tensor, target: torch.Tensor,
              centre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussian negative log-likelihoods (mean over the batch, constants dropped) of the
    detached residuals under the sigma head's output.

    Args:
        p: (b, 3) estimates, m. sigma: (b, 2) [sigma_u rad, sigma_log_range].
        target: (b, 3) truth, m. centre: (3,) array centroid, m.

    Returns:
        (direction NLL, log-range NLL): theta^2 / (2 sigma_u^2) + 2 ln sigma_u (the angle
        to the truth, isotropic 2-D tangent-plane Gaussian) and e^2 / (2 s^2) + ln s with
        e = ln(r_hat / r_true).
    """
    d_hat = (p - centre).detach()
    d_true = target - centre
    r_hat = torch.linalg.norm(d_hat, dim=-1).clamp_min(1e-6)
    r_true = torch.linalg.norm(d_true, dim=-1).clamp_min(1e-6)
    cos = ((d_hat * d_true).sum(-1) / (r_hat * r_true)).clamp(-1.0, 1.0)
    theta = torch.atan2(torch.sqrt((1 - cos * cos).clamp_min(0.0)), cos)
    e = torch.log(r_hat / r_true)
    su, sr = sigma[:, 0], sigma[:, 1]
    nll_u = (theta**2 / (2 * su**2) + 2 * torch.log(su)).mean()
    nll_r = (e**2 / (2 * sr**2) + torch.log(sr)).mean()
    return nll_u, nll_r


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
