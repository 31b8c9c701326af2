"""`cuas bench --suite sim`: simulator speed.

Figures:
- seconds of audio simulated per wall second for a 60 s `rooftop` session with
  `mmaud-rig` (mavic2 on the MMAUD Mavic2 flight), median of repeats; goal >= 30x
  real time on one core. Also the same per second of process CPU time (robust
  on a shared machine).
- the fractional-delay read of the propagation stage (4 mics, 1 s of audio):
  the Farrow-form Lagrange-7 read used by the simulator against a naive
  reference that computes the 8 Lagrange weights per sample and mic.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from sim_harness.bench.rows import BenchRow
from sim_harness.world.acoustics import _OFFS, fractional_read
from sim_harness.world.simulate import SimConfig, simulate_session


def fractional_read_naive(x: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """Reference Lagrange-7 read: weights prod_{i != j} (mu - o_i) / (o_j - o_i) per sample.

    Args:
        x: (S,) signal. pos: (M, N) fractional positions. Returns (M, N) float64.
    """
    k = np.floor(pos).astype(np.int64)
    mu = pos - k
    out = np.zeros(pos.shape)
    for oj in _OFFS:
        w = np.ones(pos.shape)
        for oi in _OFFS:
            if oi != oj:
                w *= (mu - oi) / (oj - oi)
        out += w * x[k + oj]
    return out


def _median_time(fn: object, repeats: int) -> tuple[float, float]:
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()  # type: ignore[operator]
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def bench(quick: bool) -> list[BenchRow]:
    """Simulator speed rows (quick: 10 s session, 1 repeat)."""
    dur = 10.0 if quick else 60.0
    repeats = 1 if quick else 3
    cfg = SimConfig(scene="rooftop", array="mmaud-rig", drone="mavic2",
                    trajectory="mmaud:Mavic2", start_s=30.0, duration_s=dur, seed=1)
    simulate_session(SimConfig(scene="rooftop", duration_s=1.0, seed=0))  # warm caches/imports
    wall, cpu = _median_time(lambda: simulate_session(cfg), repeats)
    threads = os.environ.get("OMP_NUM_THREADS", "unset")
    rows = [
        BenchRow("sim", f"rooftop mmaud-rig {dur:.0f} s session, audio s / wall s", dur / wall,
                 "x realtime", goal=">= 30x realtime", met=dur / wall >= 30.0),
        BenchRow("sim", f"same, audio s / CPU s (OMP_NUM_THREADS={threads})", dur / cpu,
                 "x realtime", goal=">= 30x realtime per core", met=dur / cpu >= 30.0),
    ]
    rng = np.random.default_rng(0)
    x = rng.standard_normal(60000).astype(np.float32)
    pos = np.stack([np.linspace(1000.0, 49000.0, 48000) + 0.37 * m for m in range(4)])
    fast, _ = _median_time(lambda: fractional_read(x, pos), 3 if quick else 7)
    naive, _ = _median_time(lambda: fractional_read_naive(x, pos), 3 if quick else 7)
    rows.append(BenchRow("sim", "fractional delay read, 4 mics x 1 s (Farrow Lagrange-7)",
                         fast * 1e3, "ms", baseline_name="naive per-sample Lagrange weights",
                         baseline_value=naive * 1e3))
    return rows
