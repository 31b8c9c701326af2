"""The closed loop (the README's pipeline picture), driven by audio chunks.

Glossary: M microphones, N samples of a window, fs Hz.

For each step k of the decision grid (t_k = k / step_rate_hz on the array clock):

1. probe: the W_min window centred on t_k -> `AcousticStateExtractor.probe_cues`;
2. state s_k = [Q, D, C_clo, xi_bar_{k-1}] (xi_bar from the tracker) -> policy -> (W_k, alpha_k);
3. window A_k(W_k) centred on t_k -> localizer -> p_hat;
4. tracker step (p_hat, cues) -> Track.

Sample ranges: centre sample c_k = round(t_k fs); a window of W seconds has
N = floor(fs W) samples [c_k - N//2, c_k - N//2 + N). The first step is the
earliest t_k whose probe starts at or after the stream's first sample (unless
`first_t_k` is given).

Chunking: `push(chunk)` writes the chunk into a ring buffer indexed by absolute
sample number (big chunks in pieces of at most one probe) and runs every step
whose samples have all arrived; a step whose window is still incomplete stays
pending (nothing blocks). The result depends only on the samples, never on how
they were chunked.

Edges (our choice): a window that would reach before the stream's first sample is
shrunk symmetrically about t_k until it fits (it stays centred, so it still
matches the truth at t_k); at `flush()` (end of stream) the same is done at the
end for the steps whose probe fits, and steps whose probe does not fit are not
run. The W reported (Estimate.W, and so L_w, t_out) is the window actually used;
StepResult.action keeps what the policy chose.

Gaps: if any sample of the probe or of the window is missing (a gap in
first_sample, or evicted), the step is a gap step: the cues are computed on the
probe with missing samples as zeros, the policy still acts, the localizer is not
run, the tracker coasts (`gap=True`, `localized=False`, p = NaN).

L_i is the measured wall-clock (injected `clock`) of probe cues + policy +
localizer + tracker of the step, waiting excluded; t_out = t_k + W/2 + L_i.

UTC (adapters.clock): the stream's clock is taken from the first chunk pushed
after construction or `reset()` (`StreamClock.from_chunk`: its capture_time_ns
minus first_sample / fs). Every StepResult carries utc_k and utc_out (t_k and
t_out on that clock) and its Track carries `utc` (the state's time in UTC), so
live (chunks stamped by the mic node) and replay (chunks stamped from the
session's utc_start) place steps on UTC the same way.

Causal windows (evaluation ablation, `window_anchor="causal"`; the default is
"centre"): the window ends at t_k instead of being centred on it, samples
[c_k - N, c_k), and the probe is its last W_min [c_k - N_probe, c_k); the
estimate targets the truth at t_k (the window's end), t_out = t_k + L_i. A
window reaching before the stream's first sample is cut at that sample.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from adapters.clock import StreamClock, Utc
from adapters.types import ArrayGeometry, AudioChunk
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from gcs_plugin.acoustic.localizer import Localizer
from gcs_plugin.acoustic.multi_source import MultiSourceFrontEnd
from gcs_plugin.acoustic.registry import CLASSICAL_NAMES, LocalizerSpec, make_localizer
from gcs_plugin.loop.policies import PolicyContext, make_policy
from gcs_plugin.loop.policy import STEP_RATE_HZ, W_MAX, W_MIN, Policy
from gcs_plugin.loop.ring_buffer import RingBuffer
from gcs_plugin.loop.tracker import Tracker
from gcs_plugin.types import (
    AcousticState,
    Action,
    DirectionDetection,
    Estimate,
    ProbeCues,
    Track,
)


@dataclass(frozen=True)
class StepResult:
    """Everything one step produced.

    Attributes:
        t_k: step centre time, s. cues: probe cues. state: the policy's input.
        action: the policy's choice. estimate: what was localized (W = window used).
        track: the tracker's output (its `utc` set). localized: whether the localizer ran.
        gap: whether the probe or window had missing samples.
        utc_k: t_k in UTC. utc_out: t_out (estimate.t_out) in UTC.
        sources: every source a multi-source front-end found in the step's window (array
            frame, strongest first), the one the localizer also saw among them; () without
            a front-end, on a gap step, or when the front-end found none.
            `gcs_plugin.loop.measurement.measurements_from_step` turns them into bearings.
    """

    t_k: float
    cues: ProbeCues
    state: AcousticState
    action: Action
    estimate: Estimate
    track: Track
    localized: bool
    gap: bool
    utc_k: Utc
    utc_out: Utc
    sources: tuple[DirectionDetection, ...] = ()


@dataclass(frozen=True)
class _Pending:
    k: int
    t_k: float
    centre: int
    cues: ProbeCues
    state: AcousticState
    action: Action
    probe_complete: bool
    elapsed: float


class Pipeline:
    """Chunk-driven loop for one array.

    Args:
        geometry: the array (M, fs).
        extractor: probe cues. policy: window decisions. localizer: positions.
        tracker: temporal consistency and lifecycle (its dt should be 1/step_rate_hz).
        step_rate_hz: decision rate, Hz.
        first_t_k: first step time, s (default: earliest whose probe fits).
        clock: seconds, monotonic (for L_i).
        w_min, w_max: probe length and longest window, s.
        window_anchor: "centre" (the paper's centred windows) or "causal" (windows
            ending at t_k; see the module docstring).
        multi_source: a multi-source direction front-end run on each step's window (its
            time counts in L_i) for StepResult.sources; None: off.
    """

    def __init__(self, geometry: ArrayGeometry, extractor: AcousticStateExtractor,
                 policy: Policy, localizer: Localizer, tracker: Tracker,
                 step_rate_hz: float = STEP_RATE_HZ, first_t_k: float | None = None,
                 clock: Callable[[], float] = time.perf_counter, w_min: float = W_MIN,
                 w_max: float = W_MAX, window_anchor: str = "centre",
                 multi_source: MultiSourceFrontEnd | None = None) -> None:
        if window_anchor not in ("centre", "causal"):
            raise ValueError(f"window_anchor must be 'centre' or 'causal', got {window_anchor!r}")
        self.causal = window_anchor == "causal"
        if step_rate_hz <= 0:
            raise ValueError(f"step_rate_hz must be positive, got {step_rate_hz}")
        if localizer.n_mics != geometry.n_mics or localizer.fs != geometry.fs:
            raise ValueError(f"localizer expects M={localizer.n_mics}, fs={localizer.fs}; "
                             f"array has M={geometry.n_mics}, fs={geometry.fs}")
        self.geometry = geometry
        self.multi_source = multi_source
        self.extractor = extractor
        self.policy = policy
        self.localizer = localizer
        self.tracker = tracker
        self.rate = float(step_rate_hz)
        self.first_t_k = first_t_k
        self.clock = clock
        self.fs = geometry.fs
        self.w_min, self.w_max = float(w_min), float(w_max)
        self.n_probe = int(math.floor(self.fs * self.w_min))
        self.piece = self.n_probe
        cap = int(math.ceil(self.w_max * self.fs)) + 4 * self.n_probe
        self.buffer = RingBuffer(geometry.n_mics, cap)
        self._k: int | None = None
        self._pending: _Pending | None = None
        self.stream_clock: StreamClock | None = None

    def reset(self) -> None:
        """Start a new stream: empty buffer, no pending step, no stream clock (the next
        chunk sets it), tracker and policy reset."""
        self.buffer = RingBuffer(self.geometry.n_mics, self.buffer.capacity)
        self._k = None
        self._pending = None
        self.stream_clock = None
        self.tracker.reset()
        self.policy.reset()

    # -- helpers ------------------------------------------------------------------------
    def _t(self, k: int) -> float:
        return k / self.rate

    def _centre(self, k: int) -> int:
        return int(round(self._t(k) * self.fs))

    def _probe_start(self, centre: int) -> int:
        """First sample of the probe of the step whose reference sample is `centre`."""
        return centre - (self.n_probe if self.causal else self.n_probe // 2)

    def _first_k(self, start: int) -> int:
        if self.first_t_k is not None:
            return int(math.ceil(self.first_t_k * self.rate - 1e-9))
        k = int(math.floor((start / self.fs) * self.rate))
        while self._probe_start(self._centre(k)) < start:
            k += 1
        return k

    def _range(self, centre: int, W: float, end: int | None) -> tuple[int, int]:
        """Sample range [a, b) of a W-second window centred on `centre`, shrunk
        symmetrically to start at/after the stream start and (at flush) end by `end`."""
        n = int(math.floor(self.fs * W + 1e-9))
        half = n // 2
        start0 = self.buffer.start if self.buffer.start is not None else 0
        if self.causal:
            return max(centre - n, start0), centre
        lim_left = centre - start0
        lim_right = (end - centre) if end is not None else n
        if half <= lim_left and n - half <= lim_right:
            return centre - half, centre - half + n
        h = max(min(half, lim_left, lim_right), self.n_probe // 2)
        return centre - h, centre + h

    # -- public -------------------------------------------------------------------------
    def push(self, chunk: AudioChunk) -> list[StepResult]:
        """Add a chunk; returns the steps completed by it (possibly none), in order."""
        if chunk.fs != self.fs or chunk.n_channels != self.geometry.n_mics:
            raise ValueError(f"chunk has fs={chunk.fs}, M={chunk.n_channels}; pipeline expects "
                             f"fs={self.fs}, M={self.geometry.n_mics}")
        if self.stream_clock is None:
            self.stream_clock = StreamClock.from_chunk(chunk.capture_time_ns, chunk.first_sample,
                                                       chunk.fs)
        out: list[StepResult] = []
        for a in range(0, chunk.n_frames, self.piece):
            self.buffer.write(chunk.first_sample + a, chunk.data[:, a:a + self.piece])
            out.extend(self._run(final=False))
        return out

    def flush(self) -> list[StepResult]:
        """End of stream: run the steps whose probe fits, windows shrunk to the data."""
        return self._run(final=True)

    def _run(self, final: bool) -> list[StepResult]:
        out: list[StepResult] = []
        if self.buffer.start is None:
            return out
        if self._k is None:
            self._k = self._first_k(self.buffer.start)
        while True:
            if self._pending is None:
                c = self._centre(self._k)
                pa = self._probe_start(c)
                pb = pa + self.n_probe
                if not self.buffer.available(pa, pb):
                    return out
                self._pending = self._decide(self._k, c, pa, pb)
            pend = self._pending
            a, b = self._range(pend.centre, pend.action.W, self.buffer.end if final else None)
            if not self.buffer.available(a, b):
                return out
            out.append(self._finish(pend, a, b))
            self._pending = None
            self._k += 1

    def _decide(self, k: int, c: int, pa: int, pb: int) -> _Pending:
        t0 = self.clock()
        probe, complete = self.buffer.read(pa, pb)
        cues = self.extractor.probe_cues(probe)
        state = AcousticState(Q=cues.Q, D=cues.D, C_clo=cues.C_clo, xi_bar=self.tracker.xi_bar)
        self.policy.begin_step(self._t(k))
        action = self.policy.act(state)
        if not self.w_min - 1e-9 <= action.W <= self.w_max + 1e-9:
            raise ValueError(f"policy {self.policy.name} chose W={action.W} s outside "
                             f"[{self.w_min}, {self.w_max}]")
        return _Pending(k=k, t_k=self._t(k), centre=c, cues=cues, state=state, action=action,
                        probe_complete=complete, elapsed=self.clock() - t0)

    def _finish(self, pend: _Pending, a: int, b: int) -> StepResult:
        t1 = self.clock()
        window, complete = self.buffer.read(a, b)
        gap = not (complete and pend.probe_complete)
        p: np.ndarray | None = None
        if not gap:
            p = np.asarray(self.localizer.localize(window, pend.action.alpha), dtype=np.float64)
        clock = self.stream_clock
        assert clock is not None  # set by the push that filled the buffer
        sources: tuple[DirectionDetection, ...] = ()
        if p is not None and self.multi_source is not None:
            sources = self.multi_source.detect(window)
        track = self.tracker.step(pend.t_k, p, pend.cues)
        track = replace(track, utc=clock.utc(track.t))
        L_i = pend.elapsed + (self.clock() - t1)
        W = (b - a) / self.fs
        est = Estimate(t_k=pend.t_k, W=W, alpha=pend.action.alpha,
                       p=p if p is not None else np.full(3, np.nan),
                       t_out=pend.t_k + (0.0 if self.causal else W / 2) + L_i, L_i=L_i)
        return StepResult(t_k=pend.t_k, cues=pend.cues, state=pend.state, action=pend.action,
                          estimate=est, track=track, localized=p is not None, gap=gap,
                          utc_k=clock.utc(pend.t_k), utc_out=clock.utc(est.t_out),
                          sources=sources)


def make_pipeline(geometry: ArrayGeometry, localizer: LocalizerSpec, policy_spec: str, *,
                  full_scale_pa: float, policy_context: PolicyContext | None = None,
                  step_rate_hz: float = STEP_RATE_HZ, window_anchor: str = "centre",
                  clock: Callable[[], float] = time.perf_counter, sources: str = "single",
                  max_sources: int = 3) -> Pipeline:
    """The loop of one array, built the one way `cuas replay` and `cuas run` both use.

    Args:
        geometry: the array.
        localizer: which localizer, its file and its reflector (LocalizerSpec.parse).
        policy_spec: a `--policy` spec (gcs_plugin.loop.policies.make_policy).
        full_scale_pa: pascals at digital full scale (the classical level range needs it).
        policy_context: what the command knows for the policy factory (alpha, policy_model,
            session, truth); the localizer, geometry and extractor are filled in here.
        step_rate_hz: decision rate, Hz (the tracker's dt is its inverse).
        window_anchor: "centre" or "causal" (see Pipeline).
        clock: seconds, monotonic (for L_i).
        sources: "single" (the localizer's one source per step) or "multi" (also a
            `MultiSourceFrontEnd` with its defaults: StepResult.sources).
        max_sources: the front-end's most sources per window ("multi" only).
    """
    if sources not in ("single", "multi"):
        raise ValueError(f"sources must be 'single' or 'multi', got {sources!r}")
    options = {"full_scale_pa": full_scale_pa} if localizer.kind in CLASSICAL_NAMES else {}
    loc = make_localizer(localizer, geometry, **options)
    extractor = AcousticStateExtractor(geometry.mic_positions, geometry.fs)
    context = replace(policy_context or PolicyContext(), localizer=loc, geometry=geometry,
                      extractor=extractor)
    policy = make_policy(policy_spec, context)
    tracker = Tracker(dt=1.0 / step_rate_hz)
    front = (MultiSourceFrontEnd(geometry, max_sources=max_sources, full_scale_pa=full_scale_pa)
             if sources == "multi" else None)
    return Pipeline(geometry, extractor, policy, loc, tracker, step_rate_hz=step_rate_hz,
                    clock=clock, window_anchor=window_anchor, multi_source=front)
