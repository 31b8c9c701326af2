"""Where the fused error comes from: geometry, bearing noise, association or timing.

Reads one site cell of a `cuas eval` output (the fused steps.npz and every array's) and
prints, pooled over the benchmark's site sessions:

- the fused estimate's error split by how many measurements updated the track in the scan
  (1, 2, 3+: arrays whose bearing passed the presence gate and the track's gate), and per
  axis (horizontal vs height);
- every array's direction error (deg, its estimate vs the truth in its own frame) by range
  bin and by elevation bin, the fraction of its drone-present steps that localized and that
  passed the trackers' presence gate (Q >= q_min, C_clo >= c_min);
- association: scans with more than one live track, measurements that did not update a
  track (n_meas - n_used);
- timing: E_cue - E_track (what the prediction over t_out - t_k adds), and mean t_out - t_k.

and writes a two-panel PNG: each array's median direction error vs range, and the fused
error's CDF split by the number of measuring arrays.

    .venv/bin/python docs/experiments/fusion_diagnosis.py out/eval_site rooftop-test-tri3 \
        fixed:0.23@classical --png docs/img/fusion_diagnosis_rooftop-test-tri3.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from adapters.site_session import ARRAYS_DIR, read_site_session  # noqa: E402
from gcs_plugin.loop.tracker import Tracker  # noqa: E402
from gcs_plugin.types import AcousticState  # noqa: E402
from sim_harness.eval.evaluate import concat_steps, load_steps  # noqa: E402
from sim_harness.eval.metrics import direction_error_deg  # noqa: E402
from sim_harness.eval.site_eval import FUSED_DIR  # noqa: E402

RANGE_BINS = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, 200.0)
EL_BINS = (-90.0, 10.0, 30.0, 60.0, 90.0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("eval_dir", type=Path)
    ap.add_argument("benchmark")
    ap.add_argument("cell", help="cell name, e.g. fixed:0.23@classical")
    ap.add_argument("--png", type=Path, default=None)
    a = ap.parse_args(argv)
    bdir = a.eval_dir / a.benchmark
    doc = json.loads((bdir / "metrics.json").read_text())
    man = json.loads((bdir / "manifest.json").read_text())
    entry = doc["cells"][a.cell]
    dirs = dict(zip(man["sessions"], man["session_dirs"], strict=True))
    fused_parts, per_array = [], {}
    for sess in doc["sessions"]:
        cdir = bdir / "runs" / entry["cell_id"] / sess
        fused_parts.append(load_steps(cdir / FUSED_DIR))
        site = read_site_session(Path(dirs[sess]), load_audio=False)
        for aid in site.array_ids:
            per_array.setdefault(aid, []).append(load_steps(cdir / ARRAYS_DIR / aid))
    f = concat_steps(fused_parts)
    e = np.linalg.norm(f["est"].astype(float) - f["truth"], axis=1)
    ok = f["present"] & np.isfinite(e)
    print(f"{a.benchmark} {a.cell}: fused E "
          f"{e[ok].mean() if ok.any() else float('nan'):.3f} m over {ok.sum()} scans")
    for lo, hi, lab in ((1, 1, "1 array"), (2, 2, "2 arrays"), (3, 99, "3+ arrays")):
        m = ok & (f["n_used"] >= lo) & (f["n_used"] <= hi)
        if m.any():
            print(f"  {lab:<10} {m.sum():6d} scans ({m.sum() / ok.sum():5.1%}): E "
                  f"{e[m].mean():.3f}, median {np.median(e[m]):.3f}, P95 "
                  f"{np.percentile(e[m], 95):.3f} m")
    d = f["est"].astype(float)[ok] - f["truth"][ok]
    hor = np.linalg.norm(d[:, :2], axis=1).mean() if ok.any() else float("nan")
    if ok.any():
        print(f"  per axis mean |d|: x {np.abs(d[:, 0]).mean():.3f}, y "
              f"{np.abs(d[:, 1]).mean():.3f}, z {np.abs(d[:, 2]).mean():.3f} m; "
              f"horizontal {hor:.3f} m; bias z {d[:, 2].mean():+.3f} m")
    pres = f["present"]
    print(f"  scans with a drone: {pres.sum()}; with no measurement "
          f"{(pres & (f['n_meas'] == 0)).sum()}, with a fused estimate {ok.sum()}")
    multi = (f["n_tracks"] > 1) & pres
    print(f"  association: scans with > 1 live track {multi.sum()} ({multi.mean():.1%}); "
          f"measurements not used {(f['n_meas'] - f['n_used']).sum()} of {f['n_meas'].sum()}")
    et = np.linalg.norm(f["track"].astype(float) - f["truth"], axis=1)
    ec = np.linalg.norm(f["cue"].astype(float) - f["truth_out"], axis=1)
    mc = f["confirmed"] & f["present"] & f["present_out"]
    if mc.any():
        print(f"  timing: E_track {et[mc].mean():.3f}, E_cue {ec[mc].mean():.3f} m; mean "
              f"t_out - t_k {(f['t_out'] - f['t_k'])[mc].mean():.3f} s")
    rng_med: dict[str, list[float]] = {}
    for aid, parts in sorted(per_array.items()):
        s = concat_steps(parts)
        est, tru = s["est"].astype(float), s["truth"].astype(float)
        m = s["present"] & np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(tru), axis=1)
        ang = direction_error_deg(est[m], tru[m])
        r = np.linalg.norm(tru[m], axis=1)
        el = np.degrees(np.arcsin(np.clip(tru[m][:, 2] / r, -1, 1)))
        lc = Tracker()
        Q, C = s["state"][:, 0], s["state"][:, 2]
        passed = np.array([lc.presence(AcousticState(float(q), 0.0, float(c), 0.0))
                           for q, c in zip(Q, C, strict=True)], dtype=bool)
        npres = max(int(s["present"].sum()), 1)
        print(f"  array {aid}: localized {m.sum() / npres:.1%} of drone steps, presence gate "
              f"(Q >= {lc.q_min}, C_clo >= {lc.c_min}) passed on "
              f"{(passed & s['present']).sum() / npres:.1%} (Q median "
              f"{np.median(Q[s['present']]):.2f}); direction error median "
              f"{np.median(ang):.2f}, p90 {np.percentile(ang, 90):.2f} deg")
        meds = []
        for lo, hi in zip(RANGE_BINS[:-1], RANGE_BINS[1:], strict=True):
            b = (r >= lo) & (r < hi)
            meds.append(float(np.median(ang[b])) if b.sum() >= 20 else float("nan"))
            if b.sum() >= 20:
                print(f"      range {lo:4.0f}-{hi:<4.0f} m: {b.sum():6d} steps, median "
                      f"{np.median(ang[b]):6.2f}, p90 {np.percentile(ang[b], 90):6.2f} deg")
        rng_med[aid] = meds
        for lo, hi in zip(EL_BINS[:-1], EL_BINS[1:], strict=True):
            b = (el >= lo) & (el < hi)
            if b.sum() >= 20:
                print(f"      elevation {lo:4.0f}..{hi:<3.0f} deg: {b.sum():6d} steps, median "
                      f"{np.median(ang[b]):6.2f}, p90 {np.percentile(ang[b], 90):6.2f} deg")
    if a.png is not None:
        # function-local: matplotlib is an optional heavy dependency
        import matplotlib  # noqa: PLC0415

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # noqa: PLC0415

        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
        mid = [(lo + hi) / 2 for lo, hi in zip(RANGE_BINS[:-1], RANGE_BINS[1:], strict=True)]
        for aid, meds in rng_med.items():
            ax1.plot(mid, meds, "o-", label=f"array {aid}")
        ax1.set_xscale("log")
        ax1.set_xlabel("range to the drone (m)")
        ax1.set_ylabel("median direction error (deg)")
        ax1.legend(fontsize=8)
        for lo, hi, lab in ((1, 1, "1 array"), (2, 2, "2 arrays"), (3, 99, "3+ arrays")):
            m = ok & (f["n_used"] >= lo) & (f["n_used"] <= hi)
            if m.sum() > 10:
                v = np.sort(e[m])
                ax2.plot(v, np.arange(1, v.size + 1) / v.size, label=f"{lab} ({m.sum()})")
        ax2.set_xscale("log")
        ax2.set_xlabel("fused error (m)")
        ax2.set_ylabel("fraction of scans")
        ax2.axvline(0.5, color="grey", lw=0.5)
        ax2.legend(fontsize=8)
        fig.suptitle(f"{a.benchmark} {a.cell}", fontsize=10)
        fig.tight_layout()
        a.png.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(a.png, dpi=90)
        print(f"wrote {a.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
