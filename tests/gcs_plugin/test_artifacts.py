"""gcs_plugin.artifacts: the shipped models' paths, the one ONNX session set-up, the card I/O."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_plugin.artifacts import (
    ACTOR_ONNX,
    ARTIFACTS_DIR,
    LOCALIZER_CARD_KEYS,
    LOCALIZER_ONNX,
    onnx_session,
    read_card,
    write_card,
)


def test_default_paths_are_the_shipped_files() -> None:
    assert Path(__file__).resolve().parents[2] / "models" / "artifacts" == ARTIFACTS_DIR
    for model in (LOCALIZER_ONNX, ACTOR_ONNX):
        assert model.is_file(), model
        assert read_card(model), model


def test_write_card_makes_plain_json_and_read_card_reads_it_back(tmp_path: Path) -> None:
    card = {"W_min": np.float32(0.25), "n_mics": np.int64(4), "fs": 48000,
            "loss": float("nan"), "best": [np.float64(np.inf), 1.5],
            "mic_positions": np.eye(2), "source": tmp_path / "x.pt", 3: "int key"}
    path = write_card(tmp_path / "sub" / "model.onnx", card)
    assert path == tmp_path / "sub" / "model.json"
    raw = path.read_text()
    assert "NaN" not in raw and "Infinity" not in raw
    got = read_card(tmp_path / "sub" / "model.onnx", required=("W_min", "fs"))
    assert got == {"W_min": 0.25, "n_mics": 4, "fs": 48000, "loss": None, "best": [None, 1.5],
                   "mic_positions": [[1.0, 0.0], [0.0, 1.0]], "source": str(tmp_path / "x.pt"),
                   "3": "int key"}
    assert json.loads(raw) == got


def test_read_card_names_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="model.json"):
        read_card(tmp_path / "model.onnx")
    assert read_card(tmp_path / "model.onnx", missing_ok=True) == {}
    (tmp_path / "model.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_card(tmp_path / "model.onnx", missing_ok=True)
    (tmp_path / "model.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object, got list"):
        read_card(tmp_path / "model.onnx")
    write_card(tmp_path / "model.json", {"fs": 48000, "n_mics": 4, "W_max": 2.0})
    with pytest.raises(ValueError, match="missing key 'W_min'"):
        read_card(tmp_path / "model.onnx", required=LOCALIZER_CARD_KEYS)


def test_onnx_session_runs_the_shipped_actor(tmp_path: Path) -> None:
    sess = onnx_session(ACTOR_ONNX)
    assert [i.name for i in sess.get_inputs()] == ["state"]
    out = sess.run(["action"], {"state": np.full((3, 4), 0.5, dtype=np.float32)})[0]
    assert out.shape == (3, 2) and np.all((out >= 0.0) & (out <= 1.0))
    with pytest.raises(FileNotFoundError, match="nothing.onnx"):
        onnx_session(tmp_path / "nothing.onnx")
    with pytest.raises(ValueError, match="intra_op_threads must be >= 1, got 0"):
        onnx_session(ACTOR_ONNX, intra_op_threads=0)
