"""Selective scan: torch `scan` op vs the sequential reference, causality, gradients."""

from __future__ import annotations

import pytest
import torch

from models.mamba import MambaBlock, selective_scan_hop, selective_scan_ref


@pytest.mark.parametrize("l", [1, 8, 57, 198])
def test_hop_scan_matches_reference(l: int) -> None:
    g = torch.Generator().manual_seed(l)
    b, d, n = 2, 12, 5
    dA = torch.rand(b, l, d, n, generator=g) * 0.5 + 0.5
    dBx = torch.randn(b, l, d, n, generator=g)
    C = torch.randn(b, l, n, generator=g)
    ref = selective_scan_ref(dA, dBx, C)
    hop = selective_scan_hop(dA, dBx, C)
    assert ref.shape == (b, l, d)
    torch.testing.assert_close(hop, ref, rtol=0, atol=1e-5)
    # an explicit recurrence for one channel
    h = torch.zeros(n)
    for t in range(l):
        h = dA[1, t, 3] * h + dBx[1, t, 3]
    assert abs(float(h @ C[1, l - 1]) - float(ref[1, l - 1, 3])) < 1e-4


def test_block_parity_and_causality() -> None:
    torch.manual_seed(0)
    blk = MambaBlock(16, d_state=8).eval()
    x = torch.randn(3, 40, 16)
    with torch.no_grad():
        y_ref = blk(x, "ref")
        y_hop = blk(x, "hop")
        torch.testing.assert_close(y_hop, y_ref, rtol=0, atol=1e-5)
        x2 = x.clone()
        x2[:, 25:] = torch.randn(3, 15, 16)  # change the future only
        y2 = blk(x2, "ref")
    torch.testing.assert_close(y2[:, :25], y_ref[:, :25], rtol=0, atol=1e-6)
    assert not torch.allclose(y2[:, 25:], y_ref[:, 25:])


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(1)
    blk = MambaBlock(8, d_state=4)
    blk(torch.randn(2, 10, 8)).pow(2).mean().backward()
    for name, p in blk.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert float(p.grad.abs().sum()) > 0, name


def test_bad_arguments_raise() -> None:
    with pytest.raises(ValueError, match="d_model"):
        MambaBlock(0)
    with pytest.raises(ValueError, match="scan_impl"):
        MambaBlock(8)(torch.zeros(1, 3, 8), "loop")  # type: ignore[arg-type]
