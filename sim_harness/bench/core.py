"""`cuas bench --suite core`: probe cues, whole steps and localizers, each against its
same-run baseline: the hot path before the current performance pass
(sim_harness.bench.core_baseline), run on the same samples with calls or chunks interleaved
so that both see the same load on a shared machine; medians over repetitions, one thread.

Rows (the goals are those of docs/performance.md):

- probe_cues of a 4-channel 0.1 s probe at 48 kHz (mmaud-rig): wall clock and CPU time of
  the calling thread (`time.thread_time`: what the call costs on one core, without the time
  the OS gave other processes), goal <= 0.25 ms; and the plain per-pair reference
  `probe_cues_reference` (wall);
- a whole step (probe read + cues + policy + window read + localizer + tracker, the
  pipeline's L_i) with the classical localizer at fixed:0.23 (goal <= 1.0 ms), fixed:1.0
  (<= 2.5 ms) and fixed:0.5 (the live bench's policy), median and p99, wall and CPU;
- the same with the ground reflection (classical+refl) at fixed:0.23 / 1.0 (<= 4 / 10 ms);
- the ONNX localizer (models/artifacts/localizer.onnx, when present): a whole fixed:1.0
  step, median (<= 4 ms) and p99 (<= 10 ms), and localize() of a 2 s window (<= 8 ms); the
  model is not part of this pass, so the baseline differs only in the probe cues.

The input is broadband noise from a point source (fractional delays), seeded. The load
average when the suite ran is in every row's name, as the figures depend on it.
"""

from __future__ import annotations

import itertools
import os
import sys
import time
from collections.abc import Callable

import numpy as np

from adapters.types import ArrayGeometry, AudioChunk
from gcs_plugin.acoustic.aacs import AcousticStateExtractor, probe_cues_reference
from gcs_plugin.acoustic.localizer import ClassicalLocalizer, Localizer
from gcs_plugin.acoustic.reflection_ranging import ReflectorSite
from gcs_plugin.acoustic.registry import LocalizerSpec, make_localizer
from gcs_plugin.artifacts import LOCALIZER_ONNX
from gcs_plugin.loop.pipeline import Pipeline
from gcs_plugin.loop.policy import FixedPolicy
from gcs_plugin.loop.tracker import Tracker
from sim_harness.bench.core_baseline import (
    BaselineAcousticStateExtractor,
    BaselineClassicalLocalizer,
)
from sim_harness.bench.rows import BenchRow

FS = 48_000
RIG = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])


def _source(seconds: float, src: np.ndarray, seed: int = 0) -> np.ndarray:
    """(4, N) float32 broadband noise from src (3,) m at the rig (FFT fractional delays)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    pad = 8192
    S = np.fft.rfft(rng.standard_normal(n + pad))
    f = np.fft.rfftfreq(n + pad, 1 / FS)
    r = np.linalg.norm(RIG - src, axis=1)
    x = np.stack([np.fft.irfft(S * np.exp(-2j * np.pi * f * rm / 343.0), n + pad) / rm
                  for rm in r])[:, pad // 2: pad // 2 + n]
    return (0.3 * x / np.abs(x).max()).astype(np.float32)


def _timed(fn: Callable[[], object], clock: Callable[[], float]) -> float:
    t0 = clock()
    fn()
    return clock() - t0


def interleaved_medians(fns: list[Callable[[], object]], reps: int,
                        clock: Callable[[], float] = time.perf_counter) -> list[float]:
    """Median seconds of each fn, called in turn (fn0, fn1, ..., fn0, ...) `reps` times."""
    for fn in fns:
        fn()
    ts: list[list[float]] = [[] for _ in fns]
    for _ in range(reps):
        for i, fn in enumerate(fns):
            ts[i].append(_timed(fn, clock))
    return [float(np.median(t)) for t in ts]


def load_average() -> float:
    """1-minute load average of the machine (the benchmark shares it)."""
    return float(os.getloadavg()[0])


def paired_step_times(audio: np.ndarray, pipes: list[Pipeline], W: float,
                      ) -> list[np.ndarray]:
    """L_i (s) of every full W-second step of each pipeline, fed the same 20 ms chunks in
    turn (chunk by chunk, so all see the same load); one (K,) array per pipeline."""
    out: list[list[float]] = [[] for _ in pipes]
    for seq, a in zip(itertools.count(), range(0, audio.shape[1], 960), strict=False):
        piece = audio[:, a:a + 960]
        for i, pipe in enumerate(pipes):
            for s in pipe.push(AudioChunk("bench", seq, a, 0, FS, piece)):
                if s.estimate.W == W:
                    out[i].append(s.estimate.L_i)
    return [np.asarray(o) for o in out]


def _pipeline(extractor: AcousticStateExtractor, localizer: Localizer, W: float,
              clock: Callable[[], float]) -> Pipeline:
    return Pipeline(ArrayGeometry(RIG, FS, "bench"), extractor, FixedPolicy(W, 1.0), localizer,
                    Tracker(), clock=clock)


def _step_rows(name: str, new: np.ndarray, base: np.ndarray, what: str,
               goal_median_ms: float | None, goal_p99_ms: float | None = None,
               base_name: str = "code before this pass, same steps") -> list[BenchRow]:
    med, p99 = float(np.median(new)) * 1e3, float(np.percentile(new, 99)) * 1e3
    bmed = float(np.median(base)) * 1e3 if base.size else float("nan")
    bp99 = float(np.percentile(base, 99)) * 1e3 if base.size else float("nan")
    return [
        BenchRow("core", f"{name} L_i median, {what}", med, "ms", base_name, bmed,
                 "" if goal_median_ms is None else f"<= {goal_median_ms:g} ms",
                 None if goal_median_ms is None else med <= goal_median_ms),
        BenchRow("core", f"{name} L_i p99, {what}", p99, "ms", base_name, bp99,
                 "" if goal_p99_ms is None else f"<= {goal_p99_ms:g} ms",
                 None if goal_p99_ms is None else p99 <= goal_p99_ms),
    ]


def bench(quick: bool) -> list[BenchRow]:
    """The rows of the module docstring (quick: fewer repetitions, 4 s of audio)."""
    reps = 100 if quick else 1000
    src = np.array([12.0, 9.0, 6.0])
    probe = _source(0.1, src)
    ex = AcousticStateExtractor(RIG, FS)
    old = BaselineAcousticStateExtractor(RIG, FS)
    la = load_average()
    t_new, t_old = interleaved_medians([lambda: ex.probe_cues(probe),
                                        lambda: old.probe_cues(probe)], reps)
    c_new, c_old = interleaved_medians([lambda: ex.probe_cues(probe),
                                        lambda: old.probe_cues(probe)], reps, time.thread_time)
    t_ref = interleaved_medians([lambda: probe_cues_reference(probe, RIG, FS)],
                                max(5, reps // 20))[0]
    tag = f"(load {la:.1f})"
    base_name = "code before this pass"
    rows = [
        BenchRow("core", f"probe_cues 4 ch x 0.1 s @ 48 kHz, wall {tag}", t_new * 1e3, "ms",
                 base_name, t_old * 1e3, "<= 0.25 ms", t_new * 1e3 <= 0.25),
        BenchRow("core", f"probe_cues 4 ch x 0.1 s @ 48 kHz, thread CPU {tag}", c_new * 1e3,
                 "ms", base_name, c_old * 1e3, "<= 0.25 ms", c_new * 1e3 <= 0.25),
        BenchRow("core", f"probe_cues, wall {tag}", t_new * 1e3, "ms", "per-pair reference",
                 t_ref * 1e3),
    ]
    audio = _source(4.0 if quick else 12.0, src, seed=1)
    geom = ArrayGeometry(RIG, FS, "bench")
    goals = {0.23: 1.0, 1.0: 2.5, 0.5: None}
    for W, goal in goals.items():
        for clock, what in ((time.perf_counter, "wall"), (time.thread_time, "thread CPU")):
            la = load_average()
            new, base = paired_step_times(audio, [
                _pipeline(AcousticStateExtractor(RIG, FS), ClassicalLocalizer(geom), W, clock),
                _pipeline(BaselineAcousticStateExtractor(RIG, FS),
                          BaselineClassicalLocalizer(geom), W, clock)], W)
            rows += _step_rows(f"whole step fixed:{W:g} classical", new, base,
                               f"{what} (load {la:.1f})", goal)
    site = ReflectorSite(plane_z_m=-1.5, speed_of_sound_m_s=343.0)
    refl_audio = audio[:, :int((2.0 if quick else 6.0) * FS)]
    for W, goal in ((0.23, 4.0), (1.0, 10.0)):
        la = load_average()
        new, base = paired_step_times(refl_audio, [
            _pipeline(AcousticStateExtractor(RIG, FS),
                      ClassicalLocalizer(geom, reflector=site), W, time.thread_time),
            _pipeline(BaselineAcousticStateExtractor(RIG, FS),
                      BaselineClassicalLocalizer(geom, reflector=site), W, time.thread_time)],
            W)
        rows += _step_rows(f"whole step fixed:{W:g} classical + ground reflection", new, base,
                           f"thread CPU (load {la:.1f})", goal)[:1]
    if LOCALIZER_ONNX.is_file():
        onnx = LocalizerSpec("onnx", LOCALIZER_ONNX)
        for clock, what in ((time.perf_counter, "wall"), (time.thread_time, "thread CPU")):
            la = load_average()
            new, base = paired_step_times(audio, [
                _pipeline(AcousticStateExtractor(RIG, FS), make_localizer(onnx, geom), 1.0,
                          clock),
                _pipeline(BaselineAcousticStateExtractor(RIG, FS), make_localizer(onnx, geom),
                          1.0, clock)], 1.0)
            rows += _step_rows("whole step fixed:1.0 onnx", new, base,
                               f"{what} (load {la:.1f})", 4.0, 10.0,
                               "probe cues before this pass, same model, same steps")
        loc = make_localizer(onnx, geom)
        w2 = _source(2.0, src, seed=2)
        la = load_average()
        t2 = interleaved_medians([lambda: loc.localize(w2, 1.0)], max(10, reps // 20))[0]
        c2 = interleaved_medians([lambda: loc.localize(w2, 1.0)], max(10, reps // 20),
                                 time.thread_time)[0]
        rows += [BenchRow("core", f"localizer onnx W = 2 s, {what} (load {la:.1f})", t * 1e3,
                          "ms", goal="<= 8 ms", met=t * 1e3 <= 8.0)
                 for t, what in ((t2, "wall"), (c2, "thread CPU"))]
    else:
        print(f"[bench core] {LOCALIZER_ONNX} not found: no ONNX-localizer rows",
              file=sys.stderr)
    return rows
