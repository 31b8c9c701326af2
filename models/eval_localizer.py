"""Honest accuracy of a localizer artifact on a held-out benchmark.

Windows of W seconds (N = floor(W fs) samples) centred on truth times t_k of
each session (every `stride`-th truth row with the drone present, the whole
window inside the recording) are given, as raw audio, to:

- the ONNX artifact through `gcs_plugin.acoustic.onnx_localizer.OnnxLocalizer` (the
  same code path as the plugin), for every alpha of the grid;
- `gcs_plugin.acoustic.localizer.ClassicalLocalizer` (alpha has no effect on it);
- the constant predictor: the mean training position (the model's
  `pos_mean`, stored in the card).

E is the mean 3D Euclidean error against the truth at t_k, in metres.

Glossary: M microphones, N samples of a window, K windows evaluated.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from adapters.session import Session, read_session
from gcs_plugin.acoustic.localizer import ClassicalCalibration, ClassicalLocalizer, Localizer
from gcs_plugin.acoustic.onnx_localizer import OnnxLocalizer
from gcs_plugin.acoustic.reflection_ranging import site_from_scene
from gcs_plugin.artifacts import CLASSICAL_JSON, read_card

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


@dataclass
class Predictions:
    """Positions of every method at the windows of an evaluation.

    Attributes:
        windows: W values, s. alphas: alpha values of the learned model.
        truth: {W: (K_W, 3)} m, the truth at each window's centre.
        learned: {alpha: {W: (K_W, 3)}} m, the artifact's positions.
        classical: {W: (K_W, 3)} m.
        constant: (3,) m, the mean training position (the card's pos_mean).
        sessions: session names.
        stride: every stride-th truth row with the drone present was used.
    """

    windows: tuple[float, ...]
    alphas: tuple[float, ...]
    truth: dict[float, np.ndarray]
    learned: dict[float, dict[float, np.ndarray]]
    classical: dict[float, np.ndarray]
    constant: np.ndarray
    sessions: list[str]
    stride: int = 1

    def table(self, learned_transform: Callable[[np.ndarray], np.ndarray] | None = None,
              classical_transform: Callable[[np.ndarray], np.ndarray] | None = None
              ) -> EvalTable:
        """E by window and method; a transform maps (K, 3) positions before scoring."""
        lt = learned_transform or (lambda p: p)
        ct = classical_transform or (lambda p: p)
        tab = EvalTable(windows=self.windows, alphas=self.alphas, sessions=list(self.sessions))

        def err(p: np.ndarray, W: float) -> float:
            return float(np.linalg.norm(p - self.truth[W], axis=-1).mean())

        for W in self.windows:
            tab.n_windows[W] = int(len(self.truth[W]))
            tab.classical[W] = err(ct(self.classical[W]), W)
            tab.constant[W] = err(np.broadcast_to(self.constant, self.truth[W].shape), W)
        for a in self.alphas:
            tab.learned[a] = {W: err(lt(self.learned[a][W]), W) for W in self.windows}
        return tab


def eval_windows(session: Session, windows: Sequence[float], stride: int, progress: bool = False
                 ) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
    """(W, window (M, N) float32, truth (3,) m) for every `stride`-th truth row with the drone
    present and every W, N = floor(W fs) samples centred on the row's time; windows that do
    not fit inside the recording are skipped."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if session.truth is None:
        raise ValueError("session has no truth; cannot evaluate on it")
    truth = session.truth
    t_rows = truth.t[np.asarray(truth.present, dtype=bool)][::stride]
    audio = np.asarray(session.audio, dtype=np.float32)
    total = audio.shape[1]
    for W in windows:
        N = int(np.floor(W * session.fs))
        for t_k in tqdm(t_rows, desc=f"W={W:g}", disable=not progress, leave=False):
            a0 = int(round(t_k * session.fs - N / 2))
            if a0 >= 0 and a0 + N <= total:
                yield W, audio[:, a0:a0 + N], truth.position_at(float(t_k))


def truth_ranges(session_dirs: Sequence[Path], about_centroid: bool = False) -> np.ndarray:
    """(K,) truth ranges, m, of every truth row with the drone present in the sessions: from
    the array frame's origin, or from each session's array centroid. ValueError naming a
    session without truth."""
    out = []
    for d in session_dirs:
        s = read_session(d, load_audio=False)
        if s.truth is None:
            raise ValueError(f"session {d} has no truth")
        c = np.asarray(s.geometry.mic_positions).mean(axis=0) if about_centroid else 0.0
        out.append(np.linalg.norm(s.truth.pos[np.asarray(s.truth.present, bool)] - c, axis=1))
    return np.concatenate(out)


def classical_predictions(session_dirs: Sequence[Path], windows: Sequence[float], stride: int,
                          calibration: ClassicalCalibration | None, reflection: bool = False
                          ) -> tuple[dict[float, np.ndarray], dict[float, np.ndarray]]:
    """({W: truth (K_W, 3) m}, {W: classical positions (K_W, 3) m}) at the windows of
    `eval_windows`, the classical localizer built with `calibration`; with `reflection`,
    with range from the ground reflection too (plane and temperature from each session's
    meta.toml; ValueError for a session that records none)."""
    gt: dict[float, list[np.ndarray]] = {w: [] for w in windows}
    pc: dict[float, list[np.ndarray]] = {w: [] for w in windows}
    for d in session_dirs:
        s = read_session(d)
        site = site_from_scene(s.scene) if reflection else None
        if reflection and site is None:
            raise ValueError(f"session {d} records no reflecting plane in its meta.toml")
        loc = ClassicalLocalizer(s.geometry, calibration=calibration,
                                 full_scale_pa=s.full_scale_pa, reflector=site)
        for W, win, g in eval_windows(s, windows, stride):
            gt[W].append(g)
            pc[W].append(loc.localize(win, 1.0))
    return ({w: _stack(gt[w]) for w in windows}, {w: _stack(pc[w]) for w in windows})


def _stack(v: list[np.ndarray]) -> np.ndarray:
    return np.asarray(v, dtype=np.float64).reshape(-1, 3)


def collect_predictions(model_path: Path, session_dirs: Sequence[Path],
                        windows: Sequence[float] = DEFAULT_WINDOWS,
                        alphas: Sequence[float] = DEFAULT_ALPHAS, stride: int = 10,
                        calibration_path: Path | None = None, progress: bool = True
                        ) -> Predictions:
    """Positions of the artifact (every alpha), the classical localizer and the constant
    predictor at every window (arguments as `evaluate_artifact`)."""
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    card = read_card(model_path)
    const = np.asarray(card["normalisation"]["pos_mean"], dtype=np.float64)
    gt_l: dict[float, list[np.ndarray]] = {w: [] for w in windows}
    p_l: dict[float, dict[float, list[np.ndarray]]] = {a: {w: [] for w in windows}
                                                      for a in alphas}
    p_c: dict[float, list[np.ndarray]] = {w: [] for w in windows}
    names: list[str] = []
    cal: ClassicalCalibration | None
    if calibration_path is not None:
        cal = ClassicalCalibration.from_json(calibration_path)
    else:
        cal = (ClassicalCalibration.from_json(CLASSICAL_JSON)
               if CLASSICAL_JSON.is_file() else None)
    for d in tqdm(list(session_dirs), desc="sessions", disable=not progress):
        s = read_session(d)
        if s.truth is None:
            raise ValueError(f"session {d} has no truth; cannot evaluate on it")
        names.append(Path(d).name)
        onnx = OnnxLocalizer(model_path, s.geometry)
        classical: Localizer = ClassicalLocalizer(s.geometry, calibration=cal,
                                                  full_scale_pa=s.full_scale_pa)
        for W, win, g in eval_windows(s, windows, stride):
            gt_l[W].append(g)
            for a in alphas:
                p_l[a][W].append(onnx.localize(win, a))
            p_c[W].append(classical.localize(win, 1.0))
    for W in windows:
        if not gt_l[W]:
            raise ValueError(f"no window of {W} s fits inside the sessions")
    return Predictions(windows=tuple(windows), alphas=tuple(alphas),
                       truth={w: _stack(gt_l[w]) for w in windows},
                       learned={a: {w: _stack(p_l[a][w]) for w in windows} for a in alphas},
                       classical={w: _stack(p_c[w]) for w in windows}, constant=const,
                       sessions=names, stride=stride)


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
    return collect_predictions(model_path, session_dirs, windows, alphas, stride,
                               calibration_path, progress).table()
