"""`cuas eval` on a single-array benchmark of several drones (rooftop-test-pair, rooftop-val-pair).

Glossary: S sessions, K steps, D drones, R confirmed track rows.

One array hears two drones. Each (cell, session) is scored in two stages, as a site
benchmark is (sim_harness.eval.site_eval), with a site of one array:

1. **Replay.** sim_harness.eval.evaluate's `run_task` on the session (steps.npz,
   result.json, resumable; the single-target metrics against the drone nearest the
   estimate, sim_harness.eval.drone_truth), with the multi-source front-end on
   (evaluate.benchmark_sources: the further bearings stored as evaluate.SOURCE_KEYS).
2. **Tracks.** The steps go through `gcs_plugin.loop.site_fusion.SiteFusion` with one
   placement (the identity: the array frame is the site frame) and the localizer's
   ranges used (FusionOptions.range_used with one array), the multi-target tracker a
   site runs; every confirmed track of every scan is scored against every drone:
   - "mot": sim_harness.eval.mot_eval (GOSPA c = 5 m in 3D, per-drone E and detect,
     false tracks, id switches, swap events, fragmentations). One array's range error is
     often larger than 5 m, so read this beside "direction".
   - "direction": per drone, the confirmed tracks matched to the present drones by
     direction as seen from the array (Hungarian assignment on the angle, cut-off
     DIRECTION_CUTOFF_DEG = 7.5 deg: half of the 15 deg separation the goal is stated
     at, so a track inside it is nearer to one drone than to any other drone 15 deg away);
     `dir_median_deg` the median angle of the matched track, `dir_detect` the fraction of
     the drone's present steps with a match, the same two over the steps where the drone
     is >= SEPARATED_DEG = 15 deg from every other present drone (`..._sep`), and
     `range_median_m` / `range_rel_median` the median |track range - drone range| (m, and
     over the drone's range) of the matched steps. Pooled over every step of every
     session (medians of the pooled steps, not of per-session medians).

Outputs under OUT/BENCH[-quick]:

    runs/CELL_ID/SESSION/{result.json, steps.npz, tracks.csv}   stage 1
    runs/CELL_ID/SESSION/fused/{mot.npz, direction.npz, result.json}   stage 2:
        mot.npz as sim_harness.eval.mot_eval.save_mot; direction.npz: t (K,) s,
        err_deg, range_err_m, range_m (K, D) (NaN where the drone is absent or unmatched),
        present, separated (K, D) bool
    metrics.json, metrics.csv   per cell: "metrics" (single-target, pooled),
                                "mot" and "direction" (pooled), per-session blocks
    manifest.json               commit, command, cells, sessions, wall time

The cells: --policies (default site_eval.SITE_POLICIES) x --localizers; no constant
predictor (it has no tracks to count).
"""

from __future__ import annotations

import argparse
import csv
import os
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from adapters.placement import ArrayPlacement
from adapters.session import Truth, read_session
from gcs_plugin.acoustic.uncertainty import load_uncertainty
from gcs_plugin.loop.site_fusion import DEFAULT_FUSION, FusionOptions
from sim_harness.eval.evaluate import (
    ALL_METRIC_KEYS,
    Cell,
    EvalConfig,
    Task,
    _atomic_json,
    _command,
    _run_tasks,
    all_metrics_of,
    benchmark_sources,
    concat_steps,
    fingerprint,
    load_steps,
    missing_reason,
)
from sim_harness.eval.mot_eval import mot_of_scans, pool_mot, save_mot, scan_times
from sim_harness.eval.mot_metrics import TrackRows
from sim_harness.eval.site_eval import (
    FUSED_DIR,
    bench_out,
    mot_summary_line,
    site_cells,
    steps_from_arrays,
    write_manifest,
)
from sim_harness.eval.site_replay import fuse_arrays
from sim_harness.world.benchmarks import materialize_benchmark

DIRECTION_CUTOFF_DEG = 7.5
SEPARATED_DEG = 15.0
DIRECTION_FILE = "direction.npz"
DIRECTION_KEYS = ("dir_median_deg", "dir_detect", "dir_median_sep_deg", "dir_detect_sep",
                  "sep_steps", "range_median_m", "range_rel_median")
"""Per drone, the keys of a "direction" block (module docstring)."""


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def direction_errors(truth: Truth, step_t: np.ndarray, tracks: TrackRows,
                     origin: np.ndarray | None = None,
                     cutoff_deg: float = DIRECTION_CUTOFF_DEG) -> dict[str, np.ndarray]:
    """Per step and drone, the direction and range error of the track matched to the
    drone by direction from `origin` (module docstring).

    Args:
        truth: one or several drones (the tracks' frame and clock).
        step_t: (K,) step times, s. tracks: confirmed rows, each at one of the step times.
        origin: (3,) the array's position, m (default the frame's origin).

    Returns:
        t (K,); err_deg, range_err_m, range_m (K, D) float64 (NaN where absent or
        unmatched; range_m is the drone's range); present, separated (K, D) bool.
    """
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
    step_t = np.asarray(step_t, dtype=np.float64).reshape(-1)
    drones = truth.drones
    n_d, K = max(drones) + 1, step_t.size
    pos = np.zeros((n_d, K, 3))
    pres = np.zeros((n_d, K), dtype=bool)
    for i in drones:
        one = truth.for_drone(i)
        pos[i] = one.position_at(step_t).reshape(-1, 3)
        pres[i] = np.asarray(one.present_at(step_t), dtype=bool).reshape(-1)
    rel = pos - o
    u = _unit(rel)
    rng = np.linalg.norm(rel, axis=-1)
    err = np.full((K, n_d), np.nan)
    rerr = np.full((K, n_d), np.nan)
    sep = np.zeros((K, n_d), dtype=bool)
    k_of = np.searchsorted(step_t, tracks.t)
    for k in range(K):
        here = np.flatnonzero(pres[:, k])
        for i in here.tolist():
            ang = [np.degrees(np.arccos(np.clip(u[i, k] @ u[j, k], -1, 1)))
                   for j in here.tolist() if j != i]
            sep[k, i] = all(a >= SEPARATED_DEG for a in ang)
        rows = np.flatnonzero((k_of == k) & (np.abs(tracks.t - step_t[min(k, K - 1)]) < 1e-6))
        if not here.size or not rows.size:
            continue
        tu = _unit(tracks.pos[rows] - o)
        a = np.degrees(np.arccos(np.clip(u[here, k] @ tu.T, -1.0, 1.0)))  # (n_here, n_rows)
        r, c = linear_sum_assignment(np.minimum(a, cutoff_deg))
        for ri, ci in zip(r, c, strict=True):
            if a[ri, ci] < cutoff_deg:
                i = here[ri]
                err[k, i] = a[ri, ci]
                rerr[k, i] = abs(float(np.linalg.norm(tracks.pos[rows[ci]] - o)) - rng[i, k])
    return {"t": step_t, "err_deg": err, "range_err_m": rerr,
            "range_m": np.where(pres.T, rng.T, np.nan), "present": pres.T.copy(),
            "separated": sep & pres.T}


def direction_summary(d: dict[str, np.ndarray]) -> dict[str, list[float | int | None]]:
    """The "direction" block of direction_errors' arrays (one session's or several
    concatenated along K): per drone lists of DIRECTION_KEYS."""
    def num(v: float) -> float | None:
        return round(float(v), 4) if np.isfinite(v) else None

    out: dict[str, list[float | int | None]] = {k: [] for k in DIRECTION_KEYS}
    for i in range(d["err_deg"].shape[1]):
        e, pres, sep = d["err_deg"][:, i], d["present"][:, i], d["separated"][:, i]
        hit = np.isfinite(e)
        rel = d["range_err_m"][:, i] / d["range_m"][:, i]
        out["dir_median_deg"].append(num(np.median(e[hit])) if hit.any() else None)
        out["dir_detect"].append(num(hit[pres].mean()) if pres.any() else None)
        out["dir_median_sep_deg"].append(num(np.median(e[hit & sep])) if (hit & sep).any()
                                         else None)
        out["dir_detect_sep"].append(num(hit[sep].mean()) if sep.any() else None)
        out["sep_steps"].append(int(sep.sum()))
        out["range_median_m"].append(num(np.median(d["range_err_m"][:, i][hit])) if hit.any()
                                     else None)
        out["range_rel_median"].append(num(np.median(rel[hit])) if hit.any() else None)
    return out


def concat_directions(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Several sessions' direction arrays along K (drone columns padded: absent)."""
    n_d = max(p["err_deg"].shape[1] for p in parts)

    def pad(a: np.ndarray, fill: Any) -> np.ndarray:
        extra = n_d - a.shape[1]
        return a if not extra else np.concatenate(
            [a, np.full((a.shape[0], extra), fill, dtype=a.dtype)], axis=1)

    out = {"t": np.concatenate([p["t"] for p in parts])}
    for k, fill in (("err_deg", np.nan), ("range_err_m", np.nan), ("range_m", np.nan),
                    ("present", False), ("separated", False)):
        out[k] = np.concatenate([pad(p[k], fill) for p in parts], axis=0)
    return out


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(f"{path.stem}.tmp{os.getpid()}.npz")
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    tmp.replace(path)


def load_directions(out_dir: Path) -> dict[str, np.ndarray]:
    """The arrays of out_dir/direction.npz."""
    with np.load(out_dir / DIRECTION_FILE) as z:
        return {k: z[k] for k in z.files}


def track_session(cell: Cell, session_dir: Path, runs: Path,
                  options: FusionOptions = DEFAULT_FUSION) -> dict[str, Any]:
    """Stage 2 of one (cell, session): its stored steps through a one-array SiteFusion,
    every confirmed track scored; writes runs/CELL/SESSION/fused/; returns the result."""
    session = read_session(session_dir, load_audio=False)
    if session.truth is None:
        raise ValueError(f"session {session_dir} has no truth: cannot evaluate it")
    aid = session.geometry.array_id
    cdir = runs / cell.cell_id / session_dir.name
    steps = steps_from_arrays(load_steps(cdir), session.utc0)
    scans = fuse_arrays({aid: steps}, {aid: ArrayPlacement(aid)},
                        load_uncertainty(cell.localizer), session.utc0, options)
    mot, rows = mot_of_scans(scans, session.truth)
    direc = direction_errors(session.truth, scan_times(scans), rows)
    out = cdir / FUSED_DIR
    out.mkdir(parents=True, exist_ok=True)
    save_mot(out, mot, scan_times(scans), rows, session.truth)
    _save_npz(out / DIRECTION_FILE, direc)
    res = {"status": "ok", "cell": cell.name, "session": session_dir.name,
           "mot": mot.as_dict(), "direction": direction_summary(direc),
           "options": asdict(options)}
    _atomic_json(out / "result.json", res)
    return res


def aggregate_cell(cell: Cell, sessions: Sequence[Path], runs: Path,
                   results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """One cell of metrics.json (module docstring); an error entry if a session failed."""
    entry: dict[str, Any] = {"policy": cell.policy, "localizer": cell.localizer,
                             "label": cell.label or cell.policy, "role": cell.role,
                             "cell_id": cell.cell_id}
    bad = sorted({results.get(s.name, {}).get("reason", "not run") for s in sessions
                  if results.get(s.name, {}).get("status") != "ok"})
    if bad:
        return entry | {"status": "error", "reason": "; ".join(bad), "metrics": None,
                        "mot": None, "direction": None, "sessions": {}}
    single = all_metrics_of(concat_steps([load_steps(runs / cell.cell_id / s.name)
                                          for s in sessions]))
    direc = concat_directions([load_directions(runs / cell.cell_id / s.name / FUSED_DIR)
                               for s in sessions])
    return entry | {"status": "ok", "metrics": single,
                    "mot": pool_mot([results[s.name]["mot"] for s in sessions]),
                    "direction": direction_summary(direc),
                    "sessions": {s.name: {"mot": results[s.name]["mot"],
                                          "direction": results[s.name]["direction"]}
                                 for s in sessions}}


def evaluate_multi_benchmark(cfg: EvalConfig, options: FusionOptions = DEFAULT_FUSION
                             ) -> dict[str, Any]:
    """Run (or resume) a single-array benchmark of several drones; write metrics.json/csv
    and manifest.json under OUT/BENCH[-quick]; return metrics.json's content."""
    t0 = time.perf_counter()
    cells = [c for c in site_cells(cfg) if c.policy != "constant"]
    sessions = materialize_benchmark(cfg.benchmark, cfg.cache_dir, quick=cfg.quick,
                                     progress=cfg.progress)
    bdir = bench_out(cfg)
    runs = bdir / "runs"
    runs.mkdir(parents=True, exist_ok=True)
    runnable = [c for c in cells if missing_reason(c, cfg.localizer_model) is None]
    sources = benchmark_sources(cfg.benchmark)
    tasks = [Task(c, s, runs / c.cell_id / s.name, fingerprint(c, cfg.localizer_model, sources),
                  cfg.localizer_model, sources) for c in runnable for s in sessions]
    _run_tasks(tasks, cfg.jobs, cfg.progress, f"eval {bdir.name}")
    entries: dict[str, Any] = {}
    for c in cells:
        results: dict[str, dict[str, Any]] = {}
        why = missing_reason(c, cfg.localizer_model)
        for s in sessions:
            if why is not None:
                results[s.name] = {"status": "missing", "reason": why}
                continue
            try:
                results[s.name] = track_session(c, s, runs, options)
            except (OSError, ValueError, KeyError) as exc:
                results[s.name] = {"status": "error",
                                   "reason": f"{type(exc).__name__}: {exc}"}
        entries[c.name] = aggregate_cell(c, sessions, runs, results)
    doc = {"benchmark": cfg.benchmark, "quick": cfg.quick, "multi_drone": True,
           "aggregation": "pooled over all steps of all sessions",
           "metric_keys": list(ALL_METRIC_KEYS), "direction_keys": list(DIRECTION_KEYS),
           "direction_cutoff_deg": DIRECTION_CUTOFF_DEG, "separated_deg": SEPARATED_DEG,
           "fusion_options": asdict(options), "sessions": [s.name for s in sessions],
           "cells": entries}
    _atomic_json(bdir / "metrics.json", doc)
    write_multi_table(bdir / "metrics.csv", entries)
    write_manifest(bdir, cfg, t0, sessions, cells, options)
    return doc


def write_multi_table(path: Path, entries: dict[str, Any]) -> None:
    """metrics.csv: one row per (cell, drone): the direction keys and the mot per-drone E
    and detect, then the cell's single-target E and GOSPA."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["cell", "status", "drone", *DIRECTION_KEYS, "mot_E", "mot_detect",
                    "E_single_target", "gospa_mean", "false_tracks", "id_switches"])
        for name, e in entries.items():
            if e["status"] != "ok":
                w.writerow([name, e["status"]])
                continue
            d, mot = e["direction"], e["mot"]
            for i in range(len(d["dir_detect"])):
                w.writerow([name, "ok", i, *[d[k][i] for k in DIRECTION_KEYS],
                            mot["E"][i] if i < len(mot["E"]) else "",
                            mot["detect"][i] if i < len(mot["detect"]) else "",
                            e["metrics"]["E"], mot["gospa_mean"], mot["false_tracks"],
                            mot["id_switches"]])


def multi_summary_table(doc: dict[str, Any]) -> str:
    """Text table of a multi-drone metrics.json: per cell and drone the direction block,
    then the mot rows."""
    def f(v: float | None, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    lines = [f"{doc['benchmark']}{' (quick)' if doc['quick'] else ''}: {doc['aggregation']}; "
             f"direction from the array (match within {doc['direction_cutoff_deg']:g} deg; "
             f"sep = >= {doc['separated_deg']:g} deg from the other drones)",
             f"{'cell':<28} {'drone':>5} {'dir_med':>7} {'detect':>6} {'med_sep':>7} "
             f"{'det_sep':>7} {'range_med':>9} {'range_rel':>9}"]
    for name, e in doc["cells"].items():
        if e["status"] != "ok":
            lines.append(f"{name:<28} {e['status'].upper()}: {e.get('reason', '')[:80]}")
            continue
        d = e["direction"]
        for i in range(len(d["dir_detect"])):
            lines.append(f"{name:<28} {i:>5} {f(d['dir_median_deg'][i], '.2f'):>7} "
                         f"{f(d['dir_detect'][i], '.3f'):>6} "
                         f"{f(d['dir_median_sep_deg'][i], '.2f'):>7} "
                         f"{f(d['dir_detect_sep'][i], '.3f'):>7} "
                         f"{f(d['range_median_m'][i], '.2f'):>9} "
                         f"{f(d['range_rel_median'][i], '.2f'):>9}")
    mot = [mot_summary_line(n, e["mot"]) for n, e in doc["cells"].items()
           if e["status"] == "ok"]
    if mot:
        lines += ["every confirmed track vs every drone (3D, GOSPA c = 5 m, p = 2):",
                  f"{'cell':<28} {'GOSPA':>6} {'loc':>6} {'miss':>6} {'false':>6} "
                  f"{'E per drone':>18} {'detect per drone':>18} {'ghost':>5} {'idsw':>4} "
                  f"{'swap':>4} {'frag':>4}", *mot]
    return "\n".join(lines)


def run_benchmarks(args: argparse.Namespace, benchmarks: Sequence[str]) -> bool:
    """`cuas eval` for these multi-drone single-array benchmarks; True if a cell failed."""
    failed = False
    for b in benchmarks:
        cfg = EvalConfig(benchmark=b, out=args.out, cache_dir=args.cache_dir, quick=args.quick,
                         jobs=args.jobs, localizers=tuple(args.localizers),
                         policies=None if args.policies is None else tuple(args.policies),
                         localizer_model=args.localizer_model,
                         command=_command(args))
        doc = evaluate_multi_benchmark(cfg)
        print(multi_summary_table(doc))
        print(f"wrote {bench_out(cfg) / 'metrics.json'}, {bench_out(cfg) / 'metrics.csv'}")
        failed |= any(e["status"] == "error" for e in doc["cells"].values())
    return failed


__all__ = ["DIRECTION_CUTOFF_DEG", "DIRECTION_KEYS", "SEPARATED_DEG", "aggregate_cell",
           "direction_errors", "direction_summary", "evaluate_multi_benchmark",
           "multi_summary_table", "run_benchmarks", "track_session"]
