"""The figures of `cuas report` (PNG, deterministic: Agg backend, no timestamps).

Glossary: K steps of one session, S series, R rollouts of a learning curve.

Every figure is drawn from what `cuas eval` wrote; a series whose cell is
missing is left out and named in a note on the figure, never replaced by
something else under its name. A figure with nothing to draw still comes out,
saying what is missing and why.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

PNG_META = {"Software": None}
DPI = 120


@dataclass(frozen=True)
class Series:
    """One estimate series of a session.

    Attributes:
        label: legend text. t: (K,) step times, s. p: (K, 3) estimates, m (NaN = none).
    """

    label: str
    t: np.ndarray
    p: np.ndarray


@dataclass(frozen=True)
class Curve:
    """A PPO learning curve: timesteps (R,) and mean reward per step (R,) of one seed."""

    label: str
    timesteps: np.ndarray
    reward: np.ndarray


@dataclass(frozen=True)
class Point:
    """One policy in the accuracy-latency plane: L_t s, E m; `paper` marks the paper's."""

    label: str
    Lt: float
    E: float
    paper: bool = False


def _save(fig: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, metadata=PNG_META)
    plt.close(fig)
    return path


def _note(fig: Figure, lines: Sequence[str]) -> float:
    """Write note lines under the axes; returns the figure fraction they take (for layout)."""
    if not lines:
        return 0.0
    fig.text(0.01, 0.01, "\n".join(lines), fontsize=7.5, va="bottom", ha="left", color="0.25")
    return min(0.4, (0.15 * len(lines) + 0.1) / fig.get_figheight())


def turn_time(t: np.ndarray, pos: np.ndarray, half_s: float = 1.5,
              min_speed: float = 1.5) -> float:
    """Time (s) of the sharpest horizontal turn of a truth track t (K,), pos (K, 3):
    the largest angle between the mean horizontal velocity of the half_s before and after a
    step, among steps where both exceed min_speed (m/s); the middle step if none does."""
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.1
    h = max(1, int(round(half_s / dt)))
    n_rows = t.size
    if n_rows < 2 * h + 3:
        return float(t[n_rows // 2])
    xy = pos[:, :2]
    before = (xy[h:n_rows - h] - xy[:n_rows - 2 * h]) / (h * dt)
    after = (xy[2 * h:] - xy[h:n_rows - h]) / (h * dt)
    nb, na = np.linalg.norm(before, axis=1), np.linalg.norm(after, axis=1)
    ok = (nb > min_speed) & (na > min_speed)
    if not ok.any():
        return float(t[n_rows // 2])
    cosang = np.sum(before * after, axis=1) / np.maximum(nb * na, 1e-12)
    ang = np.where(ok, np.arccos(np.clip(cosang, -1.0, 1.0)), -1.0)
    return float(t[h + int(np.argmax(ang))])


def trajectory_figure(path: Path, truth_t: np.ndarray, truth_p: np.ndarray,
                      series: Sequence[Series], title: str, notes: Sequence[str] = (),
                      zoom_half_s: float = 3.0, span_half_s: float = 30.0) -> Path:
    """Top view (x-y, m) of a flight with estimate series, and a zoom on its sharpest turn.

    Args:
        truth_t: (K,) s. truth_p: (K, 3) m. series: estimate series (same session).
        notes: text lines drawn on the figure (e.g. which series are missing).
        zoom_half_s: the zoom shows truth within +- this of the turn, s.
        span_half_s: the left panel shows +- this of the turn, s.
    """
    fig, (ax, az) = plt.subplots(1, 2, figsize=(12, 5.6), width_ratios=[1.25, 1])
    colors = ["C1", "C2", "C3", "C4", "C5"]
    tt = turn_time(truth_t, truth_p)
    span = np.abs(truth_t - tt) <= span_half_s
    ax.plot(truth_p[span, 0], truth_p[span, 1], color="k", lw=1.6, label="truth", zorder=3)
    for s, c in zip(series, colors, strict=False):
        m = np.abs(s.t - tt) <= span_half_s
        ax.plot(s.p[m, 0], s.p[m, 1], ".", color=c, ms=3, alpha=0.6, label=s.label)
    sel = np.abs(truth_t - tt) <= zoom_half_s
    zx, zy = truth_p[sel, 0], truth_p[sel, 1]
    pad = max(1.0, 0.25 * max(np.ptp(zx), np.ptp(zy)))
    box = (zx.min() - pad, zx.max() + pad, zy.min() - pad, zy.max() + pad)
    ax.add_patch(plt.Rectangle((box[0], box[2]), box[1] - box[0], box[3] - box[2], fill=False,
                               ec="0.4", ls="--", lw=1, zorder=4))
    ax.set_xlabel("x (east), m")
    ax.set_ylabel("y (north), m")
    t_lo, t_hi = max(tt - span_half_s, float(truth_t[0])), min(tt + span_half_s,
                                                                float(truth_t[-1]))
    ax.set_title(f"{title}\nT = {t_lo:.0f} to {t_hi:.0f} s", fontsize=10)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8, markerscale=4)
    az.plot(zx, zy, color="k", lw=1.6, label="truth")
    k_turn = int(np.argmin(np.abs(truth_t - tt)))
    az.plot(truth_p[k_turn, 0], truth_p[k_turn, 1], "o", color="k", ms=7, mfc="white",
            label=f"truth at T = {tt:.1f} s")
    for s, c in zip(series, colors, strict=False):
        m = np.abs(s.t - tt) <= zoom_half_s
        az.plot(s.p[m, 0], s.p[m, 1], ".-", color=c, ms=4, lw=0.6, alpha=0.8, label=s.label)
        if s.t.size:
            j = int(np.argmin(np.abs(s.t - tt)))
            if np.all(np.isfinite(s.p[j, :2])):
                az.plot(s.p[j, 0], s.p[j, 1], "o", color=c, ms=7)
    az.set_xlim(box[0], box[1])
    az.set_ylim(box[2], box[3])
    az.set_xlabel("x (east), m")
    az.set_ylabel("y (north), m")
    az.set_title(f"zoom: sharpest turn, T = {tt - zoom_half_s:.1f} to {tt + zoom_half_s:.1f} s"
                 " (circles: step at T)", fontsize=10)
    az.grid(alpha=0.3)
    az.legend(loc="best", fontsize=8)
    bottom = _note(fig, notes)
    fig.tight_layout(rect=(0, bottom, 1, 1))
    return _save(fig, path)


def window_figure(path: Path, selected: dict[str, np.ndarray], fixed: dict[str, float],
                  title: str, notes: Sequence[str] = (), w_min: float = 0.1,
                  w_max: float = 2.0) -> Path:
    """Distribution of the windows chosen per step by adaptive policies, against fixed windows.

    Args:
        selected: policy label -> (K,) windows it chose, s (histogram each).
        fixed: method label -> its fixed window, s (vertical lines).
    """
    fig, ax = plt.subplots(figsize=(9, 4.8))
    bins = [float(b) for b in np.linspace(w_min, w_max, 39)]
    for (label, w), c in zip(selected.items(), ["C0", "C1", "C2", "C3", "C4"], strict=False):
        w = np.asarray(w, dtype=np.float64)
        w = w[np.isfinite(w)]
        if w.size:
            ax.hist(w, bins=bins, weights=np.full(w.size, 100.0 / w.size), alpha=0.5, color=c,
                    label=f"{label} (mean {w.mean():.2f} s)")
    by_w: dict[float, list[str]] = {}
    for label, W in fixed.items():
        by_w.setdefault(round(float(W), 3), []).append(label)
    styles = ["--", ":", "-.", (0, (5, 1)), (0, (1, 1))]
    for i, (W, labels) in enumerate(sorted(by_w.items())):
        ax.axvline(W, color="0.25", ls=styles[i % len(styles)], lw=1.2,
                   label=f"fixed {W:g} s: " + ", ".join(labels))
    if not selected:
        ax.text(0.5, 0.55, "no adaptive policy evaluated", ha="center", va="center",
                transform=ax.transAxes, fontsize=12, color="0.3")
    ax.set_xlim(0, w_max + 0.1)
    ax.set_xlabel("window length W, s")
    ax.set_ylabel("steps, %")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7.5, ncol=1)
    bottom = _note(fig, notes)
    fig.tight_layout(rect=(0, bottom, 1, 1))
    return _save(fig, path)


def learning_figure(path: Path, curves: Sequence[Curve], title: str,
                    notes: Sequence[str] = ()) -> Path:
    """PPO learning curves: mean reward per step vs environment steps, mean +- 3 std over seeds."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    if curves:
        n = min(len(c.timesteps) for c in curves)
        x = np.asarray(curves[0].timesteps[:n], dtype=np.float64)
        ys = np.array([np.asarray(c.reward[:n], dtype=np.float64) for c in curves])
        for c in curves:
            ax.plot(x, c.reward[:n], lw=0.6, alpha=0.5, label=c.label)
        m = ys.mean(axis=0)
        ax.plot(x, m, color="k", lw=1.8, label=f"mean of {len(curves)} seed(s)")
        if len(curves) > 1:
            s = ys.std(axis=0)
            ax.fill_between(x, m - 3 * s, m + 3 * s, color="0.5", alpha=0.25, label="mean +- 3 std")
        ax.legend(loc="lower right", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no learning curve available", ha="center", va="center",
                transform=ax.transAxes, fontsize=12, color="0.3")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean reward per step (raw)")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    bottom = _note(fig, notes)
    fig.tight_layout(rect=(0, bottom, 1, 1))
    return _save(fig, path)


def tradeoff_figure(path: Path, points: Sequence[Point], title: str,
                    notes: Sequence[str] = ()) -> Path:
    """Error E (m) against temporal correspondence latency L_t (s) of every policy.

    Ours are filled markers, the paper's (MMAUD-V1) hollow; labels are in the legend
    (one marker shape and colour per entry), so no text overlaps the points.
    """
    fig, ax = plt.subplots(figsize=(11, 6))
    markers = ["o", "s", "^", "D", "v", "P", "X", "<", ">", "h", "*", "p"]
    ours = [p for p in points if not p.paper]
    theirs = [p for p in points if p.paper]
    for i, p in enumerate(ours):
        ax.plot(p.Lt, p.E, markers[i % len(markers)], color=f"C{i % 10}", ms=8, label=p.label)
    for i, p in enumerate(theirs):
        ax.plot(p.Lt, p.E, markers[i % len(markers)], color=f"C{i % 10}", ms=8, mfc="none",
                mew=1.4, label=f"paper: {p.label}")
    if not points:
        ax.text(0.5, 0.5, "no policy evaluated", ha="center", va="center",
                transform=ax.transAxes, fontsize=12, color="0.3")
    es = [p.E for p in points if np.isfinite(p.E) and p.E > 0]
    if es and max(es) / min(es) > 20:
        ax.set_yscale("log")
    ax.set_xlabel("temporal correspondence latency L_t = W/2 + L_i (causal: L_i), s")
    ax.set_ylabel("mean 3D error E, m" + (" (log scale)" if ax.get_yscale() == "log" else ""))
    ax.set_title(textwrap.fill(title, 70), fontsize=10)
    ax.grid(alpha=0.3, which="both")
    legend = ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), fontsize=7.5,
                       ncol=4, frameon=False)
    bottom = _note(fig, notes)
    fig.tight_layout(rect=(0, bottom, 1, 1))
    # the legend sits under the axes; the saved area grows to hold it
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, metadata=PNG_META, bbox_inches="tight",
                bbox_extra_artists=[legend])
    plt.close(fig)
    return path
