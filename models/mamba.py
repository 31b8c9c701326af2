"""Selective state-space block (Mamba / S6) in plain PyTorch, CPU only.

Glossary of dimension letters (as in mamba-minimal):
    b  batch size
    l  sequence length (frames)
    d  d_inner, the expanded hidden width (expand * d_model)
    m  d_model, the residual stream width
    n  d_state, the state size per channel
    r  dt_rank, the rank of the Delta projection
    k  d_conv, the depthwise causal convolution kernel

The selective scan (Gu & Dao 2023, Alg. 2):

    Delta = softplus(dt_proj(x_proj_dt(x)))             (b, l, d)
    A     = -exp(A_log)                                   (d, n)
    dA    = exp(Delta * A)          (zero-order hold)     (b, l, d, n)
    dBx   = Delta * B * x                                 (b, l, d, n)
    h_t   = dA_t * h_{t-1} + dBx_t                        (b, d, n)
    y_t   = <h_t, C_t> + D * x_t                          (b, d)

Two implementations of the recurrence h_t, numerically the same function:
`selective_scan_ref` (a Python loop; the reference, also the fastest path
for CPU training) and `selective_scan_hop` (torch's `scan` higher-order
op; the path used for ONNX export, which becomes one ONNX `Scan` node with
a dynamic time axis). `tests/models/test_mamba.py` checks their parity.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn
from torch._higher_order_ops import scan as hop_scan

ScanImpl = Literal["ref", "hop"]


def _scan_step(h: torch.Tensor, xs: tuple[torch.Tensor, torch.Tensor]
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """One recurrence step: h (b, d, n), xs = (dA_t, dBx_t) each (b, d, n)."""
    dA_t, dBx_t = xs
    h_new = dA_t * h + dBx_t
    return h_new, h_new.clone()


def selective_scan_ref(dA: torch.Tensor, dBx: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """Sequential reference scan.

    Args:
        dA: (b, l, d, n) discretised decay exp(Delta A), in (0, 1].
        dBx: (b, l, d, n) discretised input Delta B x.
        C: (b, l, n) output projection.
    Returns:
        y: (b, l, d) = <h_t, C_t> (without the D skip).
    """
    b, l, d, n = dA.shape
    h = dA.new_zeros((b, d, n))
    hs = []
    # unbind (not dA[:, t]): its backward is one stack, not l full-size scatters
    for dA_t, dBx_t in zip(dA.unbind(1), dBx.unbind(1), strict=True):
        h = dA_t * h + dBx_t
        hs.append(h)
    H = torch.stack(hs, dim=1)  # (b, l, d, n)
    return torch.einsum("bldn,bln->bld", H, C)


def selective_scan_hop(dA: torch.Tensor, dBx: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """Same function as `selective_scan_ref`, with torch's `scan` higher-order op.

    Exports (torch.onnx.export(dynamo=True)) to an ONNX `Scan` whose trip count
    follows the dynamic l. Shapes as in `selective_scan_ref`.
    """
    b, l, d, n = dA.shape
    h0 = dA.new_zeros((b, d, n))
    xs = (dA.transpose(0, 1), dBx.transpose(0, 1))  # (l, b, d, n) each
    _, H = hop_scan(_scan_step, h0, xs)  # H: (l, b, d, n)
    return torch.einsum("lbdn,bln->bld", H, C)


class MambaBlock(nn.Module):
    """One Mamba mixer: in_proj -> causal depthwise conv -> SiLU -> S6 -> gate -> out_proj.

    Input and output shape (b, l, m). Causal in l: frame t depends only on frames <= t,
    so padding appended after the valid frames does not change the valid outputs.
    """

    def __init__(self, d_model: int, d_state: int = 16, expand: int = 2, d_conv: int = 4,
                 dt_rank: int | None = None, dt_min: float = 1e-3, dt_max: float = 1e-1) -> None:
        super().__init__()
        if d_model <= 0 or d_state <= 0 or expand <= 0 or d_conv <= 0:
            raise ValueError(
                f"d_model, d_state, expand, d_conv must be positive, got "
                f"{d_model}, {d_state}, {expand}, {d_conv}")
        self.d_model = d_model
        self.d_inner = expand * d_model
        self.d_state = d_state
        self.d_conv = d_conv
        self.dt_rank = dt_rank if dt_rank is not None else math.ceil(d_model / 16)
        d = self.d_inner
        self.in_proj = nn.Linear(d_model, 2 * d, bias=False)
        self.conv1d = nn.Conv1d(d, d, kernel_size=d_conv, groups=d, bias=True)
        self.x_proj = nn.Linear(d, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, d, bias=True)
        # Delta initialised log-uniform in [dt_min, dt_max] (Mamba reference init).
        dt = torch.exp(torch.rand(d) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))  # softplus^-1
        A = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(d, 1)  # (d, n) S4D-real
        self.A_log = nn.Parameter(torch.log(A))
        self.D = nn.Parameter(torch.ones(d))
        self.out_proj = nn.Linear(d, d_model, bias=False)

    def forward(self, x: torch.Tensor, scan_impl: ScanImpl = "ref") -> torch.Tensor:
        """x: (b, l, m) -> (b, l, m)."""
        l = x.shape[1]
        xr = self.in_proj(x)  # (b, l, 2d)
        xi, res = xr.chunk(2, dim=-1)  # (b, l, d) each
        xc = self.conv1d(F.pad(xi.transpose(1, 2), (self.d_conv - 1, 0)))  # (b, d, l) causal
        xc = F.silu(xc[:, :, :l].transpose(1, 2))  # (b, l, d)
        y = self.ssm(xc, scan_impl)
        return self.out_proj(y * F.silu(res))

    def ssm(self, x: torch.Tensor, scan_impl: ScanImpl) -> torch.Tensor:
        """The selective SSM: x (b, l, d) -> y (b, l, d)."""
        A = -torch.exp(self.A_log)  # (d, n)
        dbc = self.x_proj(x)  # (b, l, r + 2n)
        dt, B, C = torch.split(dbc, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        delta = F.softplus(self.dt_proj(dt))  # (b, l, d)
        dA = torch.exp(delta.unsqueeze(-1) * A)  # (b, l, d, n)
        dBx = (delta * x).unsqueeze(-1) * B.unsqueeze(2)  # (b, l, d, n)
        if scan_impl == "ref":
            y = selective_scan_ref(dA, dBx, C)
        elif scan_impl == "hop":
            y = selective_scan_hop(dA, dBx, C)
        else:
            raise ValueError(f"scan_impl must be 'ref' or 'hop', got {scan_impl!r}")
        return y + x * self.D
