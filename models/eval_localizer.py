"""Honest accuracy of a localizer artifact on a held-out benchmark.

Windows of W seconds (N = floor(W fs) samples) centred on truth times t_k of
each session (every `stride`-th truth row with the drone present, the whole
window inside the recording) are given, as raw audio, to:

- the ONNX artifact through `gcs_plugin.onnx_localizer.OnnxLocalizer` (the
  same code path as the plugin), for every alpha of the grid;
- `gcs_plugin.localizer.ClassicalLocalizer` (alpha has no effect on it);
- the constant predictor: the mean training position (the model's
  `pos_mean`, stored in the card).

E is the mean 3D Euclidean error against the truth at t_k, in metres.

Glossary: M microphones, N samples of a window, K windows evaluated.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from adapters.session import read_session
from gcs_plugin.localizer import ClassicalCalibration, ClassicalLocalizer, Localizer
from gcs_plugin.onnx_localizer import OnnxLocalizer

DEFAULT_WINDOWS = (0.1, 0.23, 0.5, 1.0, 2.0)
DEFAULT_ALPHAS = (0.0, 0.5, 1.0)


@dataclass
class EvalTable:
    """E (m) by window and method.

    Attributes:
        windows: W values, s.
        alphas: alpha values of the learned model.
        learned: {alpha: {W: E}}.
        classical: {W: E}.
        constant: {W: E} (same windows, the mean training position).
        n_windows: {W: K} windows evaluated at each W.
        sessions: session names.
    """

    windows: tuple[float, ...]
    alphas: tuple[float, ...]
    learned: dict[float, dict[float, float]] = field(default_factory=dict)
    classical: dict[float, float] = field(default_factory=dict)
    constant: dict[float, float] = field(default_factory=dict)
    n_windows: dict[float, int] = field(default_factory=dict)
    sessions: list[str] = field(default_factory=list)

    def to_json_dict(self) -> dict[str, Any]:
        return {
            "metric": "E, mean 3D Euclidean error, m",
            "windows_s": list(self.windows),
            "rows": ([{"method": f"mamba alpha={a:g}",
                       **{f"W={w:g}": self.learned[a][w] for w in self.windows}}
                      for a in self.alphas]
                     + [{"method": "classical", **{f"W={w:g}": self.classical[w]
                                                   for w in self.windows}},
                        {"method": "constant (mean training position)",
                         **{f"W={w:g}": self.constant[w] for w in self.windows}}]),
            "n_windows": {f"W={w:g}": self.n_windows[w] for w in self.windows},
            "sessions": self.sessions,
        }

    def markdown(self, title: str = "") -> str:
        head = "| method | " + " | ".join(f"W={w:g} s" for w in self.windows) + " |"
        sep = "|---|" + "---:|" * len(self.windows)
        lines = ([f"**{title}**", ""] if title else []) + [head, sep]
        for a in self.alphas:
            lines.append(f"| mamba, alpha={a:g} | " + " | ".join(
                f"{self.learned[a][w]:.2f}" for w in self.windows) + " |")
        lines.append("| classical | " + " | ".join(
            f"{self.classical[w]:.2f}" for w in self.windows) + " |")
        lines.append("| constant (mean train position) | " + " | ".join(
            f"{self.constant[w]:.2f}" for w in self.windows) + " |")
        lines.append("| windows evaluated | " + " | ".join(
            str(self.n_windows[w]) for w in self.windows) + " |")
        return "\n".join(lines)


def evaluate_artifact(model_path: Path, session_dirs: Sequence[Path],
                      windows: Sequence[float] = DEFAULT_WINDOWS,
                      alphas: Sequence[float] = DEFAULT_ALPHAS, stride: int = 10,
                      calibration_path: Path | None = None, progress: bool = True) -> EvalTable:
    """E of the artifact, the classical localizer and the constant predictor.

    Args:
        model_path: the .onnx (card beside it gives the constant predictor, pos_mean).
        session_dirs: held-out sessions with truth.
        windows: W grid, s. alphas: alpha grid of the learned model.
        stride: use every stride-th truth row with the drone present.
        calibration_path: the classical localizer's calibration JSON (None: its default).
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    from gcs_plugin.onnx_localizer import read_card

    card = read_card(model_path)
    const = np.asarray(card["normalisation"]["pos_mean"], dtype=np.float64)
    tab = EvalTable(windows=tuple(windows), alphas=tuple(alphas))
    err_l: dict[float, dict[float, list[float]]] = {a: {w: [] for w in windows} for a in alphas}
    err_c: dict[float, list[float]] = {w: [] for w in windows}
    err_k: dict[float, list[float]] = {w: [] for w in windows}
    for d in session_dirs:
        s = read_session(d)
        if s.truth is None:
            raise ValueError(f"session {d} has no truth; cannot evaluate on it")
        tab.sessions.append(Path(d).name)
        onnx = OnnxLocalizer(model_path, s.geometry)
        cal: ClassicalCalibration | None
        if calibration_path is not None:
            cal = ClassicalCalibration.from_json(calibration_path)
        else:
            from gcs_plugin.localizer import DEFAULT_CALIBRATION_PATH

            cal = (ClassicalCalibration.from_json(DEFAULT_CALIBRATION_PATH)
                   if DEFAULT_CALIBRATION_PATH.is_file() else None)
        classical: Localizer = ClassicalLocalizer(s.geometry, calibration=cal,
                                                  full_scale_pa=s.full_scale_pa)
        pres = np.asarray(s.truth.present, dtype=bool)
        t_rows = s.truth.t[pres][::stride]
        audio = np.asarray(s.audio, dtype=np.float32)
        total = audio.shape[1]
        for W in windows:
            N = int(np.floor(W * s.fs))
            for t_k in tqdm(t_rows, desc=f"{Path(d).name[:28]} W={W:g}", disable=not progress,
                            leave=False):
                a0 = int(round(t_k * s.fs - N / 2))
                if a0 < 0 or a0 + N > total:
                    continue
                win = audio[:, a0:a0 + N]
                gt = s.truth.position_at(float(t_k))
                for a in alphas:
                    err_l[a][W].append(float(np.linalg.norm(onnx.localize(win, a) - gt)))
                err_c[W].append(float(np.linalg.norm(classical.localize(win, 1.0) - gt)))
                err_k[W].append(float(np.linalg.norm(const - gt)))
    for W in windows:
        if not err_k[W]:
            raise ValueError(f"no window of {W} s fits inside the sessions")
        tab.n_windows[W] = len(err_k[W])
        tab.classical[W] = float(np.mean(err_c[W]))
        tab.constant[W] = float(np.mean(err_k[W]))
    for a in alphas:
        tab.learned[a] = {W: float(np.mean(err_l[a][W])) for W in windows}
    return tab
