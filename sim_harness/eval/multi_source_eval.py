"""Scores the multi-source direction front-end against truth, on sessions with truth.

    python -m sim_harness.eval.multi_source_eval [--threshold X] [--window 0.5]
        [--step 0.5] SESSION_DIR...

Every `--step` seconds a `--window`-second window of the session's audio goes to
`gcs_plugin.acoustic.multi_source.MultiSourceFrontEnd.detect`; each present drone's
truth direction (array frame, from the array's mic centroid) is compared with the
detections. Printed per session and pooled:

- per drone: the median and P90 of the angle from the drone to the detection assigned
  to it (detections and drones matched by least total angle, a match farther than
  `--gate` deg counts as a miss), its detect rate, and the same median over the steps where
  the drones are at least 15 deg apart;
- detections matched to no drone ("false sources"), per step, and the rate of steps of a
  one-drone session with more than one detection (the extra-source false-alarm rate);
- the calibration of sigma_u: the RMS of angle / (sqrt(2) sigma_u) over matched detections
  (1 when sigma_u is right: sigma_u is per tangent-plane axis);
- the mean time per detect call.

Truth is evaluation only: the runtime never reads it.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from adapters.session import read_session
from gcs_plugin.acoustic.multi_source import (
    DEFAULT_RELATIVE_THRESHOLD,
    DEFAULT_THRESHOLD,
    MultiSourceFrontEnd,
)

SEPARATED_DEG = 15.0


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(A, 3), (B, 3) -> (A, B) angles, deg."""
    an = a / np.linalg.norm(a, axis=1, keepdims=True)
    bn = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.degrees(np.arccos(np.clip(an @ bn.T, -1.0, 1.0)))


def evaluate_session(session_dir: Path, front: MultiSourceFrontEnd, window_s: float,
                     step_s: float, gate_deg: float) -> dict:
    """Per-step rows of one session: errors per drone, false sources, timing."""
    s = read_session(session_dir)
    if s.truth is None:
        raise ValueError(f"{session_dir}: no truth.csv to score against")
    fs = s.fs
    n = int(window_s * fs)
    centre = s.geometry.mic_positions.mean(axis=0)
    drones = s.truth.drones
    truths = [s.truth.for_drone(d) for d in drones]
    err: dict[int, list[float]] = {d: [] for d in drones}
    err_sep: dict[int, list[float]] = {d: [] for d in drones}
    missed = {d: 0 for d in drones}
    present_n = {d: 0 for d in drones}
    n_false, n_steps, n_multi, z2, times = 0, 0, 0, [], []
    scores_true, scores_false = [], []
    t = window_s / 2
    while t + window_s / 2 <= s.duration_s:
        a = int(round(t * fs)) - n // 2
        x = s.audio[:, a:a + n]
        t0 = time.perf_counter()
        det = front.detect(x)
        times.append(time.perf_counter() - t0)
        n_steps += 1
        pres = [d for d, tr in zip(drones, truths, strict=True) if bool(tr.present_at(t))]
        if len(det) > 1:
            n_multi += 1
        if not pres:
            n_false += len(det)
            scores_false += [d.score for d in det]
            t += step_s
            continue
        tu = np.stack([truths[drones.index(d)].position_at(t) - centre for d in pres])
        sep = (float(_angles(tu[:1], tu[1:]).min()) if len(pres) > 1 else math.inf)
        if not det:
            for d in pres:
                missed[d] += 1
                present_n[d] += 1
            t += step_s
            continue
        du = np.stack([d.u for d in det])
        A = _angles(tu, du)
        rows, cols = linear_sum_assignment(A)
        matched_det = set()
        for r, c in zip(rows, cols, strict=True):
            d = pres[r]
            present_n[d] += 1
            if A[r, c] > gate_deg:
                missed[d] += 1
                continue
            matched_det.add(c)
            err[d].append(float(A[r, c]))
            if sep >= SEPARATED_DEG:
                err_sep[d].append(float(A[r, c]))
            z2.append((math.radians(A[r, c]) / (math.sqrt(2) * det[c].sigma_u_rad)) ** 2)
            scores_true.append(det[c].score)
        for r in range(len(pres)):
            if r not in rows:
                present_n[pres[r]] += 1
                missed[pres[r]] += 1
        for c in range(len(det)):
            if c not in matched_det:
                n_false += 1
                scores_false.append(det[c].score)
        t += step_s
    return {"name": session_dir.name, "drones": drones, "err": err, "err_sep": err_sep,
            "missed": missed, "present": present_n, "n_false": n_false, "n_steps": n_steps,
            "n_multi": n_multi, "z2": z2, "times": times, "scores_true": scores_true,
            "scores_false": scores_false}


def _fmt(v: list[float]) -> str:
    if not v:
        return "-"
    return f"median {np.median(v):.2f} P90 {np.percentile(v, 90):.2f} deg (n={len(v)})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_harness.eval.multi_source_eval",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("sessions", nargs="+", type=Path)
    ap.add_argument("--threshold", type=float, default=DEFAULT_THRESHOLD)
    ap.add_argument("--relative-threshold", type=float, default=DEFAULT_RELATIVE_THRESHOLD)
    ap.add_argument("--max-sources", type=int, default=3)
    ap.add_argument("--window", type=float, default=0.5, help="window, s")
    ap.add_argument("--step", type=float, default=0.5, help="step, s")
    ap.add_argument("--gate", type=float, default=10.0, help="match gate, deg")
    args = ap.parse_args(argv)
    rows = []
    for d in args.sessions:
        s = read_session(d, load_audio=False)
        front = MultiSourceFrontEnd(s.geometry, max_sources=args.max_sources,
                                    threshold=args.threshold,
                                    relative_threshold=args.relative_threshold,
                                    full_scale_pa=s.full_scale_pa)
        r = evaluate_session(d, front, args.window, args.step, args.gate)
        rows.append(r)
        print(f"{r['name']}: {r['n_steps']} steps, {r['n_multi']} with > 1 detection, "
              f"{r['n_false']} false sources, {1e3 * np.mean(r['times']):.1f} ms per call")
        for k in r["drones"]:
            print(f"  drone {k}: detect {1 - r['missed'][k] / max(r['present'][k], 1):.1%}, "
                  f"{_fmt(r['err'][k])}; >= {SEPARATED_DEG:g} deg apart: "
                  f"{_fmt(r['err_sep'][k])}")
    allerr = [e for r in rows for k in r["drones"] for e in r["err"][k]]
    allsep = [e for r in rows for k in r["drones"] for e in r["err_sep"][k]]
    z2 = [z for r in rows for z in r["z2"]]
    steps = sum(r["n_steps"] for r in rows)
    print(f"pooled: {_fmt(allerr)}; >= {SEPARATED_DEG:g} deg apart {_fmt(allsep)}")
    print(f"pooled: false sources per step {sum(r['n_false'] for r in rows) / steps:.3f}, "
          f"steps with > 1 detection {sum(r['n_multi'] for r in rows) / steps:.1%}, "
          f"sigma_u calibration RMS z {math.sqrt(np.mean(z2)) if z2 else math.nan:.2f}, "
          f"{1e3 * np.mean([t for r in rows for t in r['times']]):.1f} ms per call")
    st = np.array([x for r in rows for x in r["scores_true"]])
    sf = np.array([x for r in rows for x in r["scores_false"]])
    for q in (5, 10, 20, 40, 80):
        print(f"  score >= {q}: {np.mean(st >= q) if st.size else math.nan:.1%} of matched, "
              f"{int(np.sum(sf >= q))} of {sf.size} unmatched")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
