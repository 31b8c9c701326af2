"""Single-array E, bearing error and sigma coverage of localizers on one benchmark.

`python -m models.eval_generalization --benchmark B --model A.onnx [--model B.onnx ...]`
scores, on the windows of `models.eval_localizer.eval_windows` (W s centred on every
`stride`-th truth row with the drone present), each ONNX artifact (through
`OnnxLocalizer`, alpha fixed), the classical localizer as shipped (its calibration
`models/artifacts/classical.json`) and, where every session records a reflecting plane,
classical+refl (range from the ground reflection). Per method and W:

- E: mean 3D error, m; bearing: median and mean angle between the estimate's and the
  truth's direction from the array centroid, deg;
- for an artifact with sigma outputs: the coverage of its own sigmas, the fraction of
  windows within 1 and 2 sigma by the conventions of `gcs_plugin.acoustic.uncertainty`
  (direction: 2-dof chi-square of theta / sigma_u; range: |ln(r_hat / r_true)| / sigma).

Writes the JSON (`--out`) and prints a markdown table. Used for docs/generalization.md;
it chooses nothing (selection is on validation only, docs/experiments/selection_rules.md).

Glossary: K windows, M microphones.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from adapters.session import read_session
from gcs_plugin.acoustic.localizer import ClassicalLocalizer
from gcs_plugin.acoustic.onnx_localizer import OnnxLocalizer
from gcs_plugin.acoustic.reflection_ranging import site_from_scene
from gcs_plugin.acoustic.uncertainty import direction_coverage, range_coverage
from models.eval_localizer import eval_windows
from models.export_range import _shipped_calibration
from sim_harness.world.benchmarks import materialize_benchmark


def angle_deg(p: np.ndarray, truth: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """(K,) angle between p - centre and truth - centre, deg (p, truth (K, 3) m)."""
    a = p - centre
    b = truth - centre
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1)))


def score(p: np.ndarray, truth: np.ndarray, centre: np.ndarray,
          sigma: np.ndarray | None = None) -> dict[str, float]:
    """E, bearing figures and (with sigma (K, 2)) the coverage of one method at one W."""
    th = angle_deg(p, truth, centre)
    out = {"E_m": float(np.linalg.norm(p - truth, axis=1).mean()),
           "bearing_median_deg": float(np.median(th)), "bearing_mean_deg": float(th.mean()),
           "n": int(len(p))}
    if sigma is not None:
        r_hat = np.linalg.norm(p - centre, axis=1)
        r_true = np.linalg.norm(truth - centre, axis=1)
        d1, d2 = direction_coverage(np.radians(th), sigma[:, 0])
        r1, r2 = range_coverage(np.log(r_hat / r_true), sigma[:, 1])
        out |= {"cov_dir_1sigma": d1, "cov_dir_2sigma": d2, "cov_logr_1sigma": r1,
                "cov_logr_2sigma": r2, "sigma_u_median_deg": float(np.degrees(
                    np.median(sigma[:, 0]))),
                "sigma_log_range_median": float(np.median(sigma[:, 1]))}
    return out


def fit_sigma_scale(theta_rad: np.ndarray, log_ratio: np.ndarray, sigma: np.ndarray
                    ) -> tuple[float, float]:
    """Scales (k_u, k_r) of the sigmas, each the k on a log grid (0.03-30, 601 points) that
    minimises the larger miss of its coverage, max(|c1 - 0.6827|, |c2 - 0.9545|), with c1,
    c2 the fractions within 1 and 2 sigma (`gcs_plugin.acoustic.uncertainty` conventions):
    one scale cannot fix both for heavy-tailed errors, so it balances them."""
    grid = np.exp(np.linspace(np.log(0.03), np.log(30.0), 601))

    def best(cov: Any) -> float:
        miss = [max(abs(c1 - 0.6827), abs(c2 - 0.9545)) for c1, c2 in (cov(k) for k in grid)]
        return float(grid[int(np.argmin(miss))])

    k_u = best(lambda k: direction_coverage(theta_rad, k * sigma[:, 0]))
    k_r = best(lambda k: range_coverage(log_ratio, k * sigma[:, 1]))
    return k_u, k_r


def evaluate(benchmark: str, models: list[Path], windows: tuple[float, ...], alpha: float,
             stride: int, cache_dir: Path, quick: bool = False,
             classical: bool = True) -> dict[str, Any]:
    """The figures of every method (module docstring) as a JSON-ready dict; `classical`
    False scores the artifacts only."""
    dirs = [Path(p) for p in materialize_benchmark(benchmark, cache_dir, quick=quick)]
    cal = _shipped_calibration()
    reflect = classical and all(
        site_from_scene(read_session(d, load_audio=False).scene) is not None for d in dirs)
    names = [f"onnx {m.name}" for m in models] + (["classical"] if classical else []) + (
        ["classical+refl"] if reflect else [])
    P: dict[str, dict[float, list[np.ndarray]]] = {n: {w: [] for w in windows} for n in names}
    S: dict[str, dict[float, list[tuple[float, float]]]] = {n: {w: [] for w in windows}
                                                            for n in names}
    T: dict[float, list[np.ndarray]] = {w: [] for w in windows}
    centre = np.zeros(3)
    for d in dirs:
        s = read_session(d)
        centre = np.asarray(s.geometry.mic_positions).mean(axis=0)
        onnx = [OnnxLocalizer(m, s.geometry) for m in models]
        locs = {"classical": ClassicalLocalizer(s.geometry, calibration=cal,
                                                full_scale_pa=s.full_scale_pa)
                } if classical else {}
        if reflect:
            locs["classical+refl"] = ClassicalLocalizer(
                s.geometry, calibration=cal, full_scale_pa=s.full_scale_pa,
                reflector=site_from_scene(s.scene))
        for W, win, g in eval_windows(s, windows, stride):
            T[W].append(g)
            for m, o in zip(models, onnx, strict=True):
                p, sig = o.localize_with_sigma(win, alpha)
                P[f"onnx {m.name}"][W].append(p)
                if sig is not None:
                    S[f"onnx {m.name}"][W].append(sig)
            for n, loc in locs.items():
                P[n][W].append(loc.localize(win, 1.0))
    resid: dict[str, dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for n in names:
        for W in windows:
            if S[n][W]:
                p, t = np.asarray(P[n][W]), np.asarray(T[W])
                th = np.radians(angle_deg(p, t, centre))
                e = np.log(np.linalg.norm(p - centre, axis=1) / np.linalg.norm(t - centre, axis=1))
                resid.setdefault(n, {})[W] = (th, e, np.asarray(S[n][W]))
    rows: dict[str, dict[str, Any]] = {}
    for n in names:
        rows[n] = {}
        for W in windows:
            sig = np.asarray(S[n][W]) if S[n][W] else None
            rows[n][f"W={W:g}"] = score(np.asarray(P[n][W]), np.asarray(T[W]), centre, sig)
    out: dict[str, Any] = {"benchmark": benchmark, "quick": quick, "stride": stride,
                           "alpha": alpha, "windows_s": list(windows),
                           "sessions": [d.name for d in dirs], "methods": rows}
    if resid:
        out["_residuals"] = resid  # not JSON: for --fit-sigma-scale, removed before writing
    return out


def markdown(res: dict[str, Any]) -> str:
    """E / median bearing error (and coverage) per method and W."""
    ws = [f"W={w:g}" for w in res["windows_s"]]
    lines = [f"**{res['benchmark']}** (stride {res['stride']}, alpha {res['alpha']:g}; "
             "E m / median bearing deg)", "",
             "| method | " + " | ".join(f"{w} s" for w in ws) + " |",
             "|---|" + "---:|" * len(ws)]
    for n, row in res["methods"].items():
        lines.append(f"| {n} | " + " | ".join(
            f"{row[w]['E_m']:.2f} / {row[w]['bearing_median_deg']:.2f}" for w in ws) + " |")
    for n, row in res["methods"].items():
        if "cov_dir_1sigma" in row[ws[0]]:
            lines.append("")
            lines.append(f"coverage of {n}'s own sigmas (1 / 2 sigma; direction, log range): "
                         + "; ".join(f"{w}: {row[w]['cov_dir_1sigma']:.3f} / "
                                     f"{row[w]['cov_dir_2sigma']:.3f}, "
                                     f"{row[w]['cov_logr_1sigma']:.3f} / "
                                     f"{row[w]['cov_logr_2sigma']:.3f}" for w in ws))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.eval_generalization",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--benchmark", required=True, help="benchmark to score on")
    ap.add_argument("--model", type=Path, action="append", default=[],
                    help="an ONNX artifact (repeatable)")
    ap.add_argument("--windows", type=float, nargs="+", default=[0.23, 1.0],
                    help="window lengths, s (default 0.23 1.0)")
    ap.add_argument("--alpha", type=float, default=1.0, help="alpha of the artifacts")
    ap.add_argument("--stride", type=int, default=30, help="every n-th truth row (default 30)")
    ap.add_argument("--cache-dir", type=Path, default=Path("data_cache"))
    ap.add_argument("--quick", action="store_true", help="the benchmark's quick variant")
    ap.add_argument("--out", type=Path, default=None, help="write the JSON here")
    ap.add_argument("--no-classical", action="store_true",
                    help="score the artifacts only (no classical, classical+refl)")
    ap.add_argument("--fit-sigma-scale", action="store_true",
                    help="fit the first artifact's sigma_calibration on this (validation) "
                         "benchmark, pooled over --windows, and write it into --card; a test "
                         "benchmark is refused")
    ap.add_argument("--card", type=Path, default=None,
                    help="also write the figures into this model card (.json) under "
                         "generalization.BENCHMARK")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = evaluate(args.benchmark, list(args.model), tuple(args.windows), args.alpha,
                   args.stride, args.cache_dir, args.quick, not args.no_classical)
    resid = res.pop("_residuals", {})
    if args.fit_sigma_scale:
        if "test" in args.benchmark:
            raise SystemExit(f"--fit-sigma-scale: {args.benchmark!r} is a test benchmark; fit "
                             "on validation only")
        if args.card is None or not args.model:
            raise SystemExit("--fit-sigma-scale needs --model and --card")
        name = f"onnx {args.model[0].name}"
        if name not in resid:
            raise SystemExit(f"--fit-sigma-scale: {args.model[0]} has no sigma outputs")
        parts = list(resid[name].values())
        k_u, k_r = fit_sigma_scale(np.concatenate([p[0] for p in parts]),
                                   np.concatenate([p[1] for p in parts]),
                                   np.concatenate([p[2] for p in parts]))
        card = json.loads(args.card.read_text())
        old = card.get("sigma_calibration") or {}  # the sigmas above already carry it
        card["sigma_calibration"] = {
            "scale_u": k_u * float(old.get("scale_u", 1.0)),
            "scale_log_range": k_r * float(old.get("scale_log_range", 1.0)),
            "fitted_on": args.benchmark,
            "windows_s": list(args.windows), "stride": args.stride,
            "rule": "each scale minimises max(|c1 - 0.6827|, |c2 - 0.9545|) of its coverage "
                    "over the fit windows pooled (models.eval_generalization.fit_sigma_scale)",
            "note": "the graph's sigmas are multiplied by these in OnnxLocalizer"}
        args.card.write_text(json.dumps(card, indent=2) + "\n")
        after = {}
        for W, (th, e, sg) in resid[name].items():
            d1, d2 = direction_coverage(th, k_u * sg[:, 0])
            r1, r2 = range_coverage(e, k_r * sg[:, 1])
            after[f"W={W:g}"] = {"cov_dir_1sigma": d1, "cov_dir_2sigma": d2,
                                 "cov_logr_1sigma": r1, "cov_logr_2sigma": r2}
        res["sigma_calibration_fitted"] = {"scale_u": k_u, "scale_log_range": k_r,
                                           "coverage_after_scaling (in-sample)": after}
        print(f"coverage after scaling (in-sample): {after}")
        print(f"sigma calibration: scale_u {k_u:.3f}, scale_log_range {k_r:.3f}")
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    res["command"] = "python -m models.eval_generalization " + " ".join(
        sys.argv[1:] if argv is None else argv)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(res, indent=2) + "\n")
    if args.card is not None:
        card = json.loads(args.card.read_text())
        card.setdefault("generalization", {})[args.benchmark] = res
        args.card.write_text(json.dumps(card, indent=2) + "\n")
    print(markdown(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
