"""Range calibration: the formula, the fit on validation, the graph surgery (onnxruntime),
and `cuas export range-calibration` end to end on quick benchmarks."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from adapters.arrays import get_array
from cuas.cli import main as cli_main
from models.export import export_onnx
from models.features import FeatureConfig, gcc_half_lags_for
from models.localizer import LocalizerConfig, MambaLocalizer
from models.range_calibration import (
    RAW_OUTPUT,
    RangeCalibration,
    append,
    fit_weight,
    is_calibrated,
    prior_range,
    strip,
)

ARTIFACT = Path(__file__).resolve().parents[2] / "models" / "artifacts" / "localizer.onnx"


def test_apply_keeps_direction_and_pulls_log_range_towards_the_prior() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3)) * 10
    r = np.linalg.norm(p, axis=1)
    assert np.allclose(RangeCalibration(1.0, 12.0).apply(p), p)
    q0 = RangeCalibration(0.0, 12.0).apply(p)
    assert np.allclose(np.linalg.norm(q0, axis=1), 12.0)
    q = RangeCalibration(0.6, 12.0).apply(p)
    rq = np.linalg.norm(q, axis=1)
    assert np.allclose(np.log(rq), 0.6 * np.log(r) + 0.4 * np.log(12.0))
    assert np.allclose(q / rq[:, None], p / r[:, None])  # same unit vectors
    with pytest.raises(ValueError, match="weight"):
        RangeCalibration(1.5, 12.0)
    with pytest.raises(ValueError, match="prior_range_m"):
        RangeCalibration(0.5, 0.0)


def test_prior_range_is_the_geometric_mean() -> None:
    assert prior_range(np.array([4.0, 16.0])) == pytest.approx(8.0)
    with pytest.raises(ValueError, match="positive"):
        prior_range(np.array([]))


def test_fit_keeps_unbiased_estimates_and_shrinks_level_biased_ones() -> None:
    rng = np.random.default_rng(1)
    u = rng.normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = np.exp(rng.normal(np.log(12.0), 0.3, 400))
    truth = u * r[:, None]
    w, table = fit_weight([(truth, truth)], 12.0)
    assert w == 1.0 and table[1.0] == pytest.approx(0.0, abs=1e-9)
    # an unknown source level: each condition's ranges scaled by 10^(-offset/20), offsets +-8 dB
    conds = [(truth * 10 ** (-off / 20), truth) for off in (-8.0, -4.0, 0.0, 4.0, 8.0)]
    w, table = fit_weight(conds, prior_range(r))
    assert 0.0 < w < 1.0
    assert table[w] < table[1.0]
    with pytest.raises(ValueError, match="same shape"):
        fit_weight([(truth[:3], truth)], 12.0)


@pytest.fixture(scope="module")
def tiny_onnx(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny random localizer for the rig, exported with a minimal card."""
    torch.manual_seed(0)
    pos = np.asarray(get_array("mmaud-rig"))
    fcfg = FeatureConfig(feature_set="mel+gcc", gcc_half_lags=gcc_half_lags_for(pos, 48000))
    m = MambaLocalizer(LocalizerConfig(n_mics=4, features=fcfg, d_model=8, n_layers=1,
                                       d_state=4, mlp_hidden=16)).eval()
    m.set_normalisation(np.full(m.frontend.n_features, -5.0), np.ones(m.frontend.n_features),
                        np.array([3.0, -2.0, 8.0]), np.array([6.0, 6.0, 3.0]))
    out = tmp_path_factory.mktemp("range") / "localizer.onnx"
    export_onnx(m, out)
    card = {"fs": 48000, "n_mics": 4, "W_min": 0.1, "W_max": 2.0, "feature_set": "mel+gcc",
            "normalisation": {"pos_mean": [3.0, -2.0, 8.0], "pos_scale": [6.0, 6.0, 3.0]},
            "outputs": {"position": {"dtype": "float32", "shape": [1, 3]}}}
    out.with_suffix(".json").write_text(json.dumps(card))
    return out


def _run(path: Path, x: np.ndarray, a: float) -> np.ndarray:
    s = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return np.asarray(s.run(None, {"audio": x, "alpha": np.array([a], np.float32)})[0])


def test_surgery_matches_the_formula_at_every_length_and_strips_back(
        tiny_onnx: Path, tmp_path: Path) -> None:
    raw = onnx.load(str(tiny_onnx))
    cal = RangeCalibration(0.7, 11.6)
    calibrated = append(raw, cal)
    assert is_calibrated(calibrated) and not is_calibrated(raw)
    assert [o.name for o in calibrated.graph.output] == ["position"]
    assert RAW_OUTPUT in {t for n in calibrated.graph.node for t in n.output}
    path = tmp_path / "cal.onnx"
    onnx.save(calibrated, str(path))
    rng = np.random.default_rng(2)
    for W in (0.1, 0.5, 2.0):
        x = (0.05 * rng.standard_normal((1, 4, int(W * 48000)))).astype(np.float32)
        p_raw, p_cal = _run(tiny_onnx, x, 1.0), _run(path, x, 1.0)
        assert np.abs(p_cal - cal.apply(p_raw)).max() < 1e-4
        assert not np.allclose(p_cal, p_raw)
    assert strip(calibrated).SerializeToString() == raw.SerializeToString()
    again = append(calibrated, RangeCalibration(0.5, 10.0))  # replaces, does not stack
    assert strip(again).SerializeToString() == raw.SerializeToString()
    assert sum(n.name.endswith("/position") for n in again.graph.node) == 1


def test_cli_fits_on_validation_writes_graph_and_card(tiny_onnx: Path, tmp_path: Path) -> None:
    model = tmp_path / "localizer.onnx"
    shutil.copy(tiny_onnx, model)
    shutil.copy(tiny_onnx.with_suffix(".json"), model.with_suffix(".json"))
    common = ["export", "range-calibration", "--model", str(model), "--quick",
              "--cache-dir", str(tmp_path / "cache"), "--fit-stride", "20"]
    rc = cli_main([*common, "--eval-benchmark", "rooftop-test", "--eval-stride", "40"])
    assert rc == 0
    card = json.loads(model.with_suffix(".json").read_text())
    rc_card = card["range_calibration"]
    assert rc_card["fitted_on"] == "rooftop-val-levels"
    assert 0.0 <= rc_card["weight"] <= 1.0 and rc_card["prior_range_m"] > 0
    assert rc_card["surgery_parity_max_abs_m"] < 1e-4
    assert rc_card["E_by_weight"][f"{rc_card['weight']:g}"] == min(rc_card["E_by_weight"].values())
    assert is_calibrated(onnx.load(str(model)))
    ev = card["evaluation"]
    assert ev["benchmark"] == "rooftop-test"
    assert {"mel+gcc", "mel+gcc before range calibration",
            "classical without its range calibration",
            "classical with range from the ground reflection"} <= set(ev)
    assert set(ev["classical with range from the ground reflection"]) == {
        f"W={w:g}" for w in ev["mel+gcc"]["windows_s"]}
    # refitting starts from the raw graph again: same weight, still one calibration
    assert cli_main([*common, "--eval-benchmark", ""]) == 0
    card2 = json.loads(model.with_suffix(".json").read_text())
    assert card2["range_calibration"]["weight"] == rc_card["weight"]
    assert card2["range_calibration"]["replaced_an_earlier_calibration"] is True


def test_cli_refuses_to_fit_on_a_test_benchmark(tiny_onnx: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli_main(["export", "range-calibration", "--model", str(tiny_onnx),
                   "--fit-benchmark", "rooftop-test", "--quick"])
    assert rc != 0
    assert "test" in capsys.readouterr().err


@pytest.mark.skipif(not ARTIFACT.is_file(), reason="shipped artifact missing")
def test_shipped_artifact_carries_its_validation_fitted_calibration() -> None:
    card = json.loads(ARTIFACT.with_suffix(".json").read_text())
    cal = card["range_calibration"]
    assert cal["fitted_on"].startswith("rooftop-val")
    assert is_calibrated(onnx.load(str(ARTIFACT)))
