"""`cuas bench --suite fusion`: the site fusion's cost of one step (one scan) with 16 arrays.

A drone circles (20 m radius, 4 m/s, 20 m up) over a site of N arrays on a circle of 40 m
radius (heights 0-2 m); every array gives one bearing per 0.1 s step (sigma 0.4 deg, no range:
the fusion of three or more arrays uses bearings only). The measurements of a step are
pushed into a `gcs_plugin.loop.fusion.FusionTracker` (lag 0.3 s) one by one, as the fusion
node receives them; "one step" is the cost of pushing one step's N measurements, which
completes one scan (association, EKF updates, lifecycle) of the track. During the warm-up
only three arrays hear the drone (its track is born from their bearings, as when it comes
into the site), then all N; the timed steps are those of a tracked drone.

Figures: the median and p99 thread CPU (`time.thread_time`: what the step costs on one core)
of one step, after the track is confirmed, with 16 arrays (goal <= 2 ms) against 3 arrays
measured in the same run, the two trackers' steps interleaved so the machine's load falls
on both alike. The run checks that the fusion did track the drone (one confirmed track within
2 m of the truth at the end), so a broken fusion cannot bench fast.

Glossary: N arrays.
"""

from __future__ import annotations

import math
import time

import numpy as np

from adapters.clock import Utc
from gcs_plugin.loop.fusion import FusionTracker, tangent_basis
from gcs_plugin.types import Measurement, ProbeCues, TrackStatus
from sim_harness.bench.rows import BenchRow

UTC0 = Utc.parse("2025-01-01T00:00:00Z")
DT = 0.1
SIGMA_U = 0.007  # rad, 0.4 deg per tangent axis
RADIUS_M = 40.0
WARMUP_STEPS = 20
"""Steps before timing starts (the track is born, confirmed and settled)."""
GOAL_MS = 2.0


def site_origins(n_arrays: int) -> np.ndarray:
    """(N, 3) array origins, site ENU m: evenly on a circle, heights 0, 1, 2 m in turn."""
    a = 2.0 * math.pi * np.arange(n_arrays) / n_arrays
    return np.stack([RADIUS_M * np.cos(a), RADIUS_M * np.sin(a),
                     (np.arange(n_arrays) % 3).astype(float)], axis=1)


def drone_position(t: float) -> np.ndarray:
    """(3,) the drone at t s: 20 m up, circling the site's centre at 20 m radius, 4 m/s
    (so it stays among the arrays however long the bench runs)."""
    w = 4.0 / 20.0
    return np.array([20.0 * math.cos(w * t), 20.0 * math.sin(w * t), 20.0])


class FusionScenario:
    """The step-by-step measurements of one site (N arrays) and its FusionTracker."""

    def __init__(self, n_arrays: int, seed: int = 0) -> None:
        self.n_arrays = int(n_arrays)
        self.origins = site_origins(self.n_arrays)
        self.ids = [f"a{i}" for i in range(self.n_arrays)]
        self.cues = ProbeCues(Q=0.8, D=0.1, C_clo=0.95, tau=np.zeros(6), q=np.ones(6))
        self.rng = np.random.default_rng(seed)
        self.fusion = FusionTracker(lag_s=0.3)

    def measurements(self, k: int) -> list[Measurement]:
        """The bearings of step k (noisy, sigma SIGMA_U per tangent axis): of the first
        three arrays during the WARMUP_STEPS, of every array after."""
        t = k * DT
        p = drone_position(t)
        out = []
        n = 3 if k < WARMUP_STEPS else self.n_arrays
        for aid, o in zip(self.ids[:n], self.origins[:n], strict=True):
            d = p - o
            u = d / np.linalg.norm(d)
            v = u + tangent_basis(u) @ (SIGMA_U * self.rng.standard_normal(2))
            out.append(Measurement(array_id=aid, t_k=t, utc=UTC0 + t, u=v / np.linalg.norm(v),
                                   origin=o, sigma_u_rad=SIGMA_U, range_m=float("nan"),
                                   sigma_log_range=float("inf"), W=0.23, alpha=1.0,
                                   cues=self.cues))
        return out

    def step(self, k: int) -> tuple[float, float]:
        """Push step k's measurements; (thread CPU s, wall s) it took."""
        ms = self.measurements(k)  # built outside the timing: the node receives them
        c0, w0 = time.thread_time(), time.perf_counter()
        for m in ms:
            self.fusion.push(m)
        return time.thread_time() - c0, time.perf_counter() - w0

    def check_tracked(self, k_last: int) -> None:
        """Raise unless exactly one confirmed track is within 2 m of the drone at k_last."""
        utc = UTC0 + k_last * DT
        tracks = [tr for tr in self.fusion.tracks_at(utc) if tr.status == TrackStatus.CONFIRMED]
        truth = drone_position(k_last * DT)
        near = [tr for tr in tracks if np.linalg.norm(tr.x[:3] - truth) < 2.0]
        if len(tracks) != 1 or len(near) != 1:
            raise RuntimeError(f"fusion bench, {self.n_arrays} arrays: expected one confirmed "
                               f"track within 2 m of the drone, got {len(tracks)} confirmed, "
                               f"{len(near)} near")


def measure(n_steps: int, sizes: tuple[int, ...] = (16, 3)) -> dict[int, dict[str, float]]:
    """Per site size: median and p99 thread CPU and median wall of one step, ms, over
    `n_steps` timed steps (after WARMUP_STEPS), the sites' steps interleaved."""
    scen = {n: FusionScenario(n, seed=n) for n in sizes}
    cpu: dict[int, list[float]] = {n: [] for n in sizes}
    wall: dict[int, list[float]] = {n: [] for n in sizes}
    for k in range(WARMUP_STEPS + n_steps):
        for n, s in scen.items():
            c, w = s.step(k)
            if k >= WARMUP_STEPS:
                cpu[n].append(c)
                wall[n].append(w)
    k_last = WARMUP_STEPS + n_steps - 1
    for s in scen.values():
        s.check_tracked(k_last - 3)  # the newest scans still wait in the 0.3 s lag buffer
    return {n: {"cpu_ms": float(np.median(cpu[n]) * 1e3),
                "cpu_p99_ms": float(np.percentile(cpu[n], 99) * 1e3),
                "wall_ms": float(np.median(wall[n]) * 1e3)} for n in sizes}


def bench(quick: bool) -> list[BenchRow]:
    """The fusion rows: one step of 16 arrays against 3 in the same run (300 timed steps, 60
    when quick)."""
    r = measure(60 if quick else 300)
    big, base = r[16], r[3]
    return [
        BenchRow("fusion", f"fusion of 16 arrays, one step, median thread CPU (wall "
                 f"{big['wall_ms']:.2f} ms)", big["cpu_ms"], "ms",
                 "3 arrays, one step, same run", base["cpu_ms"], f"<= {GOAL_MS:g} ms",
                 big["cpu_ms"] <= GOAL_MS),
        BenchRow("fusion", "fusion of 16 arrays, one step, p99 thread CPU", big["cpu_p99_ms"],
                 "ms", "3 arrays, one step, p99, same run", base["cpu_p99_ms"]),
    ]
