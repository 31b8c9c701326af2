"""A fixed (not learned) direction layer on the front-end's GCC-PHAT features.

The learned localizer's weakest part was its direction (median 4.9 deg off on
rooftop-test, against 0.44 deg for the classical localizer; docs/models.md). A
direction is what GCC-PHAT delays give exactly, so the `direction+range` head of
`models.localizer.MambaLocalizer` takes it from this layer, inside the ONNX graph,
and the network learns only the range, the part no closed form gives.

Per window:

1. G_p(lag) = mean over the valid frames of the frame's GCC-PHAT of pair p at the
   integer lags -K..K (the `gcc` features before standardisation);
2. the peak lag of each pair, refined by the parabola through the peak and its two
   neighbours (offset clipped to +-0.5 sample): lag_p, samples;
3. a far-field plane-wave least-squares fit: the GCC peak of pair (i, j) lies at
   (t_i - t_j) fs = (m_j - m_i) . u fs / c (`models.features`), so with
   A = [m_j - m_i] (P, 3), u = pinv(A) lag c / fs, then normalised. The fit's scale
   (c) cancels in the normalisation; a non-planar array (the mmaud-rig's corners are
   +-0.1 m in z) resolves up from down.

Measured before it was built in (rooftop-val-rot, every 80th truth row, 104
windows): median 0.29 / 0.35 deg (p90 1.21 / 1.03) at W = 0.23 / 1 s, against
0.46 / 0.39 deg (p90 12.3 / 1.6) for the classical localizer on the same windows.

Glossary: b windows, l frames, P pairs, L = 2K + 1 lags.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from models.features import SPEED_OF_SOUND, mic_pairs


class GccDirection(nn.Module):
    """GCC-PHAT frames (b, l, P L) + valid frame counts -> unit vectors (b, 3).

    Args:
        mic_positions: (M, 3) m, the array the model is trained for.
        half_lags: K, lags -K..K per pair in the features.
        fs: sample rate, Hz.
    """

    pinv: torch.Tensor
    centre: torch.Tensor

    def __init__(self, mic_positions: np.ndarray, half_lags: int, fs: int) -> None:
        super().__init__()
        pos = np.asarray(mic_positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 3:
            raise ValueError(f"mic_positions must have shape (M>=3, 3), got {pos.shape}")
        if half_lags < 1:
            raise ValueError(f"half_lags must be >= 1, got {half_lags}")
        pairs = mic_pairs(pos.shape[0])
        A = np.array([pos[j] - pos[i] for i, j in pairs])  # (P, 3)
        if np.linalg.matrix_rank(A) < 3:
            raise ValueError("the array's mic-pair vectors do not span 3D (a linear or planar "
                             "array cannot tell up from down); this layer needs a 3D array")
        self.n_pairs = len(pairs)
        self.half_lags = int(half_lags)
        # u = pinv(A) @ lag * c / fs: fold c / fs into the matrix (the scale cancels anyway)
        self.register_buffer("pinv", torch.tensor(np.linalg.pinv(A).T * SPEED_OF_SOUND / fs,
                                                  dtype=torch.float32))  # (P, 3)
        self.register_buffer("centre", torch.tensor(pos.mean(axis=0), dtype=torch.float32))

    @property
    def n_features(self) -> int:
        """P L: GCC features per frame the layer reads (the last ones of a frame's features)."""
        return self.n_pairs * (2 * self.half_lags + 1)

    def peak_lags(self, gcc: torch.Tensor, n_valid: torch.Tensor | None = None) -> torch.Tensor:
        """gcc (b, l, P L) -> (b, P) sub-sample peak lags of the frame-averaged GCC, samples."""
        return self.peaks(gcc, n_valid)[0]

    def peaks(self, gcc: torch.Tensor, n_valid: torch.Tensor | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
        """gcc (b, l, P L) -> ((b, P) sub-sample peak lags, samples; (b, P) heights of the
        frame-averaged GCC at its peaks: how dominant each pair's delay is)."""
        b, l, f = gcc.shape
        P, L = self.n_pairs, 2 * self.half_lags + 1
        if f != self.n_features:
            raise ValueError(f"expected {P} x {L} = {P * L} GCC features per frame, got {f}")
        g = gcc.reshape(b, l, P, L)
        if n_valid is None:
            G = g.mean(dim=1)
        else:
            mask = (torch.arange(l, device=g.device)[None, :] < n_valid[:, None]).to(g.dtype)
            G = (g * mask[:, :, None, None]).sum(1) / mask.sum(1).clamp_min(1.0)[:, None, None]
        k = torch.argmax(G, dim=-1, keepdim=True).clamp(1, L - 2)  # (b, P, 1)
        ym = torch.gather(G, -1, k - 1)
        y0 = torch.gather(G, -1, k)
        yp = torch.gather(G, -1, k + 1)
        den = ym - 2.0 * y0 + yp
        # a peak has den < 0; a flat top (den = 0) gets no offset
        off = torch.where(den < 0, 0.5 * (ym - yp) / torch.where(den < 0, den, -1.0),
                          torch.zeros_like(den))
        off = off.clamp(-0.5, 0.5)
        return (k.to(G.dtype) - self.half_lags + off).squeeze(-1), y0.squeeze(-1)

    def forward(self, gcc: torch.Tensor, n_valid: torch.Tensor | None = None) -> torch.Tensor:
        """gcc (b, l, P L) GCC-PHAT features, n_valid (b,) or None -> (b, 3) unit vectors
        from the array centroid towards the source (no gradient flows through the argmax)."""
        return self.forward_with_heights(gcc, n_valid)[0]

    def forward_with_heights(self, gcc: torch.Tensor, n_valid: torch.Tensor | None = None
                             ) -> tuple[torch.Tensor, torch.Tensor]:
        """As `forward`, and the (b, P) GCC peak heights of `peaks`."""
        lags, heights = self.peaks(gcc, n_valid)
        u = lags @ self.pinv  # (b, 3)
        return u / torch.linalg.norm(u, dim=-1, keepdim=True).clamp_min(1e-6), heights
