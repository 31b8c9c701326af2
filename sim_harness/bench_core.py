"""`cuas bench --suite core`: probe cues and one full fixed-window step.

Figures (medians over repetitions, single thread, measured in the same run):
- probe_cues of a 4-channel 0.1 s probe at 48 kHz (mmaud-rig), against the plain
  per-pair reference `probe_cues_reference` as baseline (goal < 0.3 ms);
- one full pipeline step with fixed:1.0 and the classical localizer (probe cues +
  policy + localizer + tracker), against the probe cues alone as baseline.

The input is broadband noise from a point source (fractional delays), seeded.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable

import numpy as np

from gcs_plugin.aacs import AcousticStateExtractor, probe_cues_reference
from gcs_plugin.localizer import ClassicalLocalizer
from gcs_plugin.pipeline import Pipeline
from gcs_plugin.policy import FixedPolicy
from gcs_plugin.tracker import Tracker
from gcs_plugin.types import ArrayGeometry, AudioChunk
from sim_harness.bench import BenchRow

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


def _median_s(fn: Callable[[], object], reps: int) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def bench(quick: bool) -> list[BenchRow]:
    """Rows: probe_cues (ms) vs the per-pair reference; one full fixed-window step (ms)."""
    reps = 30 if quick else 300
    src = np.array([12.0, 9.0, 6.0])
    probe = _source(0.1, src)
    ex = AcousticStateExtractor(RIG, FS)
    t_fast = _median_s(lambda: ex.probe_cues(probe), reps)
    t_ref = _median_s(lambda: probe_cues_reference(probe, RIG, FS), max(5, reps // 10))
    rows = [BenchRow(suite="core", name="probe_cues 4 ch x 0.1 s @ 48 kHz", value=t_fast * 1e3,
                     unit="ms", baseline_name="per-pair reference", baseline_value=t_ref * 1e3,
                     goal="< 0.3 ms", met=t_fast * 1e3 < 0.3)]

    geom = ArrayGeometry(RIG, FS, "bench")
    audio = _source(4.0 if quick else 8.0, src, seed=1)
    pipe = Pipeline(geom, ex, FixedPolicy(1.0, 1.0), ClassicalLocalizer(geom), Tracker())
    steps = []
    for seq, a in zip(itertools.count(), range(0, audio.shape[1], 960), strict=False):
        steps += pipe.push(AudioChunk("bench", seq, a, 0, FS, audio[:, a:a + 960]))
    full = [s.estimate.L_i for s in steps if s.estimate.W == 1.0]
    rows.append(BenchRow(suite="core", name="full step fixed:1.0 classical (L_i)",
                         value=float(np.median(full)) * 1e3, unit="ms",
                         baseline_name="probe_cues alone", baseline_value=t_fast * 1e3,
                         goal="< 100 ms (one step at 10 Hz)",
                         met=float(np.median(full)) < 0.1))
    return rows
