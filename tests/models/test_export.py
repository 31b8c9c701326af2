"""Export: torch vs onnxruntime parity at every window length, a dynamic sample axis (one
ONNX Scan), and the `cuas export localizer` command writing a card."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from cuas.cli import main as cli_main
from models.export import PARITY_TOL_M, parity
from models.features import FeatureConfig, gcc_half_lags_for
from models.localizer import LocalizerConfig, MambaLocalizer
from models.train_localizer import save_checkpoint

POS = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> tuple[MambaLocalizer, Path]:
    """A tiny random model exported by `cuas export localizer` (one export for all tests)."""
    torch.manual_seed(0)
    fcfg = FeatureConfig(feature_set="mel+gcc", gcc_half_lags=gcc_half_lags_for(POS, 48000))
    m = MambaLocalizer(LocalizerConfig(n_mics=4, features=fcfg, d_model=16, n_layers=2,
                                       d_state=4, mlp_hidden=32)).eval()
    rng = np.random.default_rng(0)
    m.set_normalisation(rng.normal(-5, 1, m.frontend.n_features),
                        rng.uniform(0.5, 2, m.frontend.n_features),
                        np.array([3.0, -2.0, 8.0]), np.array([4.0, 4.0, 2.0]))
    tmp = tmp_path_factory.mktemp("onnx")
    ck = tmp / "stage2_best.pt"
    save_checkpoint(ck, m, {"args": {"stage": 2, "seed": 3, "train_benchmark": "x"},
                            "mic_positions": POS.tolist(), "step": 10, "val_E": 1.5,
                            "wall_s": 12.0})
    out = tmp / "art" / "localizer.onnx"
    rc = cli_main(["export", "localizer", "--checkpoint", str(ck), "--out", str(out),
                   "--eval-benchmark", ""])
    assert rc == 0
    return m, out


def test_parity_at_every_window_length(tiny: tuple[MambaLocalizer, Path]) -> None:
    m, path = tiny
    par = parity(m, path)
    assert set(par) == {"W=0.1", "W=0.23", "W=0.5", "W=1", "W=2"}
    assert max(par.values()) < PARITY_TOL_M, par


def test_sample_axis_is_dynamic_and_scan_is_one_node(tiny: tuple[MambaLocalizer, Path]) -> None:
    m, path = tiny
    g = onnx.load(str(path))
    ops = [n.op_type for n in g.graph.node]
    assert ops.count("Scan") == 2  # one per Mamba block
    dims = g.graph.input[0].type.tensor_type.shape.dim
    assert dims[2].dim_param != "" and dims[2].dim_value == 0  # symbolic N
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(5)
    base = (0.02 * rng.standard_normal((1, 4, 96000))).astype(np.float32)
    outs = []
    for n in (4800, 4801, 11040, 50000, 96000):  # odd lengths too
        x = base[:, :, :n]
        got = sess.run(None, {"audio": x, "alpha": np.array([1.0], np.float32)})[0]
        with torch.no_grad():
            ref = m(torch.from_numpy(x), torch.tensor([1.0])).numpy()
        np.testing.assert_allclose(got, ref, atol=PARITY_TOL_M)
        outs.append(got)
    assert len({tuple(np.round(o[0], 6)) for o in outs}) >= 4  # the length matters


def test_silent_and_quiet_audio_match_torch(tiny: tuple[MambaLocalizer, Path]) -> None:
    """The log-Mel and PHAT floors (1e-10, 1e-8) survive the export: an optimiser rule that
    deletes "x + c" for |c| <= 1e-8 once made a silent microphone give NaN in onnxruntime."""
    m, path = tiny
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(7)
    quiet = (1e-6 * rng.standard_normal((1, 4, 11040))).astype(np.float32)  # Mel power ~ eps
    one_silent = (0.01 * rng.standard_normal((1, 4, 11040))).astype(np.float32)
    one_silent[:, 2] = 0.0
    for x in (np.zeros((1, 4, 11040), np.float32), quiet, one_silent):
        got = sess.run(None, {"audio": x, "alpha": np.array([1.0], np.float32)})[0]
        with torch.no_grad():
            ref = m(torch.from_numpy(x), torch.tensor([1.0])).numpy()
        assert np.all(np.isfinite(got)), got
        np.testing.assert_allclose(got, ref, atol=PARITY_TOL_M)


def test_cli_export_writes_card(tiny: tuple[MambaLocalizer, Path]) -> None:
    _, out = tiny
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["fs"] == 48000 and card["n_mics"] == 4
    assert card["W_min"] == 0.1 and card["W_max"] == 2.0
    assert card["frames"] == {"W_min": 8, "W_max": 198}
    assert card["feature_set"] == "mel+gcc" and card["features"]["gcc_half_lags"] == 119
    assert card["training"]["seed"] == 3 and card["mic_positions_m"] == POS.tolist()
    assert max(card["parity_max_abs_m"].values()) < PARITY_TOL_M
    assert card["inputs"]["audio"]["shape"] == [1, 4, "N"]


def test_cli_export_missing_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                       ) -> None:
    rc = cli_main(["export", "localizer", "--checkpoint", str(tmp_path / "none.pt")])
    assert rc == 2 and "none.pt" in capsys.readouterr().err
