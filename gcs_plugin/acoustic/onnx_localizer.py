"""`OnnxLocalizer`: the learned Mamba localizer run by onnxruntime (no torch).

ONNX contract (docs/models.md): inputs `audio` float32 [1, M, N] (N dynamic,
from round(W_min fs) to round(W_max fs)) and `alpha` float32 [1]; output
`position` float32 [1, 3], ENU metres in the array frame; a graph trained with a sigma head
also has `sigma_u` float32 [1] (rad, the 1-sigma direction error per tangent axis) and
`sigma_log_range` float32 [1] (1-sigma of ln(r_hat / r_true)), the conventions of
`gcs_plugin.acoustic.uncertainty`. `localize` returns the position and keeps the sigmas of
that window in `last_sigma` (None for a graph without them), each multiplied by the card's
`sigma_calibration` scale when it has one (`scale_u`, `scale_log_range`: fitted on
validation by `python -m models.eval_generalization --fit-sigma-scale`). The model card
(`<model>.json` beside the `.onnx`) gives fs, M and the window range; the
window is checked against them before it reaches the graph.

Glossary: M microphones, N samples of the window.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.localizer import Localizer
from gcs_plugin.artifacts import LOCALIZER_CARD_KEYS, onnx_session, read_card

MIC_POSITION_TOL_M = 0.01  # a direction+range model rejects an array moved by more than this
SIGMA_OUTPUTS = ("sigma_u", "sigma_log_range")


class OnnxLocalizer(Localizer):
    """Runs `localizer.onnx` on one window at a time.

    Args:
        model_path: the .onnx file (its card `.json` must sit beside it).
        geometry: the array the audio comes from; its M and fs must match the card.
        intra_op_threads: onnxruntime intra-op threads (1: the plugin runs one array
            per core; spinning is off so idle threads do not burn CPU).
    """

    name = "onnx"

    def __init__(self, model_path: str | Path, geometry: ArrayGeometry,
                 intra_op_threads: int = 1) -> None:
        path = Path(model_path)
        if not path.is_file():
            raise FileNotFoundError(f"localizer model {path} does not exist")
        if intra_op_threads < 1:
            raise ValueError(f"intra_op_threads must be >= 1, got {intra_op_threads}")
        self.card = read_card(path, required=LOCALIZER_CARD_KEYS)
        self.n_mics = int(self.card["n_mics"])
        self.fs = int(self.card["fs"])
        self.w_min = float(self.card["W_min"])
        self.w_max = float(self.card["W_max"])
        if geometry.n_mics != self.n_mics:
            raise ValueError(f"model {path.name} expects M={self.n_mics} microphones, the array "
                             f"{geometry.array_id!r} has {geometry.n_mics}")
        if geometry.fs != self.fs:
            raise ValueError(f"model {path.name} expects fs={self.fs} Hz, the array "
                             f"{geometry.array_id!r} runs at {geometry.fs} Hz")
        arch = self.card.get("architecture", {})
        if arch.get("head") == "direction+range":
            want = np.asarray(arch["mic_positions"], dtype=np.float64)
            got = np.asarray(geometry.mic_positions, dtype=np.float64)
            worst = float(np.abs(got - want).max())
            if worst > MIC_POSITION_TOL_M:
                raise ValueError(
                    f"model {path.name} computes its direction for the mic positions it was "
                    f"trained on ({want.round(3).tolist()} m); the array {geometry.array_id!r} "
                    f"differs by up to {worst:.3f} m (tolerance {MIC_POSITION_TOL_M} m)")
        self.geometry = geometry
        # windows are N = floor(fs W) samples; allow one sample of rounding either way
        self.n_min = max(1, math.floor(self.w_min * self.fs) - 1)
        self.n_max = math.ceil(self.w_max * self.fs) + 1
        self._session = onnx_session(path, intra_op_threads)
        names = {i.name for i in self._session.get_inputs()}
        if names != {"audio", "alpha"}:
            raise ValueError(f"model {path.name} has inputs {sorted(names)}, expected "
                             "['alpha', 'audio']")
        outs = [o.name for o in self._session.get_outputs()]
        if "position" not in outs:
            raise ValueError(f"model {path.name} has outputs {outs}, expected 'position'")
        self.has_sigma = all(n in outs for n in SIGMA_OUTPUTS)
        self._outputs = ["position", *(SIGMA_OUTPUTS if self.has_sigma else ())]
        cal = self.card.get("sigma_calibration") or {}
        self.sigma_scale = (float(cal.get("scale_u", 1.0)), float(cal.get("scale_log_range", 1.0)))
        if not all(math.isfinite(v) and v > 0 for v in self.sigma_scale):
            raise ValueError(f"model {path.name}: sigma_calibration scales {self.sigma_scale} "
                             "must be finite and > 0")
        self.last_sigma: tuple[float, float] | None = None
        """(sigma_u rad, sigma_log_range) of the last window, None without sigma outputs."""

    def localize(self, window: np.ndarray, alpha: float) -> np.ndarray:
        """window (M, N) float32 full scale, N in [fs W_min, fs W_max]; alpha in [0, 1]
        -> (3,) float64 ENU metres."""
        w = self._check_window(window)
        n = w.shape[1]
        if not self.n_min <= n <= self.n_max:
            raise ValueError(
                f"window has N={n} samples; the model takes N in [{self.n_min}, {self.n_max}] "
                f"(W in [{self.w_min}, {self.w_max}] s at fs={self.fs} Hz)")
        a = float(alpha)
        if not 0.0 <= a <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {alpha!r}")
        x = np.ascontiguousarray(w, dtype=np.float32)[None]
        if not np.all(np.isfinite(x)):
            raise ValueError("window contains NaN or Inf samples; expected finite float32 "
                             f"audio of shape (M={self.n_mics}, N)")
        outs = self._session.run(self._outputs, {"audio": x,
                                                 "alpha": np.array([a], dtype=np.float32)})
        if self.has_sigma:
            self.last_sigma = (float(np.asarray(outs[1]).reshape(-1)[0]) * self.sigma_scale[0],
                               float(np.asarray(outs[2]).reshape(-1)[0]) * self.sigma_scale[1])
        return np.asarray(outs[0], dtype=np.float64).reshape(3)

    def localize_with_sigma(self, window: np.ndarray, alpha: float
                            ) -> tuple[np.ndarray, tuple[float, float] | None]:
        """`localize`, and the graph's (sigma_u rad, sigma_log_range) for the same window
        (None for a graph without sigma outputs)."""
        p = self.localize(window, alpha)
        return p, self.last_sigma
