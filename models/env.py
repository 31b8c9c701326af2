"""Stage III environment (paper Sec. III-C): choose (W_k, alpha_k) from the AACS state.

The localizer is frozen. Each step k of a flight targets the centre time t_k
(decision grid, 10 Hz). The agent sees the label-free state

    s_k = [Q_k, D_k, C_clo_k, xi_bar_{k-1}] in [0, 1]^4,

picks a unit action a_k = [a_W, a_feat] in [0, 1]^2, h(a_k) gives
W_k = W_min + a_W (W_max - W_min) and alpha_k = a_feat; the localizer output
p_hat_k for the window of length W_k centred on t_k updates the Kalman
tracker (which gives xi_k and xi_bar_k), and the reward is

    r_k = -lambda_e E_k - lambda_w W~_k - lambda_xi (1 - xi_k),
    E_k = ||p_hat_k - p_gt(t_k)||,  W~_k = (W_k - W_min) / (W_max - W_min),

with (lambda_e, lambda_w, lambda_xi) = (1.0, 0.2, 0.1). Ground truth enters
only the reward. Episodes are contiguous stretches of one flight (steps
where the drone is present), a new tracker per episode.

Speed: running the localizer inside the training loop would cost a few ms
per step, so training uses a cache (`build_cache`): per step the probe cues,
and the localizer outputs on a grid of windows x alphas (`GRID_W` x
`GRID_ALPHA`). A continuous action is mapped to the grid by nearest
neighbour in (log W, alpha) (`interpolation="nearest"`, the default: every
position the agent sees is a real localizer output and the W in the reward
is the grid W that produced it) or bilinearly (`"linear"`). Evaluation never
uses the cache: it runs the exact window (models.train_policy evaluates
through gcs_plugin.loop.pipeline).

Two cache builders give the same numbers: `build_cache` calls any
gcs_plugin Localizer window by window (the classical one, or the ONNX one);
`build_cache_torch` evaluates the Mamba localizer's torch checkpoint batched:
its front-end and embedding are frame-wise, so they run once per session,
and with grid windows that are multiples of two STFT hops centred on the
10 Hz step grid every window is a contiguous run of the session's frames;
the Mamba blocks then run on batches of windows of one length, and the
alpha mix (which comes after them) costs nothing extra per alpha. It checks
itself against the full per-window model (and the ONNX file if given).

Glossary: K steps of a flight, G_W window grid size, G_A alpha grid size,
M mics, N samples, P pairs.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from adapters.session import Session, read_session
from gcs_plugin.acoustic.range_calibration import RangeCalibration
from gcs_plugin.loop.policy import W_MAX, W_MIN
from gcs_plugin.types import ProbeCues

LAMBDA_E = 1.0
"""Weight of the 3D error E_k (per metre)."""
LAMBDA_W = 0.2
"""Weight of the normalised window length W~_k."""
LAMBDA_XI = 0.1
"""Weight of the temporal inconsistency 1 - xi_k."""

GRID_W: tuple[float, ...] = (0.1, 0.14, 0.18, 0.22, 0.3, 0.4, 0.52, 0.68, 0.88, 1.16, 1.52, 2.0)
"""Default window grid of the training cache, s: 12 values about log-spaced over
[W_min, W_max] (np.geomspace(0.1, 2.0, 12) rounded to 0.02 s, so that every grid window
starts on the 10 ms frame grid of the Mel front-end: see `build_cache_torch`)."""
GRID_ALPHA: tuple[float, ...] = (0.0, 0.5, 1.0)
"""Default alpha grid of the training cache."""

STATE_NAMES = ("Q", "D", "C_clo", "xi_bar")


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
                       step_rate_hz: float = 10.0, progress: bool = False) -> FlightCache:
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
                step_rate_hz: float = 10.0, progress: bool = True,
                meta: dict[str, Any] | None = None) -> PolicyCache:
    """Build the training cache over sessions (a localizer and an extractor made per session)."""
    import time

    t0 = time.perf_counter()
    flights = []
    for d in tqdm(list(session_dirs), desc="policy cache", disable=not progress):
        s = read_session(d)
        flights.append(build_flight_cache(
            s, Path(d).name, localizer_factory(s), extractor_factory(s),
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
                      step_rate_hz: float = 10.0, onnx_path: str | Path | None = None,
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
    import time

    import torch

    from models.train_localizer import load_checkpoint

    t0 = time.perf_counter()
    model, _ = load_checkpoint(checkpoint)
    model.eval()
    from gcs_plugin.acoustic.registry import make_localizer

    flights = []
    max_diff = 0.0
    with torch.no_grad():
        for d in tqdm(list(session_dirs), desc="policy cache (torch)", disable=not progress):
            s = read_session(d)
            onnx_loc = None if onnx_path is None else \
                make_localizer("onnx", s.geometry, model_path=str(onnx_path))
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
    import torch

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


def parse_state_mask(spec: str | None) -> tuple[bool, bool, bool, bool]:
    """`--state-mask Q,D,C,X` (the cues the agent SEES; C = C_clo, X = xi_bar) -> 4 flags.

    None or "" keeps all four. Raises ValueError naming an unknown letter.
    """
    if not spec:
        return (True, True, True, True)
    letters = {"Q": 0, "D": 1, "C": 2, "X": 3}
    keep = [False] * 4
    for tok in spec.split(","):
        tok = tok.strip().upper()
        if tok not in letters:
            raise ValueError(f"state mask entry {tok!r} is not one of Q, D, C, X")
        keep[letters[tok]] = True
    return (keep[0], keep[1], keep[2], keep[3])


class WindowEnv(gym.Env[np.ndarray, np.ndarray]):
    """gymnasium env over cached flights (see the module docstring).

    Args:
        cache: the PolicyCache.
        tracker_factory: () -> a fresh gcs_plugin.loop.tracker.Tracker (one per episode).
        episode_steps: maximum steps per episode (a stretch of a flight; truncated at the end).
        state_mask: which of [Q, D, C_clo, xi_bar] the agent sees; masked ones read `mask_value`.
        mask_value: the constant fed for masked entries.
        feature_control: False = the alpha action is ignored and alpha = 1 (ablation).
        interpolation: "nearest" or "linear" mapping of (W, alpha) onto the cache grid.
        lambdas: (lambda_e, lambda_w, lambda_xi).
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, cache: PolicyCache, tracker_factory: Callable[[], Any],
                 episode_steps: int = 200,
                 state_mask: tuple[bool, bool, bool, bool] = (True, True, True, True),
                 mask_value: float = 0.0, feature_control: bool = True,
                 interpolation: str = "nearest",
                 lambdas: tuple[float, float, float] = (LAMBDA_E, LAMBDA_W, LAMBDA_XI)) -> None:
        super().__init__()
        if episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
        if interpolation not in ("nearest", "linear"):
            raise ValueError(f"interpolation must be 'nearest' or 'linear', got {interpolation!r}")
        if len(state_mask) != 4:
            raise ValueError(f"state_mask needs 4 flags, got {state_mask}")
        if not 0.0 <= mask_value <= 1.0:
            raise ValueError(f"mask_value must be in [0, 1], got {mask_value}")
        self.cache = cache
        self.tracker_factory = tracker_factory
        self.episode_steps = int(episode_steps)
        self.state_mask = np.array(state_mask, dtype=bool)
        self.mask_value = float(mask_value)
        self.feature_control = bool(feature_control)
        self.interpolation = interpolation
        self.lambdas = tuple(float(v) for v in lambdas)
        self.observation_space = gym.spaces.Box(0.0, 1.0, (4,), np.float32)
        self.action_space = gym.spaces.Box(0.0, 1.0, (2,), np.float32)
        self._log_grid_W = np.log(cache.grid_W)
        self._segments = self._present_segments()
        if not self._segments:
            raise ValueError("no step of the cache has the drone present")
        lengths = np.array([b - a for _, a, b in self._segments], dtype=np.float64)
        self._seg_p = lengths / lengths.sum()
        self._fi = 0
        self._k = 0
        self._k_end = 0
        self._obs_k = 0
        self._tracker: Any = None

    @property
    def segments(self) -> list[tuple[int, int, int]]:
        """(flight index, first step, end step) of every stretch with the drone present."""
        return list(self._segments)

    @property
    def step_index(self) -> int:
        """k of the step the next `step` call runs, in the current flight."""
        return self._k

    @property
    def flight(self) -> FlightCache:
        """The flight of the current episode."""
        return self.cache.flights[self._fi]

    @property
    def flight_index(self) -> int:
        """Index in cache.flights of the flight of the current episode."""
        return self._fi

    def _present_segments(self) -> list[tuple[int, int, int]]:
        return [(fi, a, b) for fi, f in enumerate(self.cache.flights)
                for a, b in present_stretches(f.present)]

    # -- gymnasium API -------------------------------------------------------------

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode at a random step of a random present stretch (or `options`:
        {"flight": index, "start": k, "end": k_end} for a given one; episode_steps still caps
        its length)."""
        super().reset(seed=seed)
        if options and "flight" in options:
            fi = int(options["flight"])
            if not 0 <= fi < len(self.cache.flights):
                raise ValueError(f"flight index {fi} outside [0, {len(self.cache.flights)})")
            f = self.cache.flights[fi]
            start = int(options.get("start", 0))
            end = int(options.get("end", f.n_steps))
            if not 0 <= start < end <= f.n_steps:
                raise ValueError(f"need 0 <= start < end <= {f.n_steps}, got {start}, {end}")
        else:
            si = int(self.np_random.choice(len(self._segments), p=self._seg_p))
            fi, a, b = self._segments[si]
            start = int(self.np_random.integers(a, max(a + 1, b - self.episode_steps // 2)))
            end = b
        self._fi = fi
        self._k = start
        self._k_end = min(end, start + self.episode_steps)
        self._tracker = self.tracker_factory()
        return self._obs(), {"flight": self.flight.name, "k": self._k}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 2 finite values in [0, 1], got {action!r}")
        a = np.clip(a, 0.0, 1.0)
        W = W_MIN + a[0] * (W_MAX - W_MIN)
        alpha = a[1] if self.feature_control else 1.0
        f, k = self.flight, self._k
        p_hat, W_used = self.lookup(f, k, W, alpha)
        track = self._tracker.step(float(f.t[k]), p_hat, f.cues(k))
        # xi is NaN when the tracker had no prediction to compare with (no track, or the
        # step that starts one): no temporal-consistency evidence counts as xi = 0
        xi = float(track.xi) if np.isfinite(track.xi) else 0.0
        E = float(np.linalg.norm(p_hat - f.truth[k]))
        W_tilde = (W_used - W_MIN) / (W_MAX - W_MIN)
        le, lw, lx = self.lambdas
        reward = -le * E - lw * W_tilde - lx * (1.0 - xi)
        self._k += 1
        truncated = self._k >= self._k_end
        obs = self._obs() if not truncated else self._obs(k=self._k_end - 1)
        info = {"E": E, "W": W_used, "alpha": float(alpha), "xi": xi, "t_k": float(f.t[k])}
        return obs, float(reward), False, truncated, info

    # -- helpers -----------------------------------------------------------------

    @property
    def observed_step(self) -> int:
        """k of the step the last observation returned describes (the last step played
        when the episode was truncated)."""
        return self._obs_k

    def _obs(self, k: int | None = None) -> np.ndarray:
        f = self.flight
        kk = self._k if k is None else k
        self._obs_k = int(kk)
        xi_bar = float(self._tracker.xi_bar)
        s = np.array([f.Q[kk], f.D[kk], f.C_clo[kk], xi_bar], dtype=np.float32)
        s = np.clip(s, 0.0, 1.0)
        s[~self.state_mask] = self.mask_value
        return s

    def lookup(self, f: FlightCache, k: int, W: float, alpha: float) -> tuple[np.ndarray, float]:
        """Localizer output of step k at (W, alpha) from the grid: ((3,) float64, W used s)."""
        gW, gA = self.cache.grid_W, self.cache.grid_alpha
        lw = np.log(np.clip(W, gW[0], gW[-1]))
        al = float(np.clip(alpha, gA[0], gA[-1]))
        if self.interpolation == "nearest":
            i = int(np.argmin(np.abs(self._log_grid_W - lw)))
            j = int(np.argmin(np.abs(gA - al)))
            return f.p[k, i, j].astype(np.float64), float(gW[i])
        i = int(np.clip(np.searchsorted(self._log_grid_W, lw) - 1, 0, len(gW) - 2))
        wi = (lw - self._log_grid_W[i]) / (self._log_grid_W[i + 1] - self._log_grid_W[i])
        if len(gA) == 1:
            j, wj = 0, 0.0
            pa = f.p[k, :, 0]
            pb = pa
        else:
            j = int(np.clip(np.searchsorted(gA, al) - 1, 0, len(gA) - 2))
            wj = (al - gA[j]) / (gA[j + 1] - gA[j])
            pa, pb = f.p[k, :, j], f.p[k, :, j + 1]
        p_lo = (1 - wj) * pa[i] + wj * pb[i]
        p_hi = (1 - wj) * pa[i + 1] + wj * pb[i + 1]
        return ((1 - wi) * p_lo + wi * p_hi).astype(np.float64), float(W)


@dataclass(frozen=True)
class Rollout:
    """Per-step figures of a pass over every present stretch of a cache (S steps).

    Attributes:
        states: (S, 4) observations. actions: (S, 2) unit actions taken.
        reward, E, W, alpha, xi: (S,) per step.
    """

    states: np.ndarray
    actions: np.ndarray
    reward: np.ndarray
    E: np.ndarray
    W: np.ndarray
    alpha: np.ndarray
    xi: np.ndarray

    def summary(self) -> dict[str, float]:
        """Means (and the std of W) over the steps."""
        return {"reward": float(self.reward.mean()), "E": float(self.E.mean()),
                "W": float(self.W.mean()), "W_std": float(self.W.std()),
                "alpha": float(self.alpha.mean()), "steps": int(self.reward.size)}


def rollout(env: WindowEnv, act: Callable[[np.ndarray, FlightCache, int], np.ndarray]) -> Rollout:
    """Run `act(obs, flight, k) -> unit action (2,)` over every present stretch of env's cache
    (each stretch one episode from its first to its last step, a fresh tracker each)."""
    cols: dict[str, list[Any]] = {k: [] for k in ("s", "a", "r", "E", "W", "alpha", "xi")}
    for fi, a, b in env.segments:
        obs, _ = env.reset(options={"flight": fi, "start": a, "end": b})
        done = False
        while not done:
            action = np.asarray(act(obs, env.flight, env.step_index), dtype=np.float64)
            cols["s"].append(obs)
            cols["a"].append(action)
            obs, r, term, trunc, info = env.step(action)
            cols["r"].append(r)
            for key in ("E", "W", "alpha", "xi"):
                cols[key].append(info[key])
            done = term or trunc
    return Rollout(states=np.array(cols["s"]), actions=np.array(cols["a"]),
                   reward=np.array(cols["r"]), E=np.array(cols["E"]), W=np.array(cols["W"]),
                   alpha=np.array(cols["alpha"]), xi=np.array(cols["xi"]))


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
        t = np.arange(n_steps) / 10.0 + 1.0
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
    return PolicyCache(flights=tuple(flights), grid_W=gw, grid_alpha=ga, step_rate_hz=10.0,
                       meta={"toy": True, "seed": seed})
