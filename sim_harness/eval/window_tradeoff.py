"""The bearing error of each array of a site against the window length W, by flight kind
and by SNR: where a window trade-off (a U shape) exists.

On a fused site the range comes from the geometry and each array contributes a bearing,
so what the window trades there is the bearing error: too little evidence when short,
the source moving across the window when long. For every array session of a site
benchmark (SITE/arrays/<id>/, each in its array's frame) and every `stride`-th 10 Hz
step t_k with the drone present, the localizer runs on the window of every W of
`gcs_plugin.loop.policy.WINDOW_GRID` centred on t_k (alpha 1, the per-window path of
`models.policy_cache.build_flight_cache`) and the step keeps

- the bearing error theta (deg): the angle between the localizer's direction and the
  true direction from the array centre, and theta (rad) x the true range in metres, the
  lateral miss the fusion sees from that array;
- the flight kind from the truth (`flight_kind`): speed and acceleration of the drone at
  t_k by central differences over +-`DIFF_H_S` s;
- the probe cue Q of the W_min window (the label-free SNR cue the policy reads), binned by
  `Q_EDGES`.

`python -m sim_harness.eval.window_tradeoff --benchmark rooftop-val-tri3 --benchmark
rooftop-test-tri3 --localizer classical --stride 5 --stride 20 --out out/window_tradeoff
--figure docs/img/window_site.png` computes (or reloads)
OUT/<benchmark>_<localizer>_s<stride>.npz, prints the tables (mean bearing error in m and
median in deg per W, by kind and by Q bin) and draws the figure; docs/window_site.md holds
what it showed.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from adapters.session import Session, read_session
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from gcs_plugin.acoustic.reflection_ranging import site_from_scene
from gcs_plugin.acoustic.registry import LocalizerSpec, make_localizer
from gcs_plugin.artifacts import LOCALIZER_ONNX
from gcs_plugin.loop.policy import STEP_RATE_HZ, W_MAX, W_MIN, WINDOW_GRID
from sim_harness.world.benchmarks import benchmark_layout, materialize_benchmark

FLIGHT_KINDS: tuple[str, ...] = ("hover", "cruise", "fast pass", "manoeuvre")
"""Flight kinds of a step, in the order `flight_kind` numbers them (0..3)."""
HOVER_MAX_SPEED = 0.3
"""Below this speed (m/s) a step is a hover."""
FAST_MIN_SPEED = 1.2
"""At or above this speed (m/s), without a manoeuvre, a step is a fast pass. The recorded
flights are slow (rooftop-val/test: median 0.4-1.0 m/s, 99th percentile 1.9-3.2 m/s), so
"fast" here is the fastest ~15 % of their steps, not a racing pass."""
MANOEUVRE_MIN_ACCEL = 0.5
"""At or above this acceleration (m/s^2), at or above hover speed, a step is a manoeuvre
(turning, braking or speeding up), whatever its speed (about the top 10 % of the steps)."""
DIFF_H_S = 0.5
"""Half-span of the central differences of the truth for speed and acceleration, s."""
Q_EDGES: tuple[float, ...] = (0.0, 0.14, 0.2, 0.33, 1.0)
"""Bin edges of the probe cue Q (the SNR bins of the figure): about the quartiles of Q on
rooftop-val-tri3's steps (0.14 / 0.20 / 0.33; 97 % of them below 0.5)."""


@dataclass(frozen=True)
class StepErrors:
    """Per-step bearing errors of one or more array sessions (S steps, G_W grid windows).

    Attributes:
        session: (S,) str, SITE:ARRAY of each step's array session.
        t: (S,) step centre times, s.
        kind: (S,) int, index into FLIGHT_KINDS.
        speed: (S,) m/s. accel: (S,) m/s^2 (truth, central differences).
        Q: (S,) probe cue Q of the W_min window.
        range_m: (S,) true range from the array centre, m.
        err_deg: (S, G_W) bearing error per grid window, deg.
        err_m: (S, G_W) bearing error x true range, m.
        grid_W: (G_W,) the windows, s.
    """

    session: np.ndarray
    t: np.ndarray
    kind: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    Q: np.ndarray
    range_m: np.ndarray
    err_deg: np.ndarray
    err_m: np.ndarray
    grid_W: np.ndarray  # noqa: N815 - W is the paper's window symbol

    @property
    def n_steps(self) -> int:
        return int(self.t.shape[0])

    def save(self, path: str | Path) -> Path:
        """Write as one .npz."""
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        np.savez(out, **{f.name: getattr(self, f.name) for f in fields(self)})
        return out

    @classmethod
    def load(cls, path: str | Path) -> StepErrors:
        """Inverse of `save`. Raises FileNotFoundError naming the path."""
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"step errors {p} do not exist")
        with np.load(p, allow_pickle=False) as z:
            return cls(**{f.name: z[f.name] for f in fields(cls)})

    @classmethod
    def concat(cls, parts: Sequence[StepErrors]) -> StepErrors:
        """The steps of all parts, in order (same grid)."""
        if not parts:
            raise ValueError("concat needs at least one StepErrors")
        g = parts[0].grid_W
        if any(not np.array_equal(p.grid_W, g) for p in parts):
            raise ValueError("StepErrors on different window grids")
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                      for f in fields(cls) if f.name != "grid_W"}, grid_W=g)


def flight_kind(speed: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """(S,) kind index (FLIGHT_KINDS) from speed (m/s) and acceleration (m/s^2), (S,) each:
    manoeuvre if accel >= MANOEUVRE_MIN_ACCEL and speed >= HOVER_MAX_SPEED, else hover if
    speed < HOVER_MAX_SPEED, else fast pass if speed >= FAST_MIN_SPEED, else cruise."""
    speed = np.asarray(speed, float)
    accel = np.asarray(accel, float)
    kind = np.where(speed < HOVER_MAX_SPEED, 0, np.where(speed >= FAST_MIN_SPEED, 2, 1))
    return np.where((accel >= MANOEUVRE_MIN_ACCEL) & (speed >= HOVER_MAX_SPEED), 3, kind)


def truth_motion(session: Session, t: np.ndarray, h: float = DIFF_H_S
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(speed (S,) m/s, acceleration magnitude (S,) m/s^2) of the drone at times t (S,) s,
    by central differences of the truth over +-h."""
    if session.truth is None:
        raise ValueError("the session has no truth.csv: flight kinds need ground truth")

    def vel(tt: np.ndarray) -> np.ndarray:
        return (session.truth.position_at(tt + h) - session.truth.position_at(tt - h)) / (2 * h)

    v = vel(t)
    a = (vel(t + h) - vel(t - h)) / (2 * h)
    return np.linalg.norm(v, axis=1), np.linalg.norm(a, axis=1)


def bearing_errors(p_hat: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(error deg, error x true range m) of localizer outputs p_hat (..., 3) against true
    positions truth (..., 3), both in the array's frame (centre at the origin). An output at
    the origin (no direction) counts as 90 deg."""
    p = np.asarray(p_hat, float)
    g = np.asarray(truth, float)
    r = np.linalg.norm(g, axis=-1)
    n = np.linalg.norm(p, axis=-1)
    cos = np.sum(p * g, axis=-1) / np.maximum(n * r, 1e-12)
    theta = np.where(n > 0, np.arccos(np.clip(cos, -1.0, 1.0)), np.pi / 2)
    return np.degrees(theta), theta * r


def _localizer(name: str, session: Session) -> object:
    site = site_from_scene(session.scene) if name == "classical+refl" else None
    spec = LocalizerSpec.parse(name, LOCALIZER_ONNX if name == "onnx" else None,
                               site_reflector=site)
    options = {} if name == "onnx" else {"full_scale_pa": session.full_scale_pa}
    return make_localizer(spec, session.geometry, **options)


def array_step_errors(array_dir: str | Path, localizer: str = "classical", stride: int = 5,
                      grid_W: Sequence[float] = WINDOW_GRID) -> StepErrors:
    """StepErrors of one array session: every stride-th 10 Hz step whose W_max window fits
    and where the drone is present, every window of grid_W at alpha 1.

    Raises:
        ValueError: stride < 1, or the session has no truth.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    d = Path(array_dir)
    s = read_session(d)
    if s.truth is None:
        raise ValueError(f"session {d} has no truth.csv")
    name = f"{d.parent.parent.name}:{d.name}" if d.parent.name == "arrays" else d.name
    fs = s.fs
    audio = np.asarray(s.audio, dtype=np.float32)
    k0 = int(np.ceil((W_MAX / 2 + 2 * DIFF_H_S) * STEP_RATE_HZ))
    k1 = int(np.floor((s.duration_s - W_MAX / 2 - 2 * DIFF_H_S) * STEP_RATE_HZ))
    t = np.arange(k0, k1 + 1, stride, dtype=np.float64) / STEP_RATE_HZ
    t = t[np.asarray(s.truth.present_at(t), bool)]
    loc = _localizer(localizer, s)
    ext = AcousticStateExtractor(s.geometry.mic_positions, fs)
    gw = np.asarray(grid_W, float)
    p = np.zeros((t.size, gw.size, 3))
    Q = np.zeros(t.size)
    for k, tk in enumerate(t):
        c = int(round(tk * fs))
        n0 = int(np.floor(fs * W_MIN + 1e-9))
        Q[k] = ext.probe_cues(audio[:, c - n0 // 2:c - n0 // 2 + n0]).Q
        for i, W in enumerate(gw):
            n = int(np.floor(fs * W + 1e-9))
            win = np.ascontiguousarray(audio[:, c - n // 2:c - n // 2 + n])
            p[k, i] = loc.localize(win, 1.0)  # type: ignore[attr-defined]
    truth = s.truth.position_at(t)
    err_deg, err_m = bearing_errors(p, truth[:, None, :])
    speed, accel = truth_motion(s, t)
    return StepErrors(session=np.full(t.size, name), t=t, kind=flight_kind(speed, accel),
                      speed=speed, accel=accel, Q=Q, range_m=np.linalg.norm(truth, axis=1),
                      err_deg=err_deg, err_m=err_m, grid_W=gw)


def _job(job: tuple[str, str, int]) -> StepErrors:
    return array_step_errors(job[0], job[1], job[2])


def benchmark_array_dirs(benchmark: str, data_dir: str | Path) -> list[Path]:
    """The array sessions (SITE/arrays/<id>/) of a site benchmark, simulated on first use.

    Raises:
        ValueError: benchmark is not a site benchmark.
    """
    if benchmark_layout(benchmark) is None:
        raise ValueError(f"{benchmark!r} is not a site benchmark (SITE_BENCHMARKS)")
    sites = materialize_benchmark(benchmark, Path(data_dir))
    return [a for d in sites for a in sorted(p for p in (d / "arrays").iterdir() if p.is_dir())]


def benchmark_step_errors(benchmark: str, data_dir: str | Path, localizer: str = "classical",
                          stride: int = 5, workers: int = 1) -> StepErrors:
    """StepErrors of every array session of a site benchmark (`array_step_errors`), the
    sessions spread over `workers` processes."""
    jobs = [(str(d), localizer, stride) for d in benchmark_array_dirs(benchmark, data_dir)]
    if workers <= 1:
        return StepErrors.concat([_job(j) for j in jobs])
    with ProcessPoolExecutor(max_workers=workers) as ex:
        return StepErrors.concat(list(ex.map(_job, jobs)))


def group_means(err: StepErrors, groups: np.ndarray, n_groups: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per group g in [0, n_groups): (mean err_m (n_groups, G_W), median err_deg
    (n_groups, G_W), steps (n_groups,)); NaN where a group has no step."""
    gw = err.grid_W.size
    mean_m = np.full((n_groups, gw), np.nan)
    med_deg = np.full((n_groups, gw), np.nan)
    count = np.zeros(n_groups, int)
    for g in range(n_groups):
        m = groups == g
        count[g] = int(m.sum())
        if count[g]:
            mean_m[g] = err.err_m[m].mean(axis=0)
            med_deg[g] = np.median(err.err_deg[m], axis=0)
    return mean_m, med_deg, count


def q_bins(Q: np.ndarray, edges: Sequence[float] = Q_EDGES) -> np.ndarray:
    """(S,) bin index of each Q in the bins of edges (the last bin includes its top edge)."""
    e = np.asarray(edges, float)
    return np.clip(np.searchsorted(e, np.asarray(Q, float), side="right") - 1, 0, e.size - 2)


def q_bin_labels(edges: Sequence[float] = Q_EDGES) -> list[str]:
    """'Q a-b' per bin."""
    return [f"Q {a:g}-{b:g}" for a, b in zip(edges[:-1], edges[1:], strict=True)]


def tradeoff_table(err: StepErrors, title: str) -> str:
    """Markdown table: per flight kind, per Q bin and over all steps, the steps, the mean
    bearing error (m) at each grid window and the E-optimal window."""
    rows: list[tuple[str, np.ndarray, np.ndarray, int]] = []
    for labels, groups in ((list(FLIGHT_KINDS), err.kind), (q_bin_labels(), q_bins(err.Q))):
        mean_m, med_deg, count = group_means(err, groups, len(labels))
        rows += [(lab, mean_m[i], med_deg[i], int(count[i])) for i, lab in enumerate(labels)]
    mall, dall, _ = group_means(err, np.zeros(err.n_steps, int), 1)
    rows.append(("all", mall[0], dall[0], err.n_steps))
    head = "| " + title + " | steps | " + " | ".join(f"{w:g}" for w in err.grid_W) + \
        " | best W (s) |"
    sep = "|" + "---|" * (err.grid_W.size + 3)
    lines = [head, sep]
    for lab, m, dg, n in rows:
        if n == 0:
            lines.append(f"| {lab} | 0 |" + " |" * (err.grid_W.size + 1))
            continue
        cells = " | ".join(f"{v:.2f} ({d:.1f})" for v, d in zip(m, dg, strict=True))
        lines.append(f"| {lab} | {n} | {cells} | {err.grid_W[int(np.argmin(m))]:g} |")
    return "\n".join(lines)


def plot_tradeoff(sets: dict[str, StepErrors], path: str | Path) -> Path:
    """Mean bearing error (m at the true range) against W (log axes): one row per set, by
    flight kind (left) and by Q bin (right), each curve labelled with its steps; PNG."""
    # function-local: matplotlib is an optional heavy dependency (the eval extra)
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415

    fig, axes = plt.subplots(len(sets), 2, figsize=(11, 3.6 * len(sets)), squeeze=False)
    for row, (name, err) in enumerate(sets.items()):
        for col, (labels, groups, what) in enumerate((
                (list(FLIGHT_KINDS), err.kind, "flight kind"),
                (q_bin_labels(), q_bins(err.Q), "probe Q (SNR)"))):
            ax = axes[row, col]
            mean_m, _, count = group_means(err, groups, len(labels))
            for i, lab in enumerate(labels):
                if count[i]:
                    ax.plot(err.grid_W, mean_m[i], marker="o", ms=3, label=f"{lab} ({count[i]})")
            mall, _, _ = group_means(err, np.zeros(err.n_steps, int), 1)
            ax.plot(err.grid_W, mall[0], color="k", lw=2, ls="--", label=f"all ({err.n_steps})")
            ax.set_xscale("log")
            ax.set_yscale("log")  # both ends of the U: metres when short, decimetres at best
            ax.set_xticks(err.grid_W[::2], [f"{w:g}" for w in err.grid_W[::2]])
            ax.set_xlabel("window W (s)")
            ax.set_ylabel("bearing error x true range (m)")
            ax.set_title(f"{name}: by {what}", fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def kinds_of_track(t: np.ndarray, truth: np.ndarray, h: float = DIFF_H_S) -> np.ndarray:
    """(K,) flight kind (FLIGHT_KINDS) of scans at times t (K,) s from their truth (K, 3) m
    (NaN rows allowed), by `flight_kind` on central differences over +-h of the truth
    interpolated in time."""
    ok = np.all(np.isfinite(truth), axis=1)
    if ok.sum() < 2:
        return np.zeros(t.shape[0], int)

    def pos(tt: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(tt, t[ok], truth[ok, i]) for i in range(3)], axis=1)

    def vel(tt: np.ndarray) -> np.ndarray:
        return (pos(tt + h) - pos(tt - h)) / (2 * h)

    v = vel(t)
    a = (vel(t + h) - vel(t - h)) / (2 * h)
    return flight_kind(np.linalg.norm(v, axis=1), np.linalg.norm(a, axis=1))


def fused_by_kind(bench_dir: str | Path) -> str:
    """Markdown table of a site `cuas eval` output (OUT/BENCH): per cell of its metrics.json
    the fused E pooled (metrics.json), L_t, the mean window and the fused E per flight kind
    (`kinds_of_track` on each site session's fused steps: scans with the drone present and a
    fused estimate), with the scans of each kind.

    Raises:
        FileNotFoundError: no metrics.json in bench_dir.
    """
    # function-local: evaluate pulls the replay stack, needed by this table only
    from sim_harness.eval.evaluate import load_steps  # noqa: PLC0415

    b = Path(bench_dir)
    doc_path = b / "metrics.json"
    if not doc_path.is_file():
        raise FileNotFoundError(f"{doc_path} does not exist (run cuas eval on a site set)")
    doc = json.loads(doc_path.read_text())
    head = ("| cell | fused E (m) | L_t (s) | mean W (s) | "
            + " | ".join(f"E {k} (m)" for k in FLIGHT_KINDS) + " |")
    lines = [head, "|" + "---|" * (4 + len(FLIGHT_KINDS))]
    counts: np.ndarray | None = None
    for name, cell in doc["cells"].items():
        if cell.get("status", "ok") != "ok" or cell["policy"] == "constant":
            continue
        m = cell["metrics"]
        errs: list[list[float]] = [[] for _ in FLIGHT_KINDS]
        ws: list[np.ndarray] = []
        for fused in sorted((b / "runs" / cell["cell_id"]).glob("*/fused/steps.npz")):
            z = load_steps(fused.parent)
            ok = z["present"] & np.all(np.isfinite(z["est"]), axis=1)
            kind = kinds_of_track(z["t_k"], np.where(z["present"][:, None], z["truth"], np.nan))
            e = np.linalg.norm(z["est"].astype(float) - z["truth"].astype(float), axis=1)
            for k in range(len(FLIGHT_KINDS)):
                errs[k] += list(e[ok & (kind == k)])
            ws.append(z["W"][np.isfinite(z["W"])])
        n = np.array([len(v) for v in errs])
        counts = n if counts is None else counts
        w = np.concatenate(ws) if ws else np.array([np.nan])
        per_kind = " | ".join(f"{np.mean(v):.3f}" if v else "" for v in errs)
        lines.append(f"| {name} | {m['E']:.3f} | {m['Lt']:.3f} | {np.mean(w):.2f} | "
                     f"{per_kind} |")
    if counts is not None:
        lines.append("| scans (first cell) | | | | "
                     + " | ".join(str(int(c)) for c in counts) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fused", type=Path, default=None,
                    help="instead: the fused E per flight kind of every cell of a site "
                         "`cuas eval` output OUT/BENCH (its metrics.json and fused steps)")
    ap.add_argument("--benchmark", action="append", default=None,
                    help="site benchmark (repeat; e.g. rooftop-val-tri3, rooftop-test-tri3)")
    ap.add_argument("--localizer", default="classical",
                    help="classical, classical+refl or onnx (the shipped localizer.onnx)")
    ap.add_argument("--stride", type=int, action="append", default=None,
                    help="every stride-th 10 Hz step (default 5); once for every benchmark "
                         "or once per --benchmark, in their order")
    ap.add_argument("--workers", type=int, default=1, help="processes (array sessions)")
    ap.add_argument("--data-dir", default="data_cache", help="benchmark sessions")
    ap.add_argument("--out", type=Path, default=Path("out/window_tradeoff"),
                    help="per-step errors OUT/<benchmark>_<localizer>.npz (reused if present)")
    ap.add_argument("--figure", type=Path, default=None, help="draw the figure into this PNG")
    ns = ap.parse_args(argv)
    if ns.fused is not None:
        try:
            print(fused_by_kind(ns.fused))
        except FileNotFoundError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0
    if not ns.benchmark:
        ap.error("--benchmark is required (or --fused)")
    strides = ns.stride or [5]
    if len(strides) == 1:
        strides = strides * len(ns.benchmark)
    if len(strides) != len(ns.benchmark):
        print(f"error: {len(strides)} --stride values for {len(ns.benchmark)} benchmarks "
              f"(give one, or one per --benchmark)", file=sys.stderr)
        return 2
    sets: dict[str, StepErrors] = {}
    for b, stride in zip(ns.benchmark, strides, strict=True):
        path = ns.out / f"{b}_{ns.localizer}_s{stride}.npz"
        if path.is_file():
            err = StepErrors.load(path)
        else:
            try:
                err = benchmark_step_errors(b, ns.data_dir, ns.localizer, stride, ns.workers)
            except ValueError as e:
                print(f"error: {e}", file=sys.stderr)
                return 2
            err.save(path)
        sets[f"{b} ({ns.localizer}, every {stride}th step)"] = err
        print(f"\n{b}, {ns.localizer}, every {stride}th step: mean bearing error x true "
              f"range, m (median deg)\n")
        print(tradeoff_table(err, "W (s)"))
    if ns.figure:
        print(f"\nfigure: {plot_tradeoff(sets, ns.figure)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
