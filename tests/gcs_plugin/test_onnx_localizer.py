"""OnnxLocalizer on the shipped artifact: every window length in [W_min, W_max], input
validation with errors that name the expectation, and no torch at run time."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.onnx_localizer import OnnxLocalizer
from gcs_plugin.acoustic.registry import LocalizerSpec, make_localizer

ARTIFACT = Path(__file__).resolve().parents[2] / "models" / "artifacts" / "localizer.onnx"


@pytest.fixture(scope="module")
def card() -> dict[str, object]:
    return json.loads(ARTIFACT.with_suffix(".json").read_text())


@pytest.fixture(scope="module")
def geometry(card: dict[str, object]) -> ArrayGeometry:
    return ArrayGeometry(mic_positions=np.asarray(card["mic_positions_m"]), fs=int(card["fs"]),
                         array_id="rig1")


@pytest.fixture(scope="module")
def loc(geometry: ArrayGeometry) -> OnnxLocalizer:
    return OnnxLocalizer(ARTIFACT, geometry)


def _window(W: float, fs: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(np.floor(W * fs))
    t = np.arange(n) / fs
    return (0.01 * rng.standard_normal((4, n)) + 0.03 * np.sin(2 * np.pi * 150 * t)
            ).astype(np.float32)


def test_card_matches_the_contract(card: dict[str, object]) -> None:
    assert card["W_min"] == 0.1 and card["W_max"] == 2.0 and card["n_mics"] == 4
    assert card["fs"] == 48000
    assert ARTIFACT.stat().st_size < 5_000_000


@pytest.mark.parametrize("W", [0.1, 0.17, 0.23, 0.5, 0.999, 1.0, 1.5, 2.0])
def test_every_window_length_gives_a_finite_position(loc: OnnxLocalizer, W: float) -> None:
    p = loc.localize(_window(W, loc.fs), 0.5)
    assert p.shape == (3,) and p.dtype == np.float64 and np.all(np.isfinite(p))


def test_alpha_changes_the_output(loc: OnnxLocalizer) -> None:
    w = _window(1.0, loc.fs, seed=3)
    assert not np.allclose(loc.localize(w, 0.0), loc.localize(w, 1.0))


def test_wrong_channel_count_names_the_expected_shape(loc: OnnxLocalizer) -> None:
    with pytest.raises(ValueError, match=r"M=4"):
        loc.localize(np.zeros((3, 4800), np.float32), 1.0)


def test_nan_is_rejected(loc: OnnxLocalizer) -> None:
    w = _window(0.5, loc.fs)
    w[2, 100] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        loc.localize(w, 1.0)


def test_length_out_of_range_names_the_range(loc: OnnxLocalizer) -> None:
    with pytest.raises(ValueError, match=r"W in \[0.1, 2.0\] s at fs=48000 Hz"):
        loc.localize(np.zeros((4, 2000), np.float32), 1.0)
    with pytest.raises(ValueError, match="alpha"):
        loc.localize(_window(0.5, loc.fs), 1.5)


def test_wrong_rate_or_array_is_rejected_at_construction(geometry: ArrayGeometry) -> None:
    g16 = ArrayGeometry(mic_positions=geometry.mic_positions, fs=16000, array_id="rig1")
    with pytest.raises(ValueError, match="fs=48000 Hz"):
        OnnxLocalizer(ARTIFACT, g16)
    g3 = ArrayGeometry(mic_positions=geometry.mic_positions[:3], fs=48000, array_id="rig1")
    with pytest.raises(ValueError, match="M=4"):
        OnnxLocalizer(ARTIFACT, g3)
    with pytest.raises(FileNotFoundError, match="missing.onnx"):
        OnnxLocalizer(ARTIFACT.parent / "missing.onnx", geometry)


def test_registry_builds_it(geometry: ArrayGeometry) -> None:
    loc = make_localizer(LocalizerSpec("onnx", ARTIFACT), geometry)
    assert isinstance(loc, OnnxLocalizer) and loc.name == "onnx"


def test_runtime_does_not_import_torch() -> None:
    code = ("import sys, gcs_plugin.acoustic.onnx_localizer; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], cwd=ARTIFACT.parents[2]).returncode == 0


def test_a_moved_array_is_rejected_by_a_direction_layer_model(card: dict[str, object],
                                                              geometry: ArrayGeometry) -> None:
    arch = card["architecture"]
    assert isinstance(arch, dict)
    if arch.get("head") != "direction+range":
        pytest.skip("the shipped model has no fixed direction layer")
    moved = np.asarray(geometry.mic_positions).copy()
    moved[0, 0] += 0.05
    with pytest.raises(ValueError, match="differs by up to 0.050 m"):
        OnnxLocalizer(ARTIFACT, ArrayGeometry(mic_positions=moved, fs=48000, array_id="rig1"))
