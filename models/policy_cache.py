"""The stage III training cache: per step the probe cues and the frozen localizer's outputs
on a grid of windows x alphas, its builders and its file.

Running the localizer inside the training loop would cost a few ms per step, so
training (models.env.WindowEnv) reads a cache: per step t_k of a flight (10 Hz) the
probe cues of the W_min window centred on t_k, and the localizer outputs for every
window of `GRID_W` x `GRID_ALPHA` centred on t_k. Evaluation never uses the cache: it
runs the exact window through gcs_plugin.loop.pipeline.

Builders, which give the same numbers:

- `build_cache` calls any gcs_plugin Localizer window by window (the classical one, or
  the ONNX one); `build_cache_parallel` spreads its sessions over processes;
- `build_cache_torch` evaluates the Mamba localizer's torch checkpoint batched: its
  front-end and embedding are frame-wise, so they run once per session, and with grid
  windows that are multiples of two STFT hops centred on the 10 Hz step grid every window
  is a contiguous run of the session's frames; the Mamba blocks then run on batches of
  windows of one length, and the alpha mix (which comes after them) costs nothing extra
  per alpha. It checks itself against the full per-window model (and the ONNX file if
  given);
- `build_cross_fit_cache` caches each training drone's flights with a localizer trained on
  the other drones only (cross-fitting, models.train_policy's module docstring);
- `make_toy_cache` is a synthetic cache without audio (tests, the toy environment).

`CacheSpec` says what a cache is made of and where it lives; `get_or_build_cache` loads it
or builds and saves it (`save_cache` / `load_cache`: one .npz, meta as JSON inside).

Glossary: K steps of a flight, G_W window grid size, G_A alpha grid size,
M mics, N samples, P pairs.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from adapters.session import Session, read_session
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from gcs_plugin.acoustic.range_calibration import RangeCalibration
from gcs_plugin.acoustic.reflection_ranging import site_from_scene
from gcs_plugin.acoustic.registry import REFLECTION_LOCALIZER, LocalizerSpec, make_localizer
from gcs_plugin.artifacts import LOCALIZER_ONNX, REPO_ROOT, read_card
from gcs_plugin.loop.policy import ALPHA_GRID, STEP_RATE_HZ, W_MAX, W_MIN, WINDOW_GRID
from gcs_plugin.types import ProbeCues
from models.train_localizer import load_checkpoint
from sim_harness.world.benchmarks import (
    benchmark_layout,
    get_benchmark,
    materialize_benchmark,
    session_name,
)

DEFAULT_RUNS = REPO_ROOT / "runs" / "policy"
"""Where training runs and their caches go by default."""
DEFAULT_DATA = REPO_ROOT / "data_cache"
"""Where benchmark sessions are simulated / cached by default."""

GRID_W: tuple[float, ...] = WINDOW_GRID
"""Default window grid of the training cache, s (gcs_plugin.loop.policy.WINDOW_GRID)."""
GRID_ALPHA: tuple[float, ...] = ALPHA_GRID
"""Default alpha grid of the training cache (gcs_plugin.loop.policy.ALPHA_GRID)."""


def centred_window(audio: np.ndarray, t_k: float, W: float, fs: int) -> np.ndarray:
    """The window of length W (s) centred on t_k (s): (M, N) with N = floor(fs W).

    Samples [c - N // 2, c - N // 2 + N) with c = round(t_k fs).

    Raises:
        ValueError: the window does not lie inside the audio.
    """
    n = int(np.floor(fs * W + 1e-9))
    start = int(round(t_k * fs)) - n // 2
    if start < 0 or start + n > audio.shape[1] or n < 1:
        raise ValueError(
            f"window W={W} s centred on t_k={t_k} s (samples {start}..{start + n}) is outside "
            f"the audio of {audio.shape[1]} samples")
    return audio[:, start:start + n]


@dataclass(frozen=True)
class FlightCache:
    """Cached per-step inputs of one flight (one session).

    Attributes:
        name: the session directory name.
        t: (K,) float64 step centre times t_k, s.
        Q, D, C_clo: (K,) float64 probe cues.
        tau: (K, P) float64 probe TDOAs, s.
        q: (K, P) float64 per-pair peak dominance.
        truth: (K, 3) float64 ground-truth positions at t_k, ENU m.
        present: (K,) bool, drone present at t_k.
        p: (K, G_W, G_A, 3) float32 localizer outputs per grid window and alpha, ENU m.
    """

    name: str
    t: np.ndarray
    Q: np.ndarray
    D: np.ndarray
    C_clo: np.ndarray
    tau: np.ndarray
    q: np.ndarray
    truth: np.ndarray
    present: np.ndarray
    p: np.ndarray

    @property
    def n_steps(self) -> int:
        return int(self.t.shape[0])

    def cues(self, k: int) -> ProbeCues:
        """The ProbeCues of step k."""
        return ProbeCues(Q=float(self.Q[k]), D=float(self.D[k]), C_clo=float(self.C_clo[k]),
                         tau=self.tau[k], q=self.q[k])


@dataclass(frozen=True)
class PolicyCache:
    """The training cache: flights plus the grid the outputs were computed on.

    Attributes:
        flights: one FlightCache per session.
        grid_W: (G_W,) window lengths, s, increasing.
        grid_alpha: (G_A,) alphas, increasing.
        step_rate_hz: decision rate.
        meta: how it was made (localizer, sessions, build wall time, ...).
    """

    flights: tuple[FlightCache, ...]
    grid_W: np.ndarray  # noqa: N815 - W is the paper's window symbol
    grid_alpha: np.ndarray
    step_rate_hz: float
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.flights:
            raise ValueError("a PolicyCache needs at least one flight")
        gw, ga = len(self.grid_W), len(self.grid_alpha)
        for f in self.flights:
            if f.p.shape != (f.n_steps, gw, ga, 3):
                raise ValueError(f"flight {f.name}: p has shape {f.p.shape}, "
                                 f"expected ({f.n_steps}, {gw}, {ga}, 3)")
        if np.any(np.diff(self.grid_W) <= 0) or np.any(np.diff(self.grid_alpha) <= 0):
            raise ValueError("grid_W and grid_alpha must be strictly increasing")


def present_stretches(present: np.ndarray) -> list[tuple[int, int]]:
    """(first step, end step) of every run of True in present ((K,) bool), in order."""
    pres = np.concatenate([[False], np.asarray(present, dtype=bool), [False]])
    edges = np.flatnonzero(np.diff(pres.astype(np.int8)))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def step_times(duration_s: float, step_rate_hz: float, w_max: float = W_MAX) -> np.ndarray:
    """(K,) t_k = k / rate for every k whose W_max window fits in [0, duration]."""
    k0 = int(np.ceil(w_max / 2 * step_rate_hz - 1e-9))
    k1 = int(np.floor((duration_s - w_max / 2) * step_rate_hz + 1e-9))
    return np.arange(k0, k1 + 1, dtype=np.float64) / step_rate_hz


def build_flight_cache(session: Session, name: str, localizer: Any, extractor: Any,
                       grid_W: Sequence[float], grid_alpha: Sequence[float],
                       step_rate_hz: float = STEP_RATE_HZ, progress: bool = False) -> FlightCache:
    """Run the probe cues and the localizer on every step x grid point of one session.

    Args:
        session: with truth (the reward needs it).
        localizer: a gcs_plugin.acoustic.localizer.Localizer (frozen).
        extractor: a gcs_plugin.acoustic.aacs.AcousticStateExtractor.

    Raises:
        ValueError: the session has no truth or is shorter than W_max.
    """
    if session.truth is None:
        raise ValueError(f"session {name} has no truth.csv: the reward needs ground truth")
    fs = session.fs
    audio = np.asarray(session.audio, dtype=np.float32)
    t = step_times(session.duration_s, step_rate_hz)
    if t.size == 0:
        raise ValueError(f"session {name} ({session.duration_s:.2f} s) is shorter than W_max")
    K, gw, ga = t.size, len(grid_W), len(grid_alpha)
    Q, D, C = np.zeros(K), np.zeros(K), np.zeros(K)
    taus: list[np.ndarray] = []
    qs: list[np.ndarray] = []
    p = np.zeros((K, gw, ga, 3), dtype=np.float32)
    it = tqdm(range(K), desc=f"cache {name}", disable=not progress, leave=False)
    for k in it:
        cues = extractor.probe_cues(centred_window(audio, t[k], W_MIN, fs))
        Q[k], D[k], C[k] = cues.Q, cues.D, cues.C_clo
        taus.append(np.asarray(cues.tau, dtype=np.float64))
        qs.append(np.asarray(cues.q, dtype=np.float64))
        for i, W in enumerate(grid_W):
            win = np.ascontiguousarray(centred_window(audio, t[k], W, fs))
            for j, alpha in enumerate(grid_alpha):
                p[k, i, j] = localizer.localize(win, float(alpha))
    return FlightCache(
        name=name, t=t, Q=Q, D=D, C_clo=C, tau=np.stack(taus), q=np.stack(qs),
        truth=session.truth.position_at(t), present=np.asarray(session.truth.present_at(t), bool),
        p=p)


def build_cache(session_dirs: Sequence[str | Path],
                localizer_factory: Callable[[Session], Any],
                extractor_factory: Callable[[Session], Any],
                grid_W: Sequence[float] = GRID_W, grid_alpha: Sequence[float] = GRID_ALPHA,
                step_rate_hz: float = STEP_RATE_HZ, progress: bool = True,
                meta: dict[str, Any] | None = None) -> PolicyCache:
    """Build the training cache over sessions (a localizer and an extractor made per session)."""
    t0 = time.perf_counter()
    flights = []
    for d in tqdm(list(session_dirs), desc="policy cache", disable=not progress):
        s = read_session(d)
        flights.append(build_flight_cache(
            s, flight_name(d), localizer_factory(s), extractor_factory(s),
            grid_W, grid_alpha, step_rate_hz, progress))
    m = dict(meta or {})
    m.update(build_wall_s=time.perf_counter() - t0, sessions=[str(d) for d in session_dirs],
             steps=int(sum(f.n_steps for f in flights)))
    return PolicyCache(flights=tuple(flights), grid_W=np.asarray(grid_W, float),
                       grid_alpha=np.asarray(grid_alpha, float), step_rate_hz=step_rate_hz,
                       meta=m)


def build_cache_torch(session_dirs: Sequence[str | Path], checkpoint: str | Path,
                      extractor_factory: Callable[[Session], Any],
                      grid_W: Sequence[float] = GRID_W, grid_alpha: Sequence[float] = GRID_ALPHA,
                      step_rate_hz: float = STEP_RATE_HZ, onnx_path: str | Path | None = None,
                      n_check: int = 24, tol_m: float = 1e-2, batch: int = 96,
                      progress: bool = True, meta: dict[str, Any] | None = None,
                      range_calibration: RangeCalibration | None = None) -> PolicyCache:
    """The training cache from the torch checkpoint of the Mamba localizer, batched.

    Args:
        checkpoint: a models.train_localizer checkpoint (load_checkpoint).
        onnx_path: also check against this ONNX localizer (gcs_plugin.acoustic.onnx_localizer).
        range_calibration: the `gcs_plugin.acoustic.range_calibration.RangeCalibration` the ONNX
            artifact appends to the network (its card's `range_calibration`), applied to the
            network's positions; None: none.
        n_check: random (step, W, alpha) per session compared with the per-window model.
        tol_m: largest allowed difference of those checks, m.
        batch: windows per Mamba batch.

    Raises:
        ValueError: a grid window is not a multiple of two hops, or the step period is not
            a multiple of the hop (the frames would not line up).
        RuntimeError: a check differs by more than tol_m.
    """
    t0 = time.perf_counter()
    model, _ = load_checkpoint(checkpoint)
    model.eval()
    flights = []
    max_diff = 0.0
    with torch.no_grad():
        for d in tqdm(list(session_dirs), desc="policy cache (torch)", disable=not progress):
            s = read_session(d)
            onnx_loc = None if onnx_path is None else \
                make_localizer(LocalizerSpec("onnx", model_path=Path(onnx_path)), s.geometry)
            f, diff = _flight_cache_torch(s, Path(d).name, model, extractor_factory(s), grid_W,
                                          grid_alpha, step_rate_hz, batch, n_check, onnx_loc,
                                          range_calibration)
            if not diff <= tol_m:
                raise RuntimeError(f"{Path(d).name}: batched localizer differs from the per-window "
                                   f"model by {diff:.3g} m > {tol_m} m")
            max_diff = max(max_diff, diff)
            flights.append(f)
    m = dict(meta or {})
    m.update(build_wall_s=time.perf_counter() - t0, sessions=[str(d) for d in session_dirs],
             steps=int(sum(f.n_steps for f in flights)), builder="torch-batched",
             checkpoint=str(checkpoint), check_max_diff_m=max_diff,
             checked_against_onnx=onnx_path is not None,
             range_calibration=(None if range_calibration is None
                                else range_calibration.to_json_dict()))
    return PolicyCache(flights=tuple(flights), grid_W=np.asarray(grid_W, float),
                       grid_alpha=np.asarray(grid_alpha, float), step_rate_hz=step_rate_hz,
                       meta=m)


def _flight_cache_torch(session: Session, name: str, model: Any, extractor: Any,
                        grid_W: Sequence[float], grid_alpha: Sequence[float],
                        step_rate_hz: float, batch: int, n_check: int,
                        onnx_loc: Any, range_calibration: RangeCalibration | None = None
                        ) -> tuple[FlightCache, float]:

    if session.truth is None:
        raise ValueError(f"session {name} has no truth.csv: the reward needs ground truth")
    fs = session.fs
    fc = model.cfg.features
    hop, n_fft = int(fc.hop), int(fc.n_fft)
    step_samples = fs / step_rate_hz
    if abs(step_samples - round(step_samples)) > 1e-9 or round(step_samples) % hop:
        raise ValueError(f"step period {step_samples} samples is not a multiple of hop {hop}")
    Ns = []
    for W in grid_W:
        n = int(np.floor(fs * W + 1e-9))
        if n % (2 * hop) or n < n_fft:
            raise ValueError(f"grid window W={W} s ({n} samples) is not a multiple of two hops "
                             f"({2 * hop} samples) of at least n_fft={n_fft}")
        Ns.append(n)
    audio = np.asarray(session.audio, dtype=np.float32)
    t = step_times(session.duration_s, step_rate_hz)
    K = t.size
    if K == 0:
        raise ValueError(f"session {name} ({session.duration_s:.2f} s) is shorter than W_max")
    # frame-wise front-end + standardisation + embedding over the whole session, in pieces
    n_frames = 1 + (audio.shape[1] - n_fft) // hop
    piece = 2000
    Z_parts, F_parts = [], []
    for f0 in range(0, n_frames, piece):
        f1 = min(n_frames, f0 + piece)
        seg = torch.from_numpy(audio[:, f0 * hop:(f1 - 1) * hop + n_fft])[None]
        feats = model.frontend(seg)  # (1, f1 - f0, f)
        Z_parts.append(model.embed((feats - model.feat_mean) / model.feat_std)[0])
        if model.direction is not None:  # the direction layer reads the raw GCC features
            F_parts.append(feats[0])
    Z_all = torch.cat(Z_parts)  # (frames, m)
    F_all = torch.cat(F_parts) if F_parts else None  # (frames, f) or None
    centres = np.rint(t * fs).astype(np.int64)
    p = np.zeros((K, len(Ns), len(grid_alpha), 3), dtype=np.float32)
    alphas = torch.tensor(list(grid_alpha), dtype=torch.float32)
    for i, n in enumerate(Ns):
        T = 1 + (n - n_fft) // hop
        f_start = (centres - n // 2) // hop  # exact: both terms are multiples of hop
        for b0 in range(0, K, batch):
            idx = torch.from_numpy(f_start[b0:b0 + batch, None] + np.arange(T)[None, :])
            Z = Z_all[idx]  # (b, T, m)
            u = None if F_all is None else model.direction_of(F_all[idx])  # (b, 3)
            Y = Z
            for norm, block in zip(model.norms, model.blocks, strict=True):
                Y = Y + block(norm(Y))
            for j in range(len(grid_alpha)):
                a = alphas[j]
                pooled = model.norm_f((1.0 - a) * Z + a * Y).mean(dim=1)
                p[b0:b0 + batch, i, j] = model.readout(pooled, u).numpy()
    if range_calibration is not None:
        p = range_calibration.apply(p).astype(np.float32)
    # self-check against the full per-window model (and ONNX)
    rng = np.random.default_rng(abs(hash(name)) % (2 ** 32))
    diff = 0.0
    for _ in range(n_check):
        k, i, j = int(rng.integers(K)), int(rng.integers(len(Ns))), int(rng.integers(len(alphas)))
        win = centred_window(audio, t[k], grid_W[i], fs)
        ref = model(torch.from_numpy(np.ascontiguousarray(win))[None], alphas[j:j + 1])[0].numpy()
        if range_calibration is not None:
            ref = range_calibration.apply(ref)
        diff = max(diff, float(np.max(np.abs(ref - p[k, i, j]))))
        if onnx_loc is not None:
            o = onnx_loc.localize(np.ascontiguousarray(win), float(alphas[j]))
            diff = max(diff, float(np.max(np.abs(o - p[k, i, j]))))
    Q, D, C = np.zeros(K), np.zeros(K), np.zeros(K)
    taus, qs = [], []
    for k in range(K):
        cues = extractor.probe_cues(centred_window(audio, t[k], W_MIN, fs))
        Q[k], D[k], C[k] = cues.Q, cues.D, cues.C_clo
        taus.append(np.asarray(cues.tau, dtype=np.float64))
        qs.append(np.asarray(cues.q, dtype=np.float64))
    fcache = FlightCache(
        name=name, t=t, Q=Q, D=D, C_clo=C, tau=np.stack(taus), q=np.stack(qs),
        truth=session.truth.position_at(t), present=np.asarray(session.truth.present_at(t), bool),
        p=p)
    return fcache, diff


def verify_cache(cache: PolicyCache, localizer_factory: Callable[[Session], Any],
                 n: int = 30, seed: int = 0) -> float:
    """Largest |localizer(exact window) - cached output| (m) over n random (flight, step,
    grid W, grid alpha): that the cache holds what the shipped localizer computes."""
    rng = np.random.default_rng(seed)
    worst = 0.0
    sessions = cache.meta.get("sessions", [])
    if len(sessions) != len(cache.flights):
        raise ValueError("cache meta does not list one session per flight")
    loaded: dict[int, tuple[Session, Any]] = {}
    for _ in range(n):
        fi = int(rng.integers(len(cache.flights)))
        if fi not in loaded:
            sess = read_session(sessions[fi])
            loaded[fi] = (sess, localizer_factory(sess))
        sess, loc = loaded[fi]
        f = cache.flights[fi]
        k = int(rng.integers(f.n_steps))
        i = int(rng.integers(len(cache.grid_W)))
        j = int(rng.integers(len(cache.grid_alpha)))
        win = np.ascontiguousarray(centred_window(np.asarray(sess.audio, np.float32), f.t[k],
                                                  float(cache.grid_W[i]), sess.fs))
        p = np.asarray(loc.localize(win, float(cache.grid_alpha[j])), dtype=np.float64)
        worst = max(worst, float(np.max(np.abs(p - f.p[k, i, j]))))
    return worst


_FLIGHT_ARRAYS = ("t", "Q", "D", "C_clo", "tau", "q", "truth", "present", "p")


def save_cache(cache: PolicyCache, path: str | Path) -> Path:
    """Write the cache as one .npz (meta as JSON inside)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {
        "grid_W": cache.grid_W, "grid_alpha": cache.grid_alpha,
        "step_rate_hz": np.array(cache.step_rate_hz),
        "names": np.array([f.name for f in cache.flights]),
        "meta": np.array(json.dumps(cache.meta)),
    }
    for i, f in enumerate(cache.flights):
        for a in _FLIGHT_ARRAYS:
            arrays[f"f{i}_{a}"] = getattr(f, a)
    np.savez(out, **arrays)  # type: ignore[arg-type]
    return out


def load_cache(path: str | Path) -> PolicyCache:
    """Inverse of `save_cache`. Raises FileNotFoundError naming the path."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(
            f"policy cache {p} does not exist (build it with cuas train policy)")
    with np.load(p, allow_pickle=False) as z:
        names = [str(n) for n in z["names"]]
        flights = tuple(
            FlightCache(name=n, **{a: z[f"f{i}_{a}"] for a in _FLIGHT_ARRAYS})
            for i, n in enumerate(names))
        return PolicyCache(flights=flights, grid_W=z["grid_W"], grid_alpha=z["grid_alpha"],
                           step_rate_hz=float(z["step_rate_hz"]),
                           meta=json.loads(str(z["meta"])))



def make_toy_cache(seed: int = 0, n_flights: int = 2, n_steps: int = 400,
                   grid_W: Sequence[float] = GRID_W,
                   grid_alpha: Sequence[float] = GRID_ALPHA) -> PolicyCache:
    """A synthetic cache (no audio) where the best window depends on the state: the toy env.

    Per step the cue Q_k switches between two regimes, a two-state Markov chain
    (mean dwell 30 steps): "clean but fast" (Q ~ 0.95; a long window smears the
    moving source) and "noisy" (Q ~ 0.45; a long window averages the noise out).
    The localizer output is the truth plus Gaussian noise of std
    sigma_k(W, alpha) = 0.05 + m_k W + n_k sqrt(W_min / W) (1.2 - 0.2 alpha),
    (m, n) = (0.8, 0) clean, (0, 1.5) noisy: the best window is short when Q is
    high and long when it is low, and alpha = 1 helps. D and C_clo are fixed at
    0.1 and 0.9. Deterministic for `seed`.
    """
    rng = np.random.default_rng(seed)
    gw = np.asarray(grid_W, float)
    ga = np.asarray(grid_alpha, float)
    flights = []
    for fi in range(n_flights):
        t = np.arange(n_steps) / STEP_RATE_HZ + 1.0
        truth = np.stack([10 * np.cos(0.05 * t), 10 * np.sin(0.05 * t), 3 + 0 * t], axis=1)
        regime = np.zeros(n_steps, bool)
        regime[0] = rng.random() < 0.5
        for k in range(1, n_steps):
            regime[k] = regime[k - 1] if rng.random() > 1 / 30 else not regime[k - 1]
        Q = np.clip(np.where(regime, 0.95, 0.45) + rng.normal(0.0, 0.02, n_steps), 0, 1)
        m = np.where(regime, 0.8, 0.0)[:, None, None]
        n = np.where(regime, 0.0, 1.5)[:, None, None]
        sig = 0.05 + m * gw[None, :, None] \
            + n * np.sqrt(W_MIN / gw)[None, :, None] * (1.2 - 0.2 * ga)[None, None, :]
        noise = rng.normal(0.0, 1.0, (n_steps, gw.size, ga.size, 3)) * sig[..., None]
        p = (truth[:, None, None, :] + noise).astype(np.float32)
        flights.append(FlightCache(
            name=f"toy{fi}", t=t, Q=Q, D=np.full(n_steps, 0.1), C_clo=np.full(n_steps, 0.9),
            tau=np.zeros((n_steps, 6)), q=np.repeat(Q[:, None], 6, axis=1), truth=truth,
            present=np.ones(n_steps, bool), p=p))
    return PolicyCache(flights=tuple(flights), grid_W=gw, grid_alpha=ga, step_rate_hz=STEP_RATE_HZ,
                       meta={"toy": True, "seed": seed})


@dataclass(frozen=True)
class CacheSpec:
    """What a training cache is built from and where it is kept (the cache part of
    models.train_policy.PolicyTrainArgs; the cache file name says which cache it is)."""

    benchmark: str = "rooftop-train"
    """benchmark whose sessions the cache covers"""
    quick: bool = False
    """quick benchmark sessions (CI smoke runs)"""
    localizer: str = "onnx"
    """frozen localizer: onnx (model_path), classical, or classical+refl"""
    model_path: str = str(LOCALIZER_ONNX)
    """the localizer ONNX file (for localizer = onnx)"""
    grid_alpha: tuple[float, ...] = GRID_ALPHA
    """alphas of the cache grid, increasing in [0, 1]"""
    localizer_checkpoint: str = ""
    """torch checkpoint of the ONNX localizer: built batched in torch (`build_cache_torch`)"""
    cross_fit: str = ""
    """comma-separated fold checkpoints (`build_cross_fit_cache`); empty: one localizer"""
    cross_fit_calibration: bool = True
    """apply the shipped localizer's range calibration to the fold localizers' outputs"""
    cache_workers: int = 1
    """processes for a window-by-window build"""
    site_arrays: str = ""
    """comma-separated array ids: of a site benchmark cache only these arrays' sessions (empty:
    every array)"""
    data_dir: str = str(DEFAULT_DATA)
    """where benchmark sessions are simulated / cached"""
    path: str = ""
    """the cache .npz; empty: `default_path()`"""

    def default_path(self) -> Path:
        """runs/policy/cache_<benchmark>[_quick]_<localizer>[_crossfit[_nocal]][_arrays].npz"""
        q = "_quick" if self.quick else ""
        x = ("_crossfit" + ("" if self.cross_fit_calibration else "_nocal")
             if self.cross_fit else "")
        a = "_" + self.site_arrays.replace(",", "") if self.site_arrays else ""
        return DEFAULT_RUNS / f"cache_{self.benchmark}{q}_{self.localizer}{x}{a}.npz"

    def cache_path(self) -> Path:
        """`path` if given, else `default_path()`."""
        return Path(self.path) if self.path else self.default_path()


# -- building the cache of a benchmark ------------------------------------------------------

def make_localizer_factory(name: str, model_path: str | Path | None = None
                           ) -> Callable[[Session], Any]:
    """session -> localizer `name` ("onnx": model_path; "classical": the session's full scale;
    "classical+refl": also range from the ground reflection, the plane and temperature of the
    session's meta.toml)."""

    def factory(session: Session) -> Any:
        site = site_from_scene(session.scene) if name == REFLECTION_LOCALIZER else None
        if name == REFLECTION_LOCALIZER and site is None:
            raise ValueError(f"session {session.geometry.array_id!r} records no "
                             f"reflecting plane: cannot use {REFLECTION_LOCALIZER}")
        if name == "onnx" and (model_path is None or not Path(model_path).is_file()):
            raise FileNotFoundError(f"localizer model {model_path} does not exist")
        spec = LocalizerSpec.parse(name, model_path if name == "onnx" else None,
                                   site_reflector=site)
        options = {} if name == "onnx" else {"full_scale_pa": session.full_scale_pa}
        return make_localizer(spec, session.geometry, **options)

    return factory


def extractor_factory(session: Session) -> AcousticStateExtractor:
    """session -> the AcousticStateExtractor of its array, with its defaults."""
    return AcousticStateExtractor(session.geometry.mic_positions, session.geometry.fs)


def benchmark_sessions(name: str, data_dir: str | Path, quick: bool,
                       site_arrays: str = "") -> list[Path]:
    """Session directories of a benchmark (simulated on first use); for a site benchmark
    (sim_harness.world.benchmarks.SITE_BENCHMARKS) the ordinary sessions of its arrays,
    SITE/arrays/<id>/ (each in its array's frame), site by site, arrays by id (only the ids
    of the comma-separated site_arrays if given).

    Raises:
        ValueError: site_arrays for a single-array benchmark, or an id no site session has.
    """
    dirs = list(materialize_benchmark(name, Path(data_dir), quick=quick))
    if benchmark_layout(name) is None:
        if site_arrays:
            raise ValueError(f"site_arrays={site_arrays!r} given for {name!r}, which is not a "
                             f"site benchmark")
        return dirs
    keep = {a.strip() for a in site_arrays.split(",") if a.strip()}
    out = []
    for d in dirs:
        arrays = sorted(p for p in (d / "arrays").iterdir() if p.is_dir())
        missing = keep - {a.name for a in arrays}
        if missing:
            raise ValueError(f"site session {d.name} has no array {sorted(missing)} "
                             f"(has {[a.name for a in arrays]})")
        out += [a for a in arrays if not keep or a.name in keep]
    return out


def flight_name(session_dir: str | Path) -> str:
    """The cache name of a session: its directory name, or SITE:ARRAY for an array session of
    a site session (SITE/arrays/ARRAY)."""
    d = Path(session_dir)
    if d.parent.name == "arrays":
        return f"{d.parent.parent.name}:{d.name}"
    return d.name


def get_or_build_cache(spec: CacheSpec, progress: bool = True) -> PolicyCache:
    """Load the training cache at spec.cache_path(), building and saving it first if it does
    not exist."""
    path = spec.cache_path()
    if path.is_file():
        return load_cache(path)
    cache = build_benchmark_cache(spec, progress)
    tmp = path.with_name(path.stem + f".tmp{os.getpid()}.npz")
    save_cache(cache, tmp)
    tmp.replace(path)
    return cache


def build_benchmark_cache(spec: CacheSpec, progress: bool = True) -> PolicyCache:
    """The cache of spec.benchmark with spec's localizer (cross-fitted with spec.cross_fit,
    batched torch when a checkpoint of the ONNX localizer is given, else window by window
    through gcs_plugin)."""
    if spec.cross_fit:
        return build_cross_fit_cache(spec, progress)
    sessions = benchmark_sessions(spec.benchmark, spec.data_dir, spec.quick, spec.site_arrays)
    meta = {"benchmark": spec.benchmark, "quick": spec.quick, "localizer": spec.localizer,
            "site_arrays": spec.site_arrays,
            "model_path": spec.model_path if spec.localizer == "onnx" else ""}
    ga = spec.grid_alpha
    if spec.localizer == "onnx" and spec.localizer_checkpoint:
        onnx = spec.model_path if Path(spec.model_path).is_file() else None
        return build_cache_torch(sessions, spec.localizer_checkpoint, extractor_factory,
                                 grid_alpha=ga, onnx_path=onnx, progress=progress, meta=meta,
                                 range_calibration=_range_calibration_of(onnx))
    if spec.cache_workers > 1:
        return build_cache_parallel(sessions, spec, meta, progress)
    return build_cache(sessions, make_localizer_factory(spec.localizer, spec.model_path),
                       extractor_factory, grid_alpha=ga, progress=progress, meta=meta)


def _flight_cache_job(job: tuple[str, str, str, tuple[float, ...]]) -> FlightCache:
    """One session's FlightCache (a process-pool job of `build_cache_parallel`)."""
    d, name, model_path, ga = job
    s = read_session(d)
    return build_flight_cache(s, flight_name(d), make_localizer_factory(name, model_path)(s),
                              extractor_factory(s), GRID_W, ga)


def build_cache_parallel(sessions: list[Path], spec: CacheSpec, meta: dict[str, Any],
                         progress: bool = True) -> PolicyCache:
    """`build_cache` with the sessions spread over `spec.cache_workers` processes (same
    flights, same order, same arrays)."""
    t0 = time.perf_counter()
    jobs = [(str(d), spec.localizer, spec.model_path, tuple(float(a) for a in spec.grid_alpha))
            for d in sessions]
    with ProcessPoolExecutor(max_workers=spec.cache_workers) as ex:
        flights = list(tqdm(ex.map(_flight_cache_job, jobs), total=len(jobs),
                            desc="policy cache", disable=not progress))
    m = dict(meta)
    m.update(build_wall_s=time.perf_counter() - t0, sessions=[str(d) for d in sessions],
             steps=int(sum(f.n_steps for f in flights)), workers=spec.cache_workers)
    return PolicyCache(flights=tuple(flights), grid_W=np.asarray(GRID_W, float),
                       grid_alpha=np.asarray(spec.grid_alpha, float), step_rate_hz=STEP_RATE_HZ,
                       meta=m)


def cross_fit_folds(checkpoints: str) -> dict[str, str]:
    """`--cross-fit CK1,CK2,...` -> {held-out drone: checkpoint}: the one rooftop-train drone
    missing from each checkpoint's training benchmark (e.g. rooftop-train-no-D).

    Raises:
        ValueError: a checkpoint is missing, its training benchmark does not leave out exactly
            one rooftop-train drone (or adds others), or two checkpoints hold out the same drone.
    """

    base = get_benchmark("rooftop-train")
    drones = {c.drone for c in base}
    base_names = {session_name(c) for c in base}
    folds: dict[str, str] = {}
    for ck in (c.strip() for c in checkpoints.split(",") if c.strip()):
        if not Path(ck).is_file():
            raise ValueError(f"cross-fit checkpoint {ck} does not exist")
        bench = str(torch.load(ck, map_location="cpu", weights_only=False).get("args", {}).get(
            "train_benchmark", ""))
        cfgs = get_benchmark(bench)
        left_out = sorted(drones - {c.drone for c in cfgs})
        if len(left_out) != 1 or not {session_name(c) for c in cfgs} <= base_names:
            raise ValueError(f"cross-fit checkpoint {ck} was trained on {bench!r}, which is not "
                             f"rooftop-train without exactly one drone (left out: {left_out})")
        drone = left_out[0]
        if drone in folds:
            raise ValueError(f"two cross-fit checkpoints hold out {drone}: {folds[drone]}, {ck}")
        folds[drone] = ck
    if not folds:
        raise ValueError(f"--cross-fit {checkpoints!r} names no checkpoint")
    return folds


def _range_calibration_of(onnx_path: str | None) -> Any:
    """The range calibration in the card of an ONNX localizer (None if none or no file)."""
    if onnx_path is None:
        return None
    rc = read_card(onnx_path).get("range_calibration")
    return None if rc is None else RangeCalibration.from_json_dict(rc)


CROSS_FIT_BENCHMARKS = ("rooftop-train", "rooftop-train-levels")
"""Benchmarks a cross-fitted cache can be built on: rooftop-train, and the same training
spans heard at source levels -8..+8 dB (a drone louder or quieter than any the localizer
was trained on, as an unknown type is)."""


def build_cross_fit_cache(spec: CacheSpec, progress: bool = True) -> PolicyCache:
    """The cache of spec.benchmark (one of CROSS_FIT_BENCHMARKS) with each flight's localizer
    outputs from the fold localizer of spec.cross_fit that never heard its drone (batched
    torch, `build_cache_torch`), with the range calibration of the shipped localizer's card
    (spec.model_path) applied as the ONNX graph applies it.

    Raises:
        ValueError: a flight's drone has no fold, or the benchmark is not one of
            CROSS_FIT_BENCHMARKS.
    """
    benchmark = spec.benchmark
    if benchmark not in CROSS_FIT_BENCHMARKS or spec.quick:
        raise ValueError(f"cross-fitting is defined for the full training benchmarks "
                         f"{', '.join(CROSS_FIT_BENCHMARKS)}, not {benchmark!r} "
                         f"(quick={spec.quick})")
    folds = cross_fit_folds(spec.cross_fit)
    cfgs = get_benchmark(benchmark)
    missing = sorted({c.drone for c in cfgs} - set(folds))
    if missing:
        raise ValueError(f"no cross-fit checkpoint holds out {missing} (got {sorted(folds)})")
    sessions = {p.name: p for p in benchmark_sessions(benchmark, spec.data_dir, False)}
    # the shipped ONNX localizer appends its range calibration to the network's output:
    # the fold localizers' outputs get the same one, so that the cache holds what the
    # deployed pipeline would compute from such a network
    calibration = _range_calibration_of(
        spec.model_path if spec.cross_fit_calibration and Path(spec.model_path).is_file()
        else None)
    parts: dict[str, Any] = {}
    for drone, ck in folds.items():
        dirs = [sessions[session_name(c)] for c in cfgs if c.drone == drone]
        parts[drone] = build_cache_torch(dirs, ck, extractor_factory, grid_alpha=spec.grid_alpha,
                                         onnx_path=None, progress=progress,
                                         meta={"benchmark": benchmark, "drone": drone},
                                         range_calibration=calibration)
    by_name = {f.name: f for part in parts.values() for f in part.flights}
    first = next(iter(parts.values()))
    for drone, part in parts.items():
        if not (np.array_equal(part.grid_W, first.grid_W)
                and np.array_equal(part.grid_alpha, first.grid_alpha)):
            raise ValueError(f"cross-fit fold {drone} was cached on another grid")
    flights = tuple(by_name[session_name(c)] for c in cfgs)
    meta = {"benchmark": benchmark, "quick": False, "localizer": spec.localizer,
            "model_path": "", "cross_fit": folds,
            "range_calibration": None if calibration is None else calibration.to_json_dict(),
            "range_calibration_from": spec.model_path if calibration is not None else "",
            "sessions": [str(sessions[session_name(c)]) for c in cfgs],
            "steps": int(sum(f.n_steps for f in flights)),
            "build_wall_s": float(sum(p.meta.get("build_wall_s", 0.0) for p in parts.values())),
            "folds": {d: p.meta for d, p in parts.items()}}
    return PolicyCache(flights=flights, grid_W=first.grid_W, grid_alpha=first.grid_alpha,
                       step_rate_hz=first.step_rate_hz, meta=meta)

