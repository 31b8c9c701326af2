"""`cuas eval` on a site benchmark: every array's pipeline, then the fusion, per cell.

Glossary: S site sessions, A arrays per site, C cells.

A site benchmark (sim_harness.world.benchmarks.SITE_BENCHMARKS: rooftop-test-tri3,
carpark-test-quad4, rooftop-absent-tri3 and the -val sets) is scored in two stages:

1. **Arrays.** Each (cell, site session, array) is one single-array replay of
   SITE/arrays/<id> with sim_harness.eval.evaluate's `run_task` (the same task, steps.npz,
   result.json and resumability as a single-array benchmark; the array's metrics are against
   that array's own truth, in its frame). These are the expensive part: C x S x A replays,
   run in `--jobs` processes. A set of several drones (evaluate.benchmark_sources) runs
   them with the pipeline's multi-source front-end on and stores each step's further
   bearings (evaluate.SOURCE_KEYS in steps.npz), which stage 2 gives back to the fusion
   (`steps_from_arrays`).
2. **Fusion.** Each (cell, site session) then feeds its arrays' steps, in arrival (UTC)
   order, through `gcs_plugin.loop.site_fusion.SiteFusion` (sim_harness.eval.site_replay's
   `fuse_arrays`, the path `cuas replay SITE` takes) and scores the fused track against the
   site truth. Seconds per session; always recomputed (cheap), so a change in the fusion
   needs no new replay.

Outputs under OUT/BENCH[-quick]:

    runs/CELL_ID/SITE/arrays/ID/{result.json, steps.npz, tracks.csv}   stage 1
    runs/CELL_ID/SITE/fused/{steps.npz, result.json}                   stage 2: STEP_KEYS
                                        of the fused rows (site frame) plus nees, n_meas
                                        (arrays that measured), n_used (measurements that
                                        updated a track), n_tracks (live tracks) per scan
    runs/CELL_ID/SITE/fused/mot.npz    per-scan GOSPA, every confirmed track row and the
                                        truth rows (sim_harness.eval.mot_eval)
    metrics.json, metrics.csv   per cell, pooled over every scan of every site session:
                                the fused metrics (evaluate.ALL_METRIC_KEYS plus NEES, the
                                2-array triangulation and the confirmed-track count),
                                "arrays": {ID: the same keys for that array alone, pooled},
                                and "mot": every confirmed fused track against every drone
                                (sim_harness.eval.mot_eval.pool_mot: GOSPA and its loc /
                                missed / false parts, per-drone E and detect, false tracks,
                                id switches, swap events, fragmentations; "sessions_mot"
                                per session); metrics.csv's mot_* columns
    manifest.json               commit, command, cells, sessions, wall time

Several drones (the -pair and -trio sets): the single-target metrics score each scan's
primary track against the drone nearest to it (sim_harness.eval.drone_truth), and "mot"
scores every confirmed track against every drone. Each array's truth in stage 1 is chosen
the same way (nearest the array's estimate).

The constant predictor scores the mean rooftop-train position (array a's frame, which is
the site frame of every preset layout: array a stands at the site origin with yaw 0).
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from collections.abc import Sequence
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from adapters.clock import Utc
from adapters.output_dir import prepare_output_dir
from adapters.session import read_session
from adapters.site_session import ARRAYS_DIR, SiteSession, read_site_session
from gcs_plugin.acoustic.uncertainty import load_uncertainty
from gcs_plugin.cues.tracks_csv import cue_positions
from gcs_plugin.loop.pipeline import StepResult
from gcs_plugin.loop.site_fusion import DEFAULT_FUSION, FusionOptions
from gcs_plugin.types import (
    AcousticState,
    Action,
    DirectionDetection,
    Estimate,
    Track,
    TrackStatus,
)
from sim_harness.eval import evaluate
from sim_harness.eval.baselines import mean_training_position
from sim_harness.eval.drone_truth import single_target_truth
from sim_harness.eval.evaluate import (
    ALL_METRIC_KEYS,
    STEP_DTYPES,
    STEP_KEYS,
    Cell,
    EvalConfig,
    Task,
    _atomic_json,
    _run_tasks,
    _save_steps,
    all_metrics_of,
    benchmark_sources,
    concat_steps,
    explicit_plan,
    fingerprint,
    git_commit,
    is_eval_output,
    load_steps,
    missing_reason,
    run_constant,
)
from sim_harness.eval.mot_eval import mot_of_scans, pool_mot, save_mot, scan_times
from sim_harness.eval.site_replay import (
    confirmed_track_ids,
    fuse_arrays,
    fused_steps,
    nees,
    nees_summary,
)
from sim_harness.world.benchmarks import SITE_BENCHMARKS, materialize_benchmark

SITE_POLICIES = ("fixed:0.23", "adaptive")
"""The default policies of a site benchmark's cells (crossed with --localizers)."""
FUSED_DIR = "fused"
SITE_KEYS = ("NEES_mean", "NEES_in95", "confirmed_tracks", "E_multi", "E_single",
             "steps_multi", "E_track_multi", "E_track_single")
"""The fused metrics beyond ALL_METRIC_KEYS: the NEES of the confirmed track, distinct
tracks ever confirmed, and E / E_track split by scans where >= 2 measurements updated a
track (multi: crossing bearings) or exactly 1 did (single)."""


def site_cells(cfg: EvalConfig) -> list[Cell]:
    """The cells of a site benchmark: --policies (default SITE_POLICIES) x --localizers,
    plus the constant predictor (no causal cells)."""
    policies = tuple(cfg.policies) if cfg.policies is not None else SITE_POLICIES
    return explicit_plan([*policies, "constant"], cfg.localizers, ())


def array_ids(site_dir: Path) -> tuple[str, ...]:
    """The array ids of a site session (its meta.toml, no audio read)."""
    return read_site_session(site_dir, load_audio=False).array_ids


def array_tasks(cells: Sequence[Cell], site_dirs: Sequence[Path], runs: Path,
                model: Path, sources: str = "single") -> list[Task]:
    """Stage 1: one evaluate.Task per (cell, site session, array), cells that can run only;
    sources: the pipelines' front-end (evaluate.benchmark_sources)."""
    out: list[Task] = []
    ids = {s: array_ids(s) for s in site_dirs}
    for c in cells:
        if c.policy == "constant" or missing_reason(c, model) is not None:
            continue
        fp = fingerprint(c, model, sources)
        for s in site_dirs:
            out += [Task(c, s / ARRAYS_DIR / a, runs / c.cell_id / s.name / ARRAYS_DIR / a,
                         fp, model, sources) for a in ids[s]]
    return out


def bench_out(cfg: EvalConfig) -> Path:
    """OUT/BENCH or OUT/BENCH-quick."""
    return Path(cfg.out) / (f"{cfg.benchmark}-quick" if cfg.quick else cfg.benchmark)


def run_array_replays(cfg: EvalConfig, cells: Sequence[Cell] | None = None) -> list[Path]:
    """Materialize the benchmark and run (or resume) stage 1; returns the site sessions."""
    if cfg.benchmark not in SITE_BENCHMARKS:
        raise ValueError(f"{cfg.benchmark!r} is not a site benchmark "
                         f"({', '.join(SITE_BENCHMARKS)})")
    sites = materialize_benchmark(cfg.benchmark, cfg.cache_dir, quick=cfg.quick,
                                  progress=cfg.progress)
    runs = bench_out(cfg) / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    tasks = array_tasks(site_cells(cfg) if cells is None else cells, sites, runs,
                        cfg.localizer_model, benchmark_sources(cfg.benchmark))
    _run_tasks(tasks, cfg.jobs, cfg.progress, f"eval {bench_out(cfg).name} arrays")
    return sites


# -- stage 2 ---------------------------------------------------------------------------------
def steps_from_arrays(arrays: dict[str, np.ndarray], utc0: Utc) -> list[StepResult]:
    """The StepResults a fusion needs (estimate, cues, W, alpha, times, the further
    sources of a multi-source replay) back from one array's steps.npz; utc0: that array's
    stream start. The track is not stored: NONE. A steps.npz without SOURCE_KEYS (a
    single-source replay, or one written before they existed) gives sources ()."""
    out = []
    nan6 = np.full(6, np.nan)
    srcs = source_detections(arrays)
    for k in range(arrays["t_k"].shape[0]):
        t_k, t_out = float(arrays["t_k"][k]), float(arrays["t_out"][k])
        Q, D, C, xb = (float(v) for v in arrays["state"][k])
        W, a = float(arrays["W"][k]), float(arrays["alpha"][k])
        est = Estimate(t_k=t_k, W=W, alpha=a, p=np.asarray(arrays["est"][k], dtype=np.float64),
                       t_out=t_out, L_i=float(arrays["L_i"][k]))
        tr = Track(track_id=0, t=t_k, x=nan6, P=np.full((6, 6), np.nan), xi=float("nan"),
                   xi_bar=xb, status=TrackStatus.NONE, utc=utc0 + t_k)
        st = AcousticState(Q, D, C, xb)
        out.append(StepResult(t_k=t_k, cues=st, state=st,  # type: ignore[arg-type]
                              action=Action(W=W, alpha=a), estimate=est, track=tr,
                              localized=bool(arrays["localized"][k]), gap=False,
                              utc_k=utc0 + t_k, utc_out=utc0 + t_out, sources=srcs[k]))
    return out


def source_detections(arrays: dict[str, np.ndarray]) -> list[tuple[DirectionDetection, ...]]:
    """Per step, the DirectionDetections stored as SOURCE_KEYS (NaN rows are padding);
    all () without them."""
    K = arrays["t_k"].shape[0]
    if "src_u" not in arrays:
        return [()] * K
    u = arrays["src_u"].astype(np.float64)
    out: list[tuple[DirectionDetection, ...]] = []
    for k in range(K):
        row = []
        for j in range(u.shape[1]):
            if not np.all(np.isfinite(u[k, j])):
                continue
            v = u[k, j] / np.linalg.norm(u[k, j])  # float32 storage: renormalise
            row.append(DirectionDetection(u=v, sigma_u_rad=float(arrays["src_sigma"][k, j]),
                                          score=float(arrays["src_score"][k, j])))
        out.append(tuple(row))
    return out


def fuse_site_cell(cell: Cell, site_dir: Path, runs: Path,
                   options: FusionOptions = DEFAULT_FUSION) -> dict[str, Any]:
    """Stage 2 of one (cell, site session): fuse its arrays' stage-1 steps, score against
    the site truth, write runs/CELL/SITE/fused/{steps.npz, result.json}; returns the result."""
    site = read_site_session(site_dir, load_audio=False)
    cdir = runs / cell.cell_id / site_dir.name
    steps = {a: steps_from_arrays(load_steps(cdir / ARRAYS_DIR / a),
                                  read_session(site_dir / ARRAYS_DIR / a, load_audio=False).utc0)
             for a in site.array_ids}
    scans = fuse_arrays(steps, {a: site.placement(a) for a in site.array_ids},
                        load_uncertainty(cell.localizer), site.utc_start, options)
    rows = fused_steps(scans, site.utc_start)
    arrays = fused_arrays(rows, [len(fs.measurements) for fs in scans], site)
    arrays["n_used"] = np.array([fs.scan.n_used for fs in scans], dtype=np.int16)
    arrays["n_tracks"] = np.array([len(fs.scan.tracks) for fs in scans], dtype=np.int16)
    out = cdir / FUSED_DIR
    out.mkdir(parents=True, exist_ok=True)
    _save_steps(out, arrays)
    if site.truth is None:  # fused_arrays has refused it already; for the type checker
        raise ValueError(f"site session {site_dir} has no truth")
    mot, track_rows = mot_of_scans(scans, site.truth)
    save_mot(out, mot, scan_times(scans), track_rows, site.truth)
    res = {"status": "ok", "cell": cell.name, "session": site_dir.name,
           "confirmed_tracks": len(confirmed_track_ids(scans)),
           "metrics": site_metrics(arrays) | {"confirmed_tracks":
                                              len(confirmed_track_ids(scans))},
           "mot": mot.as_dict(), "options": asdict(options)}
    _atomic_json(out / "result.json", res)
    return res


def fused_arrays(rows: Sequence[StepResult], n_meas: Sequence[int], site: SiteSession
                 ) -> dict[str, np.ndarray]:
    """The STEP_KEYS arrays of fused rows (site frame, vs the site truth) plus "nees" (K,)
    and "n_meas" (K,) the arrays that measured in each scan."""
    K = len(rows)
    tk = np.array([s.t_k for s in rows], dtype=np.float64)
    t_out = np.array([s.estimate.t_out for s in rows], dtype=np.float64)
    if site.truth is None:
        raise ValueError("a site session without truth cannot be scored")
    est = np.array([s.estimate.p for s in rows]).reshape(-1, 3)
    track = np.array([s.track.x[:3] for s in rows]).reshape(-1, 3)
    # several drones: the one nearest the track (else the estimate) at each scan
    truth, present = single_target_truth(site.truth, tk,
                                         np.where(np.isfinite(track), track, est))
    cue = cue_positions(list(rows)).reshape(-1, 3)
    truth_out, present_out = single_target_truth(site.truth, t_out, cue)
    conf = np.array([s.track.status == TrackStatus.CONFIRMED for s in rows], dtype=bool)
    arrays: dict[str, np.ndarray] = {
        "t_k": tk, "est": est, "truth": truth, "present": present,
        "W": np.array([s.estimate.W for s in rows]), "alpha": np.array(
            [s.estimate.alpha for s in rows]),
        "L_i": np.array([s.estimate.L_i for s in rows]),
        "state": np.full((K, 4), np.nan), "localized": np.array([s.localized for s in rows]),
        "confirmed": conf, "track": track, "t_out": t_out, "cue": cue,
        "truth_out": truth_out, "present_out": present_out}
    arrays = {k: np.asarray(arrays[k]).astype(STEP_DTYPES[k]) for k in STEP_KEYS}
    arrays["nees"] = nees(rows, truth, present)
    arrays["n_meas"] = np.asarray(n_meas, dtype=np.int16)
    return arrays


def site_metrics(arrays: dict[str, np.ndarray]) -> dict[str, float | int]:
    """ALL_METRIC_KEYS of fused steps, plus the NEES summary and the multi/single split."""
    m: dict[str, float | int] = dict(all_metrics_of(arrays))
    m |= nees_summary(arrays["nees"])
    e = np.linalg.norm(arrays["est"].astype(np.float64) - arrays["truth"], axis=1)
    et = np.linalg.norm(arrays["track"].astype(np.float64) - arrays["truth"], axis=1)
    ok = arrays["present"] & np.isfinite(e)
    okt = arrays["present"] & arrays["confirmed"] & np.isfinite(et)
    n = arrays["n_used"] if "n_used" in arrays else arrays["n_meas"]
    multi, single = n >= 2, n == 1

    def mean(v: np.ndarray, mask: np.ndarray) -> float:
        return float(v[mask].mean()) if mask.any() else float("nan")

    m |= {"E_multi": mean(e, ok & multi), "E_single": mean(e, ok & single),
          "steps_multi": int((ok & multi).sum()), "E_track_multi": mean(et, okt & multi),
          "E_track_single": mean(et, okt & single)}
    return m


def aggregate_site_cell(cell: Cell, sites: Sequence[Path], runs: Path,
                        results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """One cell of metrics.json: fused metrics pooled over every scan of every site session,
    and each array alone pooled over the benchmark ("arrays")."""
    entry: dict[str, Any] = {"policy": cell.policy, "localizer": cell.localizer,
                             "label": cell.label or cell.policy, "role": cell.role,
                             "cell_id": cell.cell_id}
    bad = {s.name: results.get(s.name, {}).get("reason", "not run") for s in sites
           if results.get(s.name, {}).get("status") != "ok"}
    if bad:
        return entry | {"status": "error", "reason": "; ".join(sorted(set(bad.values()))),
                        "metrics": None, "arrays": {}, "sessions": {}}
    if cell.policy == "constant":
        parts = [load_steps(runs / cell.cell_id / s.name) for s in sites]
        return entry | {"status": "ok", "metrics": all_metrics_of(concat_steps(parts)),
                        "arrays": {}, "sessions": {s.name: results[s.name]["metrics"]
                                                   for s in sites}}
    fused = concat_steps([load_steps(runs / cell.cell_id / s.name / FUSED_DIR) for s in sites])
    m = site_metrics(fused) | {"confirmed_tracks": int(sum(results[s.name]["confirmed_tracks"]
                                                           for s in sites))}
    per_array: dict[str, list[dict[str, np.ndarray]]] = {}
    for s in sites:
        for a in array_ids(s):
            per_array.setdefault(a, []).append(
                load_steps(runs / cell.cell_id / s.name / ARRAYS_DIR / a))
    arrays = {a: all_metrics_of(concat_steps(p)) for a, p in sorted(per_array.items())}
    return entry | {"status": "ok", "metrics": m, "arrays": arrays,
                    "mot": pool_mot([results[s.name]["mot"] for s in sites]),
                    "sessions": {s.name: results[s.name]["metrics"] for s in sites},
                    "sessions_mot": {s.name: results[s.name]["mot"] for s in sites}}


def evaluate_site_benchmark(cfg: EvalConfig, options: FusionOptions = DEFAULT_FUSION,
                            stage1: bool = True) -> dict[str, Any]:
    """Run (or resume) a site benchmark: stage 1, stage 2, metrics.json/csv, manifest.
    stage1=False: fuse what stage 1 has already written (nothing replayed; a cell whose
    arrays are not all done is an error entry)."""
    t0 = time.perf_counter()
    cells = site_cells(cfg)
    if stage1:
        sites = run_array_replays(cfg, cells)
    else:
        sites = materialize_benchmark(cfg.benchmark, cfg.cache_dir, quick=cfg.quick,
                                      progress=False)
    bdir = bench_out(cfg)
    runs = bdir / "runs"
    position = mean_training_position()
    entries: dict[str, Any] = {}
    for c in cells:
        results: dict[str, dict[str, Any]] = {}
        if c.policy == "constant":
            run_constant(c, list(sites), runs, position)
            for s in sites:
                results[s.name] = json.loads((runs / c.cell_id / s.name / "result.json")
                                             .read_text())
        elif (why := missing_reason(c, cfg.localizer_model)) is not None:
            results = {s.name: {"status": "missing", "reason": why} for s in sites}
        else:
            for s in sites:
                try:
                    results[s.name] = fuse_site_cell(c, s, runs, options)
                except (OSError, ValueError, KeyError) as exc:
                    results[s.name] = {"status": "error", "reason": f"{type(exc).__name__}: "
                                       f"{exc}"}
        entries[c.name] = aggregate_site_cell(c, sites, runs, results)
    doc = {"benchmark": cfg.benchmark, "quick": cfg.quick, "site": True,
           "aggregation": "pooled over all scans (fused) / steps (arrays) of all site sessions",
           "metric_keys": list(ALL_METRIC_KEYS) + list(SITE_KEYS),
           "fusion_options": asdict(options), "sessions": [s.name for s in sites],
           "cells": entries, "constant_position_m": [float(v) for v in position]}
    _atomic_json(bdir / "metrics.json", doc)
    write_site_table(bdir / "metrics.csv", entries)
    write_manifest(bdir, cfg, t0, sites, cells, options)
    return doc


MOT_COLUMNS = ("gospa_mean", "loc_m2", "missed_m2", "false_m2", "false_tracks",
               "id_switches", "id_swap_events", "fragmentations")
"""The mot block's scalars in metrics.csv (columns mot_KEY, the fused row only; per-drone
E and detect as mot_E_i / mot_detect_i)."""


def mot_csv_fields(mot: dict[str, Any] | None, n_drones: int) -> list[Any]:
    """The mot_* cells of one metrics.csv row (blank without a block)."""
    if not mot:
        return [""] * (len(MOT_COLUMNS) + 2 * n_drones)
    per = [(mot["E"][i] if i < len(mot["E"]) else None,
            mot["detect"][i] if i < len(mot["detect"]) else None) for i in range(n_drones)]
    return [("" if mot.get(k) is None else mot[k]) for k in MOT_COLUMNS] + [
        "" if v is None else v for pair in per for v in pair]


def write_manifest(bdir: Path, cfg: EvalConfig, t0: float, sessions: Sequence[Path],
                   cells: Sequence[Cell], options: FusionOptions) -> None:
    """OUT/BENCH/manifest.json of a fused eval (site sets and one-array sets of several
    drones): commit, command, wall time since t0 (perf_counter s), sessions, cells, the
    fusion options."""
    _atomic_json(bdir / "manifest.json", {
        "benchmark": cfg.benchmark, "quick": cfg.quick, "commit": git_commit(),
        "command": cfg.command, "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "jobs": cfg.jobs, "wall_s": time.perf_counter() - t0,
        "sessions": [s.name for s in sessions], "session_dirs": [str(s) for s in sessions],
        "cells": [asdict(c) | {"name": c.name, "cell_id": c.cell_id} for c in cells],
        "fusion_options": asdict(options)})


def write_site_table(path: Path, entries: dict[str, Any]) -> None:
    """metrics.csv: one row per (cell, what): what = fused or array ID; the fused row's
    mot_* columns (MOT_COLUMNS, then mot_E_i, mot_detect_i per drone)."""
    cols = list(ALL_METRIC_KEYS) + list(SITE_KEYS)
    n_d = max([len((e.get("mot") or {}).get("E", [])) for e in entries.values()] + [0])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["cell", "what", "status", *cols, *[f"mot_{k}" for k in MOT_COLUMNS],
                    *[f"mot_{k}_{i}" for i in range(n_d) for k in ("E", "detect")]])
        for name, e in entries.items():
            rows = [("fused" if e["policy"] != "constant" else "constant", e.get("metrics"),
                     e.get("mot"))]
            rows += [(f"array {a}", m, None) for a, m in e.get("arrays", {}).items()]
            for what, m, mot in rows:
                w.writerow([name, what, e["status"], *[(m or {}).get(k, "") for k in cols],
                            *mot_csv_fields(mot, n_d)])


def site_summary_table(doc: dict[str, Any]) -> str:
    """Text table of a site metrics.json: per cell the fused row, then each array alone."""
    nan = float("nan")
    lines = [f"{doc['benchmark']}{' (quick)' if doc['quick'] else ''}: {doc['aggregation']}",
             f"{'cell':<28} {'what':<9} {'E':>6} {'P95':>6} {'SR0.5':>6} {'Lt':>6} "
             f"{'E_trk':>6} {'E_cue':>6} {'detect':>6} {'false_s':>7} {'NEES':>6} "
             f"{'conf':>4}"]
    for name, e in doc["cells"].items():
        if e["status"] != "ok":
            lines.append(f"{name:<28} {e['status'].upper()}: {e.get('reason', '')[:80]}")
            continue
        rows = [("fused" if e["policy"] != "constant" else "", e["metrics"])]
        rows += [(f"array {a}", m) for a, m in e.get("arrays", {}).items()]
        for what, m in rows:
            lines.append(f"{name:<28} {what:<9} {m['E']:6.2f} {m['P95']:6.2f} "
                         f"{m['SR05']:6.1f} {m['Lt']:6.3f} {m.get('E_track', nan):6.2f} "
                         f"{m.get('E_cue', nan):6.2f} {m.get('detect', nan):6.3f} "
                         f"{m.get('false_cue_s', nan):7.1f} {m.get('NEES_mean', nan):6.2f} "
                         f"{m.get('confirmed_tracks', '')!s:>4}")
    mot_lines = [mot_summary_line(name, e["mot"]) for name, e in doc["cells"].items()
                 if e["status"] == "ok" and e.get("mot")]
    if mot_lines:
        lines += ["every confirmed fused track vs every drone (GOSPA c = 5 m, p = 2):",
                  f"{'cell':<28} {'GOSPA':>6} {'loc':>6} {'miss':>6} {'false':>6} "
                  f"{'E per drone':>18} {'detect per drone':>18} {'ghost':>5} {'idsw':>4} "
                  f"{'swap':>4} {'frag':>4}", *mot_lines]
    return "\n".join(lines)


def _fmt_list(values: Sequence[float | None], fmt: str) -> str:
    return " ".join("-" if v is None else format(v, fmt) for v in values)


def mot_summary_line(name: str, mot: dict[str, Any]) -> str:
    """One row of the text table of a cell's mot block (GOSPA parts in m^2)."""
    def f(v: float | None) -> str:
        return f"{'-':>6}" if v is None else f"{v:6.2f}"
    return (f"{name:<28} {f(mot['gospa_mean'])} {f(mot['loc_m2'])} {f(mot['missed_m2'])} "
            f"{f(mot['false_m2'])} {_fmt_list(mot['E'], '.2f'):>18} "
            f"{_fmt_list(mot['detect'], '.3f'):>18} {mot['false_tracks']:5d} "
            f"{mot['id_switches']:4d} {mot['id_swap_events']:4d} {mot['fragmentations']:4d}")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`cuas eval`'s arguments (sim_harness.eval.evaluate's; --benchmark takes site sets)."""
    evaluate.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """`cuas eval`: single-array benchmarks through evaluate.run, site benchmarks here
    (the same --out, resumed; --policies default SITE_POLICIES, no causal cells)."""
    site = [b for b in dict.fromkeys(args.benchmark) if b in SITE_BENCHMARKS]
    single = [b for b in dict.fromkeys(args.benchmark) if b not in SITE_BENCHMARKS]
    rc = 0
    if single:
        rc = evaluate.run(argparse.Namespace(**{**vars(args), "benchmark": single}))
    if not site:
        return rc
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    prepare_output_dir(args.out, "eval", args.force, resumable=True, is_own=is_eval_output)
    failed = False
    for b in site:
        cfg = EvalConfig(benchmark=b, out=args.out, cache_dir=args.cache_dir, quick=args.quick,
                         jobs=args.jobs, localizers=tuple(args.localizers),
                         policies=None if args.policies is None else tuple(args.policies),
                         localizer_model=args.localizer_model,
                         command=evaluate._command(args))
        doc = evaluate_site_benchmark(cfg)
        print(site_summary_table(doc))
        print(f"wrote {bench_out(cfg) / 'metrics.json'}, {bench_out(cfg) / 'metrics.csv'}")
        failed |= any(e["status"] == "error" for e in doc["cells"].values())
    return 1 if failed or rc else 0
