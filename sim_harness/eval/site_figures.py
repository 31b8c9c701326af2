"""The fusion figure: the fused track over the truth, with every array's bearings as rays.

`plot_site_fusion(...)` draws, for one (cell, site session) of a site `cuas eval` run and a
time span: the plan view (x east, y north, site frame) with each array's origin, its
bearings (one ray every `ray_every` steps, from the array along its measured direction, as
long as the range to the truth at that step, so a ray that points at the drone ends on it),
the truth and the fused confirmed track; and beside it the height z against time (truth,
fused confirmed track, and each array's own raw estimate in the site frame, whose height
comes from its loudness range).

`plot_mot(...)` draws the multi-target figure of a session of several drones: every drone's
truth and every confirmed track (by id) in plan view, and the GOSPA per step.

Inputs are the files `cuas eval` writes (sim_harness.eval.site_eval): the fused steps.npz
(site frame) and each array's steps.npz (array frame; rotated into the site frame by the
site session's placements).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from adapters.site_session import ARRAYS_DIR, read_site_session
from sim_harness.eval.drone_truth import single_target_truth
from sim_harness.eval.evaluate import load_steps
from sim_harness.eval.mot_eval import load_mot
from sim_harness.eval.site_eval import FUSED_DIR

COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink")


def plot_site_fusion(cell_dir: Path, site_dir: Path, out_png: Path,
                     t_span: tuple[float, float] | None = None, ray_every: int = 10,
                     title: str = "") -> Path:
    """Write the figure (module docstring) for runs/CELL/SITE = cell_dir of site session
    site_dir; t_span: (t0, t1) s on the site clock (default all). Returns out_png."""
    # function-local: matplotlib is an optional heavy dependency (the eval extra)
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    site = read_site_session(site_dir, load_audio=False)
    fused = load_steps(cell_dir / FUSED_DIR)
    t = fused["t_k"]
    t0, t1 = t_span if t_span is not None else (float(t[0]), float(t[-1]))
    sel = (t >= t0) & (t <= t1)
    truth = fused["truth"].astype(np.float64)
    track = np.where(fused["confirmed"][:, None], fused["track"], np.nan).astype(np.float64)
    fig, (ax, az) = plt.subplots(1, 2, figsize=(11, 4.8),
                                 gridspec_kw={"width_ratios": [1.1, 1.4]})
    for i, a in enumerate(site.array_ids):
        pl = site.placement(a)
        col = COLOURS[i % len(COLOURS)]
        st = load_steps(cell_dir / ARRAYS_DIR / a)
        ta = st["t_k"] - site.clock_offset_s(a)  # the array's t_k on the site clock
        est = st["est"].astype(np.float64)
        r = np.linalg.norm(est, axis=1)
        ok = np.isfinite(r) & (r > 0) & (ta >= t0) & (ta <= t1)
        idx = np.flatnonzero(ok)[::max(1, ray_every)]
        o = pl.origin
        # several drones: the ray ends at the range of the drone nearest the estimate
        truth_a = (single_target_truth(site.truth, ta[idx], pl.to_site(est[idx]))[0]
                   if site.truth else None)
        for n, k in enumerate(idx):
            u = pl.dir_to_site(est[k] / r[k])
            L = float(np.linalg.norm(truth_a[n] - o)) if truth_a is not None else r[k]
            ax.plot([o[0], o[0] + L * u[0]], [o[1], o[1] + L * u[1]], color=col, lw=0.5,
                    alpha=0.35)
        ax.plot(o[0], o[1], "^", color=col, ms=10, mec="k", label=f"array {a}")
        p_site = pl.to_site(est[ok])
        az.plot(ta[ok], p_site[:, 2], ".", color=col, ms=2, alpha=0.5,
                label=f"array {a} alone")
    ax.plot(truth[sel, 0], truth[sel, 1], "k-", lw=1.5, label="truth")
    ax.plot(track[sel, 0], track[sel, 1], "r-", lw=1.2, label="fused (confirmed)")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7, loc="best")
    ax.set_title("plan view, bearings as rays", fontsize=9)
    az.plot(t[sel], truth[sel, 2], "k-", lw=1.5, label="truth")
    az.plot(t[sel], track[sel, 2], "r-", lw=1.2, label="fused (confirmed)")
    az.set_xlim(t0, t1)
    az.set_xlabel("t (s, site clock)")
    az.set_ylabel("z up (m)")
    az.legend(fontsize=7, loc="best", ncol=2)
    az.set_title("height", fontsize=9)
    return _save(fig, out_png, title)


def plot_mot(fused_dir: Path, out_png: Path, title: str = "",
             t_span: tuple[float, float] | None = None,
             arrays: dict[str, tuple[float, float]] | None = None) -> Path:
    """The multi-target figure of one (cell, session) from its fused/mot.npz
    (sim_harness.eval.mot_eval.save_mot): the plan view (x east, y north) of every drone's
    truth (black, one line style each), every confirmed track (one colour per track id,
    labelled with it) and the arrays (id -> (east, north) m; default one at the origin),
    and the per-step GOSPA against time. Returns out_png."""
    # function-local: matplotlib is an optional heavy dependency (the eval extra)
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    z = load_mot(fused_dir)
    t = z["t"]
    t0, t1 = t_span if t_span is not None else (float(t[0]), float(t[-1])) if t.size else (0, 0)
    fig, (ax, ag) = plt.subplots(1, 2, figsize=(11, 4.8),
                                 gridspec_kw={"width_ratios": [1.1, 1.4]})
    styles = ("-", "--", ":", "-.")
    tt = z["truth_t"]
    for i in np.unique(z["truth_drone"]):
        sel = (z["truth_drone"] == i) & z["truth_present"].astype(bool) & (tt >= t0) & (tt <= t1)
        p = z["truth_pos"][sel]
        ax.plot(p[:, 0], p[:, 1], "k", ls=styles[int(i) % len(styles)], lw=1.6,
                label=f"drone {int(i)} truth")
    rt = z["track_t"]
    for n, tid in enumerate(np.unique(z["track_id"])):
        sel = (z["track_id"] == tid) & (rt >= t0) & (rt <= t1)
        if not sel.any():
            continue
        p = z["track_pos"][sel]
        col = COLOURS[n % len(COLOURS)]
        ax.plot(p[:, 0], p[:, 1], ".", color=col, ms=2.5, label=f"track {int(tid)}")
        ax.annotate(str(int(tid)), p[0, :2], color=col, fontsize=8)
    for aid, (east, north) in (arrays or {"array": (0.0, 0.0)}).items():
        ax.plot(east, north, "^", color="grey", ms=9, mec="k")
        ax.annotate(aid, (east, north), textcoords="offset points", xytext=(6, -10),
                    fontsize=8)
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7, loc="best", ncol=2)
    ax.set_title("plan view: drones and confirmed tracks", fontsize=9)
    sel = (t >= t0) & (t <= t1)
    ag.plot(t[sel], z["gospa"][sel], "k-", lw=1.0)
    ag.set_xlim(t0, t1)
    ag.set_xlabel("t (s)")
    ag.set_ylabel("GOSPA (m; c = 5, p = 2)")
    ag.set_title("GOSPA per step", fontsize=9)
    return _save(fig, out_png, title)


def _save(fig: Any, out_png: Path | str, title: str) -> Path:
    """Title, lay out, write (parents made) and close a figure; returns the PNG path."""
    # function-local: matplotlib is an optional heavy dependency (the eval extra)
    import matplotlib.pyplot as plt  # noqa: PLC0415
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    return out_png
