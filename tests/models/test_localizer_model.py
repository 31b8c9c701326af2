"""The localizer network: masked pooling over padded frames, alpha control, size."""

from __future__ import annotations

import numpy as np
import torch

from models.features import FeatureConfig, gcc_half_lags_for
from models.localizer import LocalizerConfig, MambaLocalizer, count_parameters

POS = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])


def _model(feature_set: str = "mel+gcc") -> MambaLocalizer:
    K = gcc_half_lags_for(POS, 48000) if feature_set == "mel+gcc" else 0
    cfg = LocalizerConfig(n_mics=4, features=FeatureConfig(feature_set=feature_set,
                                                           gcc_half_lags=K),
                          d_model=32, d_state=8)
    torch.manual_seed(0)
    return MambaLocalizer(cfg).eval()


def test_padding_after_valid_frames_changes_nothing() -> None:
    m = _model()
    f = m.frontend.n_features
    feats = torch.randn(2, 30, f)
    alpha = torch.tensor([0.3, 1.0])
    with torch.no_grad():
        short = m.forward_features(feats[:1, :12], alpha[:1])
        padded = feats.clone()
        padded[0, 12:] = 100.0
        both = m.forward_features(padded, alpha, n_valid=torch.tensor([12, 30]))
        full = m.forward_features(feats[1:], alpha[1:])
    torch.testing.assert_close(both[0], short[0], rtol=0, atol=1e-5)
    torch.testing.assert_close(both[1], full[0], rtol=0, atol=1e-5)


def test_alpha_zero_bypasses_the_mamba_blocks() -> None:
    m = _model()
    audio = 0.01 * torch.randn(1, 4, 11040)
    with torch.no_grad():
        a0 = m(audio, torch.tensor([0.0]))
        a1 = m(audio, torch.tensor([1.0]))
        for p in m.blocks.parameters():
            p.add_(0.5)
        b0 = m(audio, torch.tensor([0.0]))
        b1 = m(audio, torch.tensor([1.0]))
    torch.testing.assert_close(a0, b0)
    assert not torch.allclose(a1, b1)


def test_output_scaling_outputs_metres() -> None:
    m = _model("mel")
    m.set_normalisation(np.zeros(m.frontend.n_features), np.ones(m.frontend.n_features),
                        np.array([5.0, -3.0, 10.0]), np.array([2.0, 2.0, 1.0]))
    with torch.no_grad():
        for p in m.head[-1].parameters():
            p.zero_()
        out = m(torch.zeros(1, 4, 4800), torch.tensor([1.0]))
    torch.testing.assert_close(out, torch.tensor([[5.0, -3.0, 10.0]]))


def test_model_is_small() -> None:
    n_gcc = count_parameters(_model("mel+gcc"))
    n_mel = count_parameters(_model("mel"))
    assert n_mel < n_gcc < 300_000
