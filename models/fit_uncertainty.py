"""Fit each localizer's calibrated uncertainty on validation sessions; write the JSON card.

    python -m models.fit_uncertainty [--benchmark rooftop-val] [--quick] [--windows 0.23 0.5 1.0]
        [--localizers classical classical+refl onnx] [--cache data_cache]
        [--out models/artifacts/uncertainty.json] [--check rooftop-test]
        [--features 1 ln_W sin_el]

Every session of the (validation-only) benchmark is replayed with each localizer at each
fixed window W (`sim_harness.eval.replay.replay_session`, policy `fixed:W`); each localized
step with the drone present gives one sample: the cues (Q, C_clo), W, the estimate's
elevation, the direction error theta (angle between the estimate and the truth, both from
the array's origin, rad) and the log range ratio ln(|p_hat| / |p_true|). The log-linear models of
`gcs_plugin.acoustic.uncertainty` (on `--features`) are then maximum-likelihood fits:

- direction (Rayleigh, 2 dof): minimise sum 2 eta + theta^2 exp(-2 eta) / 2 over eta = X b_u;
- range (normal): minimise sum eta + e^2 exp(-2 eta) / 2 over eta = X b_r,

each convex in its coefficients, with a small ridge (RIDGE) on the non-constant terms so a
feature that does not vary (one W only) stays at 0. The errors are heavy-tailed (a weakly
heard bearing can be tens of degrees off), and a plain ML fit would widen every sigma to
cover them; the fit is therefore *trimmed*: refitted TRIM_ROUNDS times on the steps inside
the 99.9 % region of the current fit (theta^2 / sigma^2 <= 13.82, |e| / sigma <= 3.29).
Those outliers are left to the fusion tracker's Mahalanobis gate; the card reports their
fraction and the coverage over *all* steps (1 and 2 sigma, the conventions of that module),
with the number of steps and the sessions. `--check B` adds the same coverage on B's quick
sessions (never fitted on), to show how the calibration holds where it was not fitted.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.optimize as so

from gcs_plugin.acoustic.uncertainty import (
    DEFAULT_FEATURES,
    KNOWN_FEATURES,
    UncertaintyModel,
    direction_coverage,
    features,
    range_coverage,
    write_uncertainty_card,
)
from gcs_plugin.artifacts import UNCERTAINTY_JSON
from sim_harness.eval.replay import replay_session
from sim_harness.world.benchmarks import materialize_benchmark

RIDGE = 1e-3
"""Ridge weight on the non-constant coefficients (per sample)."""
TRIM_ROUNDS = 3
"""Refits on the inliers of the previous fit."""
TRIM_D2 = {2: 13.816, 1: 10.828}
"""The 99.9 % chi-square quantile by dof: steps beyond it are outliers of the fit."""


def fit_log_sigma(X: np.ndarray, err: np.ndarray, dof: int) -> np.ndarray:
    """ML coefficients b of ln sigma = X b for errors `err` with `dof` Gaussian axes.

    dof 2: err is an angle theta >= 0 (Rayleigh); dof 1: err is a signed normal deviate.
    Minimises sum dof eta + err^2 exp(-2 eta) / 2 (+ ridge), eta = X b.

    Args:
        X: (K, F) design matrix (first column the constant). err: (K,) errors.
    """
    X = np.asarray(X, dtype=np.float64)
    e2 = np.asarray(err, dtype=np.float64) ** 2
    if X.ndim != 2 or X.shape[0] != e2.shape[0] or X.shape[0] < X.shape[1]:
        raise ValueError(f"need X (K, F) with K >= F matching err (K,); got {X.shape}, "
                         f"{e2.shape}")
    k = X.shape[0]
    pen = np.full(X.shape[1], RIDGE * k)
    pen[0] = 0.0

    def f(b: np.ndarray) -> tuple[float, np.ndarray]:
        eta = X @ b
        w = e2 * np.exp(-2 * eta)
        val = float(np.sum(dof * eta + 0.5 * w) + np.sum(pen * b * b))
        grad = X.T @ (dof - w) + 2 * pen * b
        return val, grad

    b0 = np.zeros(X.shape[1])
    b0[0] = 0.5 * np.log(max(np.mean(e2) / dof, 1e-12))
    res = so.minimize(f, b0, jac=True, method="L-BFGS-B")
    return np.asarray(res.x, dtype=np.float64)


def fit_trimmed(X: np.ndarray, err: np.ndarray, dof: int) -> tuple[np.ndarray, float]:
    """`fit_log_sigma` refitted TRIM_ROUNDS times on the previous fit's 99.9 % inliers.

    Returns:
        (coefficients, fraction of all steps outside the final fit's 99.9 % region).
    """
    X = np.asarray(X, dtype=np.float64)
    err = np.asarray(err, dtype=np.float64)
    keep = np.ones(len(err), dtype=bool)
    b = fit_log_sigma(X, err, dof)
    for _ in range(TRIM_ROUNDS):
        d2 = (err / np.exp(X @ b)) ** 2
        keep = d2 <= TRIM_D2[dof]
        if keep.sum() < X.shape[1]:
            break
        b = fit_log_sigma(X[keep], err[keep], dof)
    d2 = (err / np.exp(X @ b)) ** 2
    return b, float(np.mean(d2 > TRIM_D2[dof]))


def collect_steps(session_dirs: list[Path], localizer: str, windows: list[float],
                  out_root: Path) -> dict[str, np.ndarray]:
    """Replay every session at every W; per localized step with the drone present:
    Q, C_clo, W, sin_el (the estimate's), theta (rad), log_ratio, el_true (the truth's
    elevation, rad), el_err (estimated minus true elevation, rad): (K,) arrays by name."""
    cols: dict[str, list[float]] = {k: [] for k in ("Q", "C_clo", "W", "sin_el", "theta",
                                                     "log_ratio", "el_true", "el_err")}
    for sdir in session_dirs:
        for W in windows:
            out = out_root / f"{sdir.name}_{localizer.replace('+', '_')}_{W:g}"
            res = replay_session(sdir, policy_spec=f"fixed:{W:g}", localizer_name=localizer,
                                 out_dir=out)
            if res.truth is None or res.present is None:
                raise ValueError(f"{sdir}: no truth; the fit needs validation sessions "
                                 "with truth")
            for s, p_true, pres in zip(res.steps, res.truth, res.present, strict=True):
                p = np.asarray(s.estimate.p, dtype=np.float64)
                if not (s.localized and pres and np.all(np.isfinite(p))):
                    continue
                r_hat, r_true = float(np.linalg.norm(p)), float(np.linalg.norm(p_true))
                if r_hat <= 0 or r_true <= 0:
                    continue
                cos = float(np.clip(p @ p_true / (r_hat * r_true), -1.0, 1.0))
                cols["Q"].append(float(s.cues.Q))
                cols["C_clo"].append(float(s.cues.C_clo))
                cols["W"].append(float(s.estimate.W))
                cols["sin_el"].append(float(p[2] / r_hat))
                el_true = float(np.arcsin(np.clip(p_true[2] / r_true, -1.0, 1.0)))
                cols["el_true"].append(el_true)
                cols["el_err"].append(float(np.arcsin(np.clip(p[2] / r_hat, -1.0, 1.0)))
                                      - el_true)
                cols["theta"].append(float(np.arccos(cos)))
                cols["log_ratio"].append(float(np.log(r_hat / r_true)))
    return {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}


ELEVATION_BINS_DEG = (("el_below_30_deg", -90.0, 30.0), ("el_30_60_deg", 30.0, 60.0),
                      ("el_above_60_deg", 60.0, 90.1))
"""Truth-elevation bins of the per-bin error figures in the card."""


def by_elevation(data: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Per truth-elevation bin: steps, median direction error and median elevation error
    (estimated minus true, deg): where the errors are and whether they are biased."""
    el = np.degrees(data["el_true"])
    out = {}
    for name, lo, hi in ELEVATION_BINS_DEG:
        m = (el >= lo) & (el < hi)
        if not m.any():
            continue
        out[name] = {
            "n_steps": int(m.sum()),
            "theta_median_deg": round(float(np.degrees(np.median(data["theta"][m]))), 3),
            "elevation_error_median_deg": round(float(np.degrees(np.median(
                data["el_err"][m]))), 3)}
    return out


def sigmas(model: UncertaintyModel, data: dict[str, np.ndarray]) -> tuple[np.ndarray,
                                                                          np.ndarray]:
    """(sigma_u (K,), sigma_log_range (K,)) of the model at every step of `data`."""
    args = (data["Q"], data["C_clo"], data["W"], data["sin_el"])
    return model.sigmas_u(*args), model.sigmas_log_range(*args)


def fit_model(localizer: str, data: dict[str, np.ndarray], sessions: list[str],
              names: tuple[str, ...] = DEFAULT_FEATURES) -> UncertaintyModel:
    """The fitted model of one localizer from `collect_steps` output, coverage in `info`."""
    X = features(data["Q"], data["C_clo"], data["W"], data["sin_el"], names)
    b_u, out_u = fit_trimmed(X, data["theta"], dof=2)
    b_r, out_r = fit_trimmed(X, data["log_ratio"], dof=1)
    model = UncertaintyModel(localizer=localizer, coef_u=tuple(b_u), coef_logr=tuple(b_r),
                             features=names)
    su, sr = sigmas(model, data)
    d1, d2 = direction_coverage(data["theta"], su)
    r1, r2 = range_coverage(data["log_ratio"], sr)
    info = {"n_steps": int(X.shape[0]), "sessions": sessions,
            "windows_s": sorted({round(float(w), 3) for w in data["W"]}),
            "direction_coverage_1sigma": round(d1, 4),
            "direction_coverage_2sigma": round(d2, 4),
            "range_coverage_1sigma": round(r1, 4), "range_coverage_2sigma": round(r2, 4),
            "direction_outlier_fraction": round(out_u, 4),
            "range_outlier_fraction": round(out_r, 4),
            "theta_median_deg": round(float(np.degrees(np.median(data["theta"]))), 3),
            "theta_p90_deg": round(float(np.degrees(np.percentile(data["theta"], 90))), 3),
            "sigma_u_median_deg": round(float(np.degrees(np.median(su))), 3),
            "log_ratio_median": round(float(np.median(data["log_ratio"])), 4),
            "sigma_log_range_median": round(float(np.median(sr)), 4),
            "by_elevation": by_elevation(data)}
    return UncertaintyModel(localizer=localizer, coef_u=model.coef_u, coef_logr=model.coef_logr,
                            features=names, info=info)


def check_model(model: UncertaintyModel, data: dict[str, np.ndarray]) -> dict[str, float]:
    """Coverage (1 and 2 sigma) of a fitted model on other steps (`collect_steps` output)."""
    su, sr = sigmas(model, data)
    d1, d2 = direction_coverage(data["theta"], su)
    r1, r2 = range_coverage(data["log_ratio"], sr)
    return {"n_steps": int(len(su)), "direction_coverage_1sigma": round(d1, 4),
            "direction_coverage_2sigma": round(d2, 4), "range_coverage_1sigma": round(r1, 4),
            "range_coverage_2sigma": round(r2, 4),
            "log_ratio_median": round(float(np.median(data["log_ratio"])), 4),
            "log_ratio_p10_p90": [round(float(np.percentile(data["log_ratio"], q)), 4)
                                  for q in (10, 90)],
            "by_elevation": by_elevation(data)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.fit_uncertainty", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--benchmark", default="rooftop-val",
                    help="validation benchmark (never a test set; default rooftop-val)")
    ap.add_argument("--quick", action="store_true", help="its quick sessions (2 x 20 s)")
    ap.add_argument("--windows", type=float, nargs="+", default=[0.23, 0.5, 1.0],
                    help="fixed windows W to replay at, s (default 0.23 0.5 1.0)")
    ap.add_argument("--localizers", nargs="+",
                    default=["classical", "classical+refl", "onnx"])
    ap.add_argument("--features", nargs="+", default=list(DEFAULT_FEATURES),
                    choices=KNOWN_FEATURES,
                    help=f"regressors (default {' '.join(DEFAULT_FEATURES)}; "
                         "gcs_plugin.acoustic.uncertainty says why not Q and C_clo)")
    ap.add_argument("--cache", type=Path, default=Path("data_cache"))
    ap.add_argument("--out", type=Path, default=UNCERTAINTY_JSON)
    ap.add_argument("--check", metavar="BENCHMARK", default=None,
                    help="also report coverage (not fitted on) on this benchmark's quick "
                         "sessions, e.g. rooftop-test: how the calibration holds on drones "
                         "and flights it never saw")
    args = ap.parse_args(argv)
    if "test" in args.benchmark:
        raise ValueError(f"--benchmark {args.benchmark}: the fit takes validation sets only "
                         "(a test set is for --check)")
    t0 = time.perf_counter()
    dirs = materialize_benchmark(args.benchmark, args.cache, quick=args.quick, progress=False)
    names = [d.name for d in dirs]
    models = []
    check_dirs = [] if args.check is None else materialize_benchmark(
        args.check, args.cache, quick=True, progress=False)
    with tempfile.TemporaryDirectory() as tmp:
        for loc in args.localizers:
            data = collect_steps(dirs, loc, args.windows, Path(tmp))
            m = fit_model(loc, data, names, tuple(args.features))
            if check_dirs:
                other = collect_steps(check_dirs, loc, args.windows, Path(tmp) / "check")
                m.info[f"check_{args.check}-quick"] = check_model(m, other)
            models.append(m)
            print(f"{loc}: {m.info}", file=sys.stderr)
    cmd = "python -m models.fit_uncertainty " + " ".join(sys.argv[1:] if argv is None else argv)
    write_uncertainty_card(models, args.out, meta={
        "what": "calibrated 1-sigma direction and log-range errors per localizer "
                "(gcs_plugin.acoustic.uncertainty)",
        "benchmark": args.benchmark + ("-quick" if args.quick else ""),
        "command": cmd.strip(), "fit_wall_s": round(time.perf_counter() - t0, 1)})
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
