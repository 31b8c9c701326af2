"""`cuas bench --suite core`: probe cues and one full fixed-window step, against the code
before the performance pass (sim_harness.bench.core_previous) measured in the same run.

Figures (medians over repetitions, single thread; old and new interleaved call by call so
that both see the same load on a shared machine):

- probe_cues of a 4-channel 0.1 s probe at 48 kHz (mmaud-rig): wall clock (goal < 0.3 ms)
  and CPU time of the calling thread (`time.thread_time`: what the call costs on one core,
  without the time the OS gave other processes), against the previous vectorised
  extractor, and the plain per-pair reference `probe_cues_reference` (wall);
- one full pipeline step with fixed:1.0 (and fixed:0.5, the live bench's policy) and the
  classical localizer (probe read + cues + policy + window read + localizer + tracker),
  L_i median and p99, wall and CPU time, against the previous code's step at the same t_k;
- the same step with the ONNX localizer when models/artifacts/localizer.onnx exists.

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
from gcs_plugin.loop.ring_buffer import RingBuffer
from gcs_plugin.loop.tracker import Tracker
from sim_harness.bench.core_previous import (
    PreviousAcousticStateExtractor,
    PreviousClassicalLocalizer,
    previous_step,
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


def step_times(audio: np.ndarray, localizer: Localizer, clock: Callable[[], float],
               previous: bool, W: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """L_i (s) of the full fixed:W steps of the current pipeline, and (when `previous`)
    of the previous code's step at the same t_k, run right after it on the same samples;
    (K,) each (the previous one empty when not asked for)."""
    geom = ArrayGeometry(RIG, FS, "bench")
    ex = AcousticStateExtractor(RIG, FS)
    pipe = Pipeline(geom, ex, FixedPolicy(W, 1.0), localizer, Tracker(), clock=clock)
    old_ex = PreviousAcousticStateExtractor(RIG, FS)
    old_loc = PreviousClassicalLocalizer(geom)
    old_tr, old_pol = Tracker(), FixedPolicy(W, 1.0)
    old_buf = RingBuffer(4, pipe.buffer.capacity)
    new, old = [], []
    for seq, a in zip(itertools.count(), range(0, audio.shape[1], 960), strict=False):
        piece = audio[:, a:a + 960]
        steps = pipe.push(AudioChunk("bench", seq, a, 0, FS, piece))
        old_buf.write(a, piece)
        for s in steps:
            if s.estimate.W != W:
                continue
            new.append(s.estimate.L_i)
            if previous:
                c = int(round(s.t_k * FS))
                if c + int(FS * W) // 2 <= old_buf.end:
                    t0 = clock()
                    previous_step(old_buf, old_ex, old_pol, old_loc, old_tr, s.t_k, c,
                                  pipe.n_probe)
                    old.append(clock() - t0)
    return np.asarray(new), np.asarray(old)


def bench(quick: bool) -> list[BenchRow]:
    """Rows: probe_cues (ms, wall and CPU) vs the previous code and the per-pair reference;
    one full fixed:1.0 step (ms, median and p99, wall and CPU) vs the previous code."""
    reps = 100 if quick else 1000
    src = np.array([12.0, 9.0, 6.0])
    probe = _source(0.1, src)
    ex = AcousticStateExtractor(RIG, FS)
    old = PreviousAcousticStateExtractor(RIG, FS)
    la = load_average()
    t_new, t_old = interleaved_medians([lambda: ex.probe_cues(probe),
                                        lambda: old.probe_cues(probe)], reps)
    c_new, c_old = interleaved_medians([lambda: ex.probe_cues(probe),
                                        lambda: old.probe_cues(probe)], reps, time.thread_time)
    t_ref = interleaved_medians([lambda: probe_cues_reference(probe, RIG, FS)],
                                max(5, reps // 20))[0]
    tag = f"(load {la:.1f})"
    rows = [
        BenchRow("core", f"probe_cues 4 ch x 0.1 s @ 48 kHz, wall {tag}", t_new * 1e3, "ms",
                 "previous vectorised code", t_old * 1e3, "< 0.3 ms", t_new * 1e3 < 0.3),
        BenchRow("core", f"probe_cues 4 ch x 0.1 s @ 48 kHz, thread CPU {tag}", c_new * 1e3,
                 "ms", "previous vectorised code", c_old * 1e3, "< 0.3 ms", c_new * 1e3 < 0.3),
        BenchRow("core", f"probe_cues, wall {tag}", t_new * 1e3, "ms", "per-pair reference",
                 t_ref * 1e3),
    ]
    audio = _source(4.0 if quick else 12.0, src, seed=1)
    geom = ArrayGeometry(RIG, FS, "bench")
    for W in (1.0, 0.5):
        for clock, what in ((time.perf_counter, "wall"), (time.thread_time, "thread CPU")):
            la = load_average()
            new, prev = step_times(audio, ClassicalLocalizer(geom), clock, previous=True, W=W)
            tag = f"fixed:{W:g} classical L_i {{}}, {what} (load {la:.1f})"
            rows += [
                BenchRow("core", "full step " + tag.format("median"),
                         float(np.median(new)) * 1e3, "ms", "previous code, same steps",
                         float(np.median(prev)) * 1e3, "< 5 ms",
                         float(np.median(new)) < 0.005),
                BenchRow("core", "full step " + tag.format("p99"),
                         float(np.percentile(new, 99)) * 1e3, "ms", "previous code, same steps",
                         float(np.percentile(prev, 99)) * 1e3, "< 15 ms",
                         float(np.percentile(new, 99)) < 0.015),
            ]
    site = ReflectorSite(plane_z_m=-1.5, speed_of_sound_m_s=343.0)
    for W in (1.0, 0.23):
        la = load_average()
        refl, _ = step_times(audio, ClassicalLocalizer(geom, reflector=site), time.perf_counter,
                             previous=False, W=W)
        plain, _ = step_times(audio, ClassicalLocalizer(geom), time.perf_counter,
                              previous=False, W=W)
        rows.append(BenchRow("core", f"full step fixed:{W:g} classical + ground reflection "
                             f"L_i median, wall (load {la:.1f})", float(np.median(refl)) * 1e3,
                             "ms", "classical without it, same steps",
                             float(np.median(plain)) * 1e3, "< 100 ms (one 10 Hz step)",
                             float(np.median(refl)) < 0.1))
    if LOCALIZER_ONNX.is_file():
        onnx = LocalizerSpec("onnx", LOCALIZER_ONNX)
        for clock, what in ((time.perf_counter, "wall"), (time.thread_time, "thread CPU")):
            la = load_average()
            new, _ = step_times(audio, make_localizer(onnx, geom),
                                clock, previous=False)
            rows += [
                BenchRow("core", f"full step fixed:1.0 onnx L_i median, {what} (load {la:.1f})",
                         float(np.median(new)) * 1e3, "ms", "", float("nan"),
                         "< 5 ms", float(np.median(new)) < 0.005),
                BenchRow("core", f"full step fixed:1.0 onnx L_i p99, {what} (load {la:.1f})",
                         float(np.percentile(new, 99)) * 1e3, "ms", "", float("nan"),
                         "< 15 ms", float(np.percentile(new, 99)) < 0.015),
            ]
    else:
        print(f"[bench core] {LOCALIZER_ONNX} not found: no ONNX-localizer step row",
              file=sys.stderr)
    return rows
