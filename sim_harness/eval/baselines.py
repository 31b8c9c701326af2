"""Baselines that need no audio: the constant predictor of the evaluation tables.

Glossary: K truth rows (10 Hz), S sessions.

The constant predictor answers every step with one fixed point: the mean
position of the drone over the training set (`rooftop-train`), averaged over
every truth row in which the drone is present. It is what a localizer that
learned nothing but the training distribution would say, so any method worth
having must beat it. The training truth is computed from the benchmark's
configs exactly as the simulator computes `truth.csv` (trajectory read at
flight time start_s + t, scaled about the array origin), without
synthesising any audio; a test checks it against simulated sessions.
"""

from __future__ import annotations

import numpy as np

from adapters.session import Truth
from sim_harness.world.benchmarks import get_benchmark
from sim_harness.world.simulate import TRUTH_RATE_HZ, SimConfig
from sim_harness.world.trajectories import load_trajectory

TRAIN_BENCHMARK = "rooftop-train"


def config_truth(cfg: SimConfig) -> Truth:
    """The truth.csv that `simulate_session(cfg)` writes, without the audio.

    Returns:
        Truth with t (K,) s since session start, pos (K, 3) m ENU, present (K,).

    Raises:
        ValueError: the config has no trajectory (`none`), so no truth to average.
    """
    scene = cfg.resolved_scene()
    traj = load_trajectory(cfg.trajectory, cfg.seed, cfg.duration_s, scene.max_range_m)
    if traj is None:
        raise ValueError(f"config with trajectory {cfg.trajectory!r} has no drone, no truth")
    if cfg.range_scale != 1.0:
        traj = traj.scaled(cfg.range_scale)
    if cfg.rotate_deg != 0.0:
        traj = traj.rotated(cfg.rotate_deg)
    if cfg.duration_s is not None:
        dur = float(cfg.duration_s)
    else:
        dur = traj.duration_s - cfg.start_s
        if dur <= 0:
            raise ValueError(f"start {cfg.start_s} s is past the end of {cfg.trajectory}")
    t = np.arange(int(np.ceil(dur * TRUTH_RATE_HZ - 1e-9))) / TRUTH_RATE_HZ
    pos = np.asarray(traj.position(cfg.start_s + t), dtype=np.float64).reshape(-1, 3)
    present = np.ones(t.shape, dtype=bool)
    for a, b in cfg.absent:
        present &= ~((t >= a) & (t <= b))
    return Truth(t=t, pos=pos, present=present)


def mean_training_position(benchmark: str = TRAIN_BENCHMARK) -> np.ndarray:
    """(3,) m: mean truth position over every present row of `benchmark` (full, not quick).

    Raises:
        ValueError: unknown benchmark, or no present truth row in it.
    """
    rows = [tr.pos[tr.present] for tr in (config_truth(c) for c in get_benchmark(benchmark))]
    allpos = np.concatenate(rows, axis=0) if rows else np.zeros((0, 3))
    if allpos.shape[0] == 0:
        raise ValueError(f"benchmark {benchmark!r} has no present truth row to average")
    return allpos.mean(axis=0)


def constant_prediction(t_k: np.ndarray, position: np.ndarray) -> np.ndarray:
    """(K, 3) m: `position` (3,) repeated for every step time t_k (K,) s."""
    p = np.asarray(position, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ValueError(f"constant position must be 3 finite metres, got {position!r}")
    return np.tile(p, (np.asarray(t_k).reshape(-1).shape[0], 1))
