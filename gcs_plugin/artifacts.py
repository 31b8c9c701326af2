"""The shipped models: where they live, how a session on one is opened, how their cards are read
and written.

`models/artifacts/` holds the ONNX graphs and the JSON files the runtime loads by default; each
`<name>.onnx` has its model card `<name>.json` beside it (docs/models.md lists the keys). This
module is the one place that names that folder and its default files, the one onnxruntime
session set-up every ONNX user shares (`onnx_session`) and the one card reader and writer
(`read_card`, `write_card`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import onnxruntime as ort

REPO_ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS_DIR = REPO_ROOT / "models" / "artifacts"
"""repo/models/artifacts: the shipped ONNX graphs, their cards and the calibration JSONs."""

LOCALIZER_ONNX = ARTIFACTS_DIR / "localizer.onnx"
"""The learned Mamba localizer (`--localizer onnx`)."""
ACTOR_ONNX = ARTIFACTS_DIR / "actor.onnx"
"""The PPO window actor (`--policy adaptive`)."""
IMITATION_ONNX = ARTIFACTS_DIR / "imitation.onnx"
"""The MLP imitating the oracle (`--policy imitation`)."""
GRID_JSON = ARTIFACTS_DIR / "grid.json"
"""The best fixed (W, alpha) of the grid search (`--policy grid`)."""
CLASSICAL_JSON = ARTIFACTS_DIR / "classical.json"
"""The classical localizer's source-level calibration (`--localizer classical`)."""
REFL_ACTOR_ONNX = ARTIFACTS_DIR / "refl_actor.onnx"
"""The PPO window actor trained with the classical+refl localizer."""
REFL_IMITATION_ONNX = ARTIFACTS_DIR / "refl_imitation.onnx"
"""The imitation MLP trained with the classical+refl localizer."""
REFL_GRID_JSON = ARTIFACTS_DIR / "refl_grid.json"
"""The grid search result with the classical+refl localizer."""
UNCERTAINTY_JSON = ARTIFACTS_DIR / "uncertainty.json"
"""Each localizer's calibrated direction/range uncertainty (gcs_plugin.acoustic.uncertainty)."""

LOCALIZER_CARD_KEYS = ("fs", "n_mics", "W_min", "W_max")
"""The keys every localizer card carries (OnnxLocalizer checks the window against them)."""


def card_path(model_path: str | Path) -> Path:
    """The card of a model: `<model>.json` beside `<model>.onnx` (a `.json` path is itself)."""
    return Path(model_path).with_suffix(".json")


def onnx_session(path: str | Path, intra_op_threads: int = 1) -> ort.InferenceSession:
    """The one onnxruntime session set-up: CPU, sequential, `intra_op_threads` intra-op threads
    and one inter-op thread, no spinning (idle threads do not burn a core the plugin needs for
    another array), every graph optimisation (ORT_ENABLE_ALL).

    Raises FileNotFoundError (no file at path) and ValueError (intra_op_threads < 1).
    """
    # function-local (start-up time): importing onnxruntime costs ~0.05 s on top of numpy
    # (`python -c "import numpy, time; t = time.perf_counter(); import onnxruntime; ..."` on the
    # 2-core dev machine); runs that never open a model (fixed, heuristic, classical) skip it
    import onnxruntime as ort

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"ONNX model {p} does not exist")
    if intra_op_threads < 1:
        raise ValueError(f"intra_op_threads must be >= 1, got {intra_op_threads}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(intra_op_threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return ort.InferenceSession(str(p), sess_options=so, providers=["CPUExecutionProvider"])


def read_card(model_path: str | Path, required: Iterable[str] = (),
              missing_ok: bool = False) -> dict[str, Any]:
    """The model card of `model_path` (`<model>.json` beside it) as a dict.

    Args:
        model_path: the model (`.onnx`) or its card (`.json`).
        required: keys the card must carry (e.g. LOCALIZER_CARD_KEYS).
        missing_ok: True: no card file gives {} (a card that is optional for this model).

    Raises:
        FileNotFoundError: no card (and not missing_ok), naming the file.
        ValueError: not valid JSON, not a JSON object, or a required key missing, naming the
            file and the key.
    """
    path = card_path(model_path)
    if not path.is_file():
        if missing_ok:
            return {}
        raise FileNotFoundError(f"model card {path} does not exist (the export command writes "
                                "it beside the .onnx)")
    try:
        card = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(card, dict):
        raise ValueError(f"{path}: a model card is a JSON object, got {type(card).__name__}")
    for key in required:
        if key not in card:
            raise ValueError(f"{path}: model card is missing key {key!r}")
    return card


def write_card(path: str | Path, card: dict[str, Any]) -> Path:
    """Write a model card as indented JSON to `path` (a `.onnx` path writes the `.json` beside
    it); NaN and inf become null, numpy scalars and arrays plain numbers and lists, Paths
    strings. Returns the card's path."""
    p = card_path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(_plain(card), indent=2, allow_nan=False) + "\n")
    return p


def _plain(x: Any) -> Any:
    """x with every value JSON can hold as JSON holds it (see write_card)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, np.ndarray):
        x = x.tolist()
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    return x
