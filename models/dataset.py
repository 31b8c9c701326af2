"""Training windows for the localizer: features pre-computed once per session.

Glossary of dimension letters:
    S  sessions
    K  truth rows of a session
    Tf frames of a whole session on its hop grid (frame j covers samples
       [j hop, j hop + n_fft))
    b  windows in a batch
    l  frames of one window, l = 1 + (N - n_fft) // hop
    f  features per frame

Because every STFT frame depends only on its own samples (`models.features`),
the features of a window whose first sample lies on the session's hop grid
are exactly rows a .. a + l - 1 of the session's feature matrix. A window of
N = round(W fs) samples centred on time t therefore starts at the grid point
nearest to t - N / (2 fs) (at most hop / 2 = 5 ms from centred), and its
label is the truth interpolated at the window's exact centre.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from adapters.session import read_session
from models.features import FeatureConfig, FrontEnd


@dataclass(frozen=True)
class SessionFeatures:
    """One session, pre-computed.

    Attributes:
        name: session directory name.
        feats: (Tf, f) float32 features on the session's hop grid.
        truth_t: (K,) float64 seconds, truth times where the drone is present.
        truth_pos: (K, 3) float64 ENU metres at those times.
        all_t: (K',) float64 all truth times (for interpolation).
        all_pos: (K', 3) float64 all truth positions.
        fs: sample rate, Hz.
        scene: the session's [scene] table (drone, trajectory, seed, ...).
    """

    name: str
    feats: np.ndarray
    truth_t: np.ndarray
    truth_pos: np.ndarray
    all_t: np.ndarray
    all_pos: np.ndarray
    fs: int
    scene: dict[str, Any]

    def position_at(self, t: np.ndarray) -> np.ndarray:
        """(b,) seconds -> (b, 3) metres, linear interpolation of the truth."""
        return np.stack([np.interp(t, self.all_t, self.all_pos[:, a]) for a in range(3)], -1)


def session_features(front: FrontEnd, audio: np.ndarray, block_frames: int = 256) -> np.ndarray:
    """(M, N) float32 audio -> (Tf, f) float32 features, computed in blocks of frames."""
    cfg = front.cfg
    n_total = cfg.n_frames(audio.shape[1])
    out = []
    with torch.no_grad():
        for a in range(0, n_total, block_frames):
            k = min(block_frames, n_total - a)
            seg = audio[:, a * cfg.hop: (a + k - 1) * cfg.hop + cfg.n_fft]
            out.append(front(torch.from_numpy(np.ascontiguousarray(seg))[None])[0].numpy())
    return np.concatenate(out, axis=0) if out else np.zeros((0, front.n_features), np.float32)


def load_sessions(dirs: Sequence[Path], front: FrontEnd, progress: bool = True
                  ) -> list[SessionFeatures]:
    """Read sessions and pre-compute their features. Raises ValueError naming a session
    whose fs or channel count disagrees with the front-end, or that has no truth."""
    cfg = front.cfg
    out = []
    for d in tqdm(list(dirs), desc="features", disable=not progress, file=None):
        s = read_session(d)
        if s.fs != cfg.fs or s.geometry.n_mics != front.n_mics:
            raise ValueError(f"session {d}: fs {s.fs} Hz / M {s.geometry.n_mics} but the "
                             f"model expects fs {cfg.fs} Hz / M {front.n_mics}")
        if s.truth is None:
            raise ValueError(f"session {d}: has no truth.csv, cannot train or evaluate on it")
        feats = session_features(front, np.asarray(s.audio, dtype=np.float32))
        pres = np.asarray(s.truth.present, dtype=bool)
        out.append(SessionFeatures(
            name=Path(d).name, feats=feats, truth_t=s.truth.t[pres], truth_pos=s.truth.pos[pres],
            all_t=s.truth.t, all_pos=s.truth.pos, fs=s.fs, scene=dict(s.scene)))
    return out


@dataclass(frozen=True)
class WindowBatch:
    """A padded batch of windows.

    Attributes:
        feats: (b, l_max, f) float32 (zeros after each window's frames).
        n_valid: (b,) int64 frames of each window.
        alpha: (b,) float32.
        target: (b, 3) float32 metres, truth at each window's centre.
        W: (b,) float64 window lengths, seconds.
    """

    feats: torch.Tensor
    n_valid: torch.Tensor
    alpha: torch.Tensor
    target: torch.Tensor
    W: np.ndarray


class WindowSampler:
    """Draws windows centred on truth times of a set of sessions."""

    def __init__(self, sessions: Sequence[SessionFeatures], cfg: FeatureConfig) -> None:
        if not sessions:
            raise ValueError("WindowSampler needs at least one session")
        self.sessions = list(sessions)
        self.cfg = cfg
        # every (session, truth row) pair that has audio around it
        idx = [(si, k) for si, s in enumerate(self.sessions) for k in range(len(s.truth_t))]
        if not idx:
            raise ValueError("no truth rows with the drone present in the given sessions")
        self.index = np.array(idx, dtype=np.int64)  # (R, 2)

    def window(self, si: int, t_c: float, W: float) -> tuple[int, int, float] | None:
        """Grid-aligned window of W seconds around t_c: (first frame, frames, exact centre s)
        or None when it does not fit inside the session."""
        s = self.sessions[si]
        N = int(round(W * self.cfg.fs))
        l = self.cfg.n_frames(N)
        a = int(round((t_c * self.cfg.fs - N / 2) / self.cfg.hop))
        if a < 0 or a + l > s.feats.shape[0] or l <= 0:
            return None
        centre = (a * self.cfg.hop + N / 2) / self.cfg.fs
        return a, l, centre

    def batch(self, rng: np.random.Generator, b: int, W: np.ndarray, alpha: np.ndarray
              ) -> WindowBatch:
        """b windows at random truth rows with lengths W (b,) s and alpha (b,)."""
        rows: list[tuple[int, int, int, float]] = []
        while len(rows) < b:
            si, k = self.index[rng.integers(len(self.index))]
            w = self.window(int(si), float(self.sessions[si].truth_t[k]), float(W[len(rows)]))
            if w is not None:
                rows.append((int(si), *w))
        return self._assemble(rows, W, alpha)

    def fixed(self, W: float, stride: int = 1) -> list[tuple[int, int, int, float]]:
        """Every `stride`-th truth row whose W-window fits: (session, frame, frames, centre)."""
        out = []
        for si, k in self.index[::stride]:
            w = self.window(int(si), float(self.sessions[si].truth_t[k]), W)
            if w is not None:
                out.append((int(si), *w))
        return out

    def _assemble(self, rows: Sequence[tuple[int, int, int, float]], W: np.ndarray,
                  alpha: np.ndarray) -> WindowBatch:
        l_max = max(r[2] for r in rows)
        f = self.sessions[0].feats.shape[1]
        feats = np.zeros((len(rows), l_max, f), dtype=np.float32)
        target = np.zeros((len(rows), 3), dtype=np.float32)
        for i, (si, a, l, c) in enumerate(rows):
            s = self.sessions[si]
            feats[i, :l] = s.feats[a:a + l]
            target[i] = s.position_at(np.array([c]))[0]
        return WindowBatch(feats=torch.from_numpy(feats),
                           n_valid=torch.tensor([r[2] for r in rows], dtype=torch.long),
                           alpha=torch.as_tensor(np.asarray(alpha, dtype=np.float32)),
                           target=torch.from_numpy(target), W=np.asarray(W, dtype=np.float64))

    def assemble(self, rows: Sequence[tuple[int, int, int, float]], W: float, alpha: float
                 ) -> WindowBatch:
        """A batch from `fixed` rows, all with the same W and alpha."""
        n = len(rows)
        return self._assemble(rows, np.full(n, W), np.full(n, alpha, dtype=np.float32))


def feature_stats(sessions: Sequence[SessionFeatures]) -> tuple[np.ndarray, np.ndarray]:
    """Per-feature mean and std (f,) over all frames of the sessions (float64 sums)."""
    n = 0
    s1 = None
    s2 = None
    for s in sessions:
        x = s.feats.astype(np.float64)
        s1 = x.sum(0) if s1 is None else s1 + x.sum(0)
        s2 = (x * x).sum(0) if s2 is None else s2 + (x * x).sum(0)
        n += x.shape[0]
    if n == 0 or s1 is None or s2 is None:
        raise ValueError("feature_stats: the sessions have no frames")
    mean = s1 / n
    std = np.sqrt(np.maximum(s2 / n - mean * mean, 0.0))
    return mean, std


def position_stats(sessions: Sequence[SessionFeatures]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and per-axis std (3,) metres of the truth positions where the drone is present."""
    pos = _truth_positions(sessions, "position_stats")
    return pos.mean(0), pos.std(0)


def range_log_stats(sessions: Sequence[SessionFeatures], centre: np.ndarray
                    ) -> tuple[float, float]:
    """Mean and std of ln(range / 1 m) of the truth positions where the drone is present,
    range measured from `centre` (3,) m (the array centroid)."""
    pos = _truth_positions(sessions, "range_log_stats")
    lr = np.log(np.maximum(np.linalg.norm(pos - np.asarray(centre)[None], axis=1), 1e-3))
    return float(lr.mean()), float(lr.std())


def _truth_positions(sessions: Sequence[SessionFeatures], caller: str) -> np.ndarray:
    """(K, 3) m, the truth positions of all sessions; ValueError naming `caller` if none."""
    pos = np.concatenate([s.truth_pos for s in sessions], axis=0)
    if pos.shape[0] == 0:
        raise ValueError(f"{caller}: no truth positions")
    return pos
