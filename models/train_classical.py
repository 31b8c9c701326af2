"""`cuas train classical`: calibrate the classical localizer's band source level and range.

1. The band source level at 1 m on the training sessions
   (`calibrate_source_level`, default benchmark rooftop-train).
2. The range calibration for drones of unknown loudness
   (`gcs_plugin.acoustic.range_calibration`): r0 = the geometric-mean range (about the array
   centroid) of the training sessions' truth, w fitted on a validation benchmark
   (default rooftop-val-levels: the validation spans heard at -8..+8 dB), over windows
   of FIT_WINDOWS_S, every `--range-fit-stride`-th truth row. `--range-fit-benchmark ''`
   skips it. A test benchmark is refused.
3. The reflection fusion (`gcs_plugin.acoustic.reflection_ranging`): how the range fix from the
   ground reflection is weighed against the (range-calibrated) level range, chosen on a
   grid of (width_scale, delay_sigma_m, min_peak_score) on the same validation benchmark
   (`--reflection-fit-benchmark`, default rooftop-val-levels; '' skips it), each
   session's reflecting plane and temperature from its meta.toml.

It is training, so it lives in models (not in the runtime's gcs_plugin): its default input
is a simulated benchmark (`sim_harness.world.benchmarks.materialize_benchmark`) and it
scores with models.eval_localizer, both of which only models may import.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from adapters.session import Session, read_session
from gcs_plugin.acoustic.localizer import (
    DEFAULT_BAND_HZ,
    BandLevel,
    ClassicalCalibration,
    ClassicalLocalizer,
)
from gcs_plugin.acoustic.range_calibration import RangeCalibration, fit_weight, prior_range
from gcs_plugin.acoustic.reflection_ranging import (
    ReflectionFusion,
    ReflectionRanger,
    site_from_scene,
)
from gcs_plugin.artifacts import CLASSICAL_JSON
from models.eval_localizer import classical_predictions, eval_windows, truth_ranges
from sim_harness.world.benchmarks import materialize_benchmark

FIT_WINDOWS_S = (0.23, 0.5, 1.0, 2.0)
WIDTH_SCALES = (0.1, 0.25, 0.5, 1.0)
DELAY_SIGMAS_M = (0.0, 0.005, 0.01, 0.02, 0.05)
MIN_PEAK_SCORES = (0.0, 0.01, 0.015, 0.02, 0.03, 0.04)


def calibrate_source_level(sessions: list[Any], band_hz: tuple[float, float] = DEFAULT_BAND_HZ,
                           window_s: float = 1.0, hop_s: float = 0.5,
                           ) -> ClassicalCalibration:
    """Fit the band source level at 1 m from sessions with truth.

    For each window (window_s long, every hop_s) where the drone is present:
    L_src = L_rx + 20 log10(r_true), r_true the truth range at the window centre.
    The calibration is the median over all such windows.

    Args:
        sessions: `adapters.session.Session` objects or session directories.
        band_hz: analysis band, Hz.

    Raises:
        ValueError: no session has truth with the drone present.
    """
    levels: list[float] = []
    names: list[str] = []
    for s in sessions:
        sess: Session = s if isinstance(s, Session) else read_session(s)
        names.append(str(s) if not isinstance(s, Session) else sess.geometry.array_id)
        if sess.truth is None:
            continue
        bl = BandLevel(sess.fs, band_hz, sess.full_scale_pa)
        n = int(window_s * sess.fs)
        hop = int(hop_s * sess.fs)
        centre = sess.geometry.mic_positions.mean(axis=0)
        for start in range(0, sess.audio.shape[1] - n + 1, hop):
            tc = (start + n / 2) / sess.fs
            if not bool(sess.truth.present_at(tc)):
                continue
            r = float(np.linalg.norm(sess.truth.position_at(tc) - centre))
            levels.append(bl.level_db(sess.audio[:, start:start + n]) + 20 * math.log10(r))
    if not levels:
        raise ValueError("calibrate_source_level: no session has truth with the drone "
                         "present")
    arr = np.asarray(levels)
    return ClassicalCalibration(source_level_db=float(np.median(arr)), band_hz=band_hz,
                                n_steps=len(levels), spread_db=float(arr.std()),
                                sessions=tuple(names))


def fit_range_calibration(cal: ClassicalCalibration, prior_dirs: list[Path],
                          fit_dirs: list[Path], stride: int = 10
                          ) -> tuple[RangeCalibration, dict[str, Any]]:
    """The classical localizer's range calibration: r0 from the truth of prior_dirs (range
    about each session's array centroid), w fitted on fit_dirs. Returns it and the fit's
    record (for the JSON)."""
    r0 = prior_range(truth_ranges(prior_dirs, about_centroid=True))
    raw = dataclasses.replace(cal, range_calibration=None, range_calibration_fit=None)
    truth, pred = classical_predictions(fit_dirs, FIT_WINDOWS_S, stride, raw)
    c = np.asarray(read_session(fit_dirs[0], load_audio=False).geometry.mic_positions).mean(0)
    w, table = fit_weight([(pred[W] - c, truth[W] - c) for W in FIT_WINDOWS_S], r0)
    return RangeCalibration(w, r0), {
        "fit_windows": {f"W={W:g}": int(len(truth[W])) for W in FIT_WINDOWS_S},
        "objective": "mean over W of E, m; grid of w step 0.05",
        "E_by_weight": {f"{k:g}": v for k, v in table.items()},
    }


def fusion_key(f: ReflectionFusion) -> str:
    """The key of a fusion in the fit's E table."""
    return f"ws={f.width_scale:g},ds={f.delay_sigma_m:g},mp={f.min_peak_score:g}"


def fit_reflection_fusion(cal: ClassicalCalibration, fit_dirs: list[Path], stride: int = 10,
                          progress: bool = True) -> tuple[ReflectionFusion, dict[str, Any]]:
    """The reflection fusion with the lowest mean over FIT_WINDOWS_S of E (m) on fit_dirs
    (sessions with truth and a reflecting plane in their meta), the grid WIDTH_SCALES x
    DELAY_SIGMAS_M, the level range from `cal`. Returns it and the fit's record.

    Raises:
        ValueError: a session records no reflecting plane or has no truth.
    """

    grid = [ReflectionFusion(ws, ds, mp) for ws in WIDTH_SCALES for ds in DELAY_SIGMAS_M
            for mp in MIN_PEAK_SCORES]
    err: dict[float, list[list[float]]] = {W: [] for W in FIT_WINDOWS_S}
    level: dict[float, list[float]] = {W: [] for W in FIT_WINDOWS_S}
    for d in tqdm(fit_dirs, desc="reflection fit", disable=not progress):
        s = read_session(d)
        site = site_from_scene(s.scene)
        if site is None or s.truth is None:
            raise ValueError(f"session {d} has no reflecting plane or no truth in its meta; "
                             "cannot fit the reflection fusion on it")
        loc = ClassicalLocalizer(s.geometry, calibration=cal, full_scale_pa=s.full_scale_pa,
                                 c=site.speed_of_sound_m_s)
        ranger = ReflectionRanger(s.geometry.mic_positions, s.fs, site)
        for W, win, g in eval_windows(s, FIT_WINDOWS_S, stride):
            p0 = loc.localize(win, 1.0) - ranger.centre
            r0 = float(np.linalg.norm(p0))
            level[W].append(float(np.linalg.norm(p0 + ranger.centre - g)))
            prof = ranger.profile(win, p0 / r0)
            err[W].append([float(np.linalg.norm(
                ranger.fuse_profile(prof, r0, loc.sigma_logr, f).position - g)) for f in grid])
    table = np.mean([np.mean(err[W], axis=0) for W in FIT_WINDOWS_S], axis=0)
    best = grid[int(np.argmin(table))]
    return best, {
        "fit_windows": {f"W={W:g}": len(err[W]) for W in FIT_WINDOWS_S},
        "objective": "mean over W of E, m; grid width_scale x delay_sigma_m x min_peak_score",
        "E_level_only": float(np.mean([np.mean(level[W]) for W in FIT_WINDOWS_S])),
        "E_by_fusion": {fusion_key(f): float(v) for f, v in zip(grid, table, strict=True)},
    }


def calibrate_main(argv: list[str]) -> int:
    """`cuas train classical [SESSION ...] [--benchmark NAME] [--cache DIR] [--out PATH]`.

    Calibrates the source level on the given session directories, or (default) on every
    session of the benchmark (default rooftop-train, simulated into --cache if missing),
    and writes the JSON (default models/artifacts/classical.json).
    """
    p = argparse.ArgumentParser(prog="cuas train classical",
                                description="calibrate the classical localizer's source level")
    p.add_argument("sessions", nargs="*", type=Path, help="session directories with truth")
    p.add_argument("--benchmark", default="rooftop-train",
                   help="benchmark to use when no session is given (default rooftop-train)")
    p.add_argument("--cache", type=Path, default=Path("data_cache"),
                   help="where benchmark sessions live / are simulated (default data_cache)")
    p.add_argument("--quick", action="store_true", help="the benchmark's short quick sessions")
    p.add_argument("--out", type=Path, default=CLASSICAL_JSON, help="output JSON")
    p.add_argument("--range-fit-benchmark", default="rooftop-val-levels",
                   help="validation benchmark the range calibration's weight is fitted on "
                        "(default rooftop-val-levels; '' to skip; never a test benchmark)")
    p.add_argument("--range-fit-stride", type=int, default=10,
                   help="every n-th truth row of the range-fit benchmark (default 10)")
    p.add_argument("--reflection-fit-benchmark", default="rooftop-val-levels",
                   help="validation benchmark the reflection fusion is chosen on (default "
                        "rooftop-val-levels; '' to skip; never a test benchmark)")
    p.add_argument("--reflection-fit-stride", type=int, default=10,
                   help="every n-th truth row of the reflection-fit benchmark (default 10)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if "test" in args.reflection_fit_benchmark:
        raise ValueError(f"refusing to fit on test benchmark {args.reflection_fit_benchmark!r}"
                         ": test sets are for reporting only")
    if args.reflection_fit_stride < 1:
        raise ValueError(f"--reflection-fit-stride must be >= 1, got "
                         f"{args.reflection_fit_stride}")
    if "test" in args.range_fit_benchmark:
        raise ValueError(f"refusing to fit on test benchmark {args.range_fit_benchmark!r}: "
                         "test sets are for reporting only")
    if args.range_fit_stride < 1:
        raise ValueError(f"--range-fit-stride must be >= 1, got {args.range_fit_stride}")
    sessions: list[Path] = list(args.sessions)
    if not sessions:
        sessions = materialize_benchmark(args.benchmark, args.cache, quick=args.quick)
    for s in sessions:
        if not Path(s).is_dir():
            raise FileNotFoundError(f"session directory {s} does not exist")
    cal = calibrate_source_level([Path(s) for s in sessions])
    print(f"source level {cal.source_level_db:.2f} dB SPL at 1 m in {cal.band_hz[0]:g}-"
          f"{cal.band_hz[1]:g} Hz (spread {cal.spread_db:.2f} dB over {cal.n_steps} windows of "
          f"{len(sessions)} sessions)")
    if args.range_fit_benchmark:
        t0 = time.perf_counter()
        fit_dirs = materialize_benchmark(args.range_fit_benchmark, args.cache, quick=args.quick)
        rc, info = fit_range_calibration(cal, [Path(s) for s in sessions],
                                         [Path(d) for d in fit_dirs], args.range_fit_stride)
        info = {"fitted_on": args.range_fit_benchmark, "fit_stride": args.range_fit_stride,
                "prior_range_from": "geometric mean of the calibration sessions' truth ranges "
                                    "about the array centroid", **info,
                "wall_s": round(time.perf_counter() - t0, 1)}
        cal = dataclasses.replace(cal, range_calibration=rc, range_calibration_fit=info)
        e = info["E_by_weight"]
        print(f"range calibration: w = {rc.weight:g}, r0 = {rc.prior_range_m:.2f} m (E "
              f"{e[f'{rc.weight:g}']:.3f} m vs {e['1']:.3f} m without, on "
              f"{args.range_fit_benchmark})")
    if args.reflection_fit_benchmark:
        t0 = time.perf_counter()
        fit_dirs = materialize_benchmark(args.reflection_fit_benchmark, args.cache,
                                         quick=args.quick)
        fusion, info = fit_reflection_fusion(cal, [Path(d) for d in fit_dirs],
                                             args.reflection_fit_stride,
                                             progress=not args.no_progress)
        info = {"fitted_on": args.reflection_fit_benchmark,
                "fit_stride": args.reflection_fit_stride, **info,
                "wall_s": round(time.perf_counter() - t0, 1)}
        cal = dataclasses.replace(cal, reflection=fusion, reflection_fit=info)
        key = fusion_key(fusion)
        print(f"reflection fusion: width_scale {fusion.width_scale:g}, delay_sigma "
              f"{fusion.delay_sigma_m:g} m, min_peak_score {fusion.min_peak_score:g} (E "
              f"{info['E_by_fusion'][key]:.3f} m vs "
              f"{info['E_level_only']:.3f} m with the level range only, on "
              f"{args.reflection_fit_benchmark})")
    cal.to_json(args.out)
    print(f"-> {args.out}")
    return 0
