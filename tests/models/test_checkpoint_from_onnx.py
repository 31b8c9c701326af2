"""Recovering the torch localizer from the shipped ONNX artifact (models.checkpoint_from_onnx)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from gcs_plugin.artifacts import LOCALIZER_ONNX
from models.checkpoint_from_onnx import main, model_from_onnx, parity_with_onnx
from models.train_localizer import load_checkpoint


def test_recovered_checkpoint_matches_the_shipped_onnx(tmp_path: Path) -> None:
    out = tmp_path / "ck.pt"
    assert main(["--out", str(out)]) == 0
    model, ck = load_checkpoint(out)
    assert parity_with_onnx(model, LOCALIZER_ONNX, windows_s=(0.3,), seed=3) < 1e-3
    assert ck["recovered_from_onnx"] == str(LOCALIZER_ONNX)


def test_a_wrong_weight_fails_parity() -> None:
    card = json.loads(LOCALIZER_ONNX.with_suffix(".json").read_text())
    model, _ = model_from_onnx(LOCALIZER_ONNX, card)
    with torch.no_grad():  # a transposition mistake of this kind must not pass the check
        w = model.blocks[0].out_proj.weight
        w.copy_(torch.tensor(np.roll(w.numpy(), 1, axis=0)))
    assert parity_with_onnx(model, LOCALIZER_ONNX, windows_s=(0.3,)) > 1e-2


def test_missing_onnx_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(SystemExit):
        main(["--onnx", str(tmp_path / "none.onnx"), "--out", str(tmp_path / "ck.pt")])
