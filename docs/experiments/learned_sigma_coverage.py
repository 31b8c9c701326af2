"""Experiment: can the learned sigmas of `localizer_dr.onnx` be calibrated on validation so
that they also cover the held-out synthesis style?

Per window (`models.eval_localizer.eval_windows`: W s centred on every `stride`-th truth row
with the drone present) it records the model's direction and log-range errors, its raw
graph sigmas (the card's `sigma_calibration` divided out) and the probe cues (Q, C_clo) of
the window's central 0.1 s, i.e. whether the presence gate of the tracker and the fusion
(Q >= 0.3 and C_clo >= 0.7, gcs_plugin.loop.tracker) would let the step through. Then, on
each benchmark, it prints the coverage (conventions of gcs_plugin.acoustic.uncertainty:
direction 2-dof, range normal; 1 / 2 sigma, targets 68.3 / 95.4 %) of

- the raw graph sigmas,
- the shipped calibration (the card's scales, fitted on rooftop-val-dr by
  `python -m models.eval_generalization --fit-sigma-scale`),
- a richer map fitted here on the FIRST benchmark (validation) only, on its gated windows:
  sigma = sqrt((f W^d)^2 + (k s^gamma)^2) of the raw sigma s, one map per output, fitted by
  Nelder-Mead on the summed squared (smoothed) coverage misses over W and both levels,

over all windows and over the gated ones; with the median error and median raw sigma that
show why a map fitted on one set does or does not carry to another.

    .venv/bin/python docs/experiments/learned_sigma_coverage.py \
        rooftop-val-dr:10 rooftop-test-alt:30 rooftop-test:30 --windows 0.23 1 2 \
        --out docs/experiments/generalization/sigma_coverage.json

(the windows of the later benchmarks are those W of --windows that are <= 1 s, as in
docs/generalization.md). About 2 min on 2 cores.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize as so

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from adapters.session import read_session  # noqa: E402
from gcs_plugin.acoustic.aacs import AcousticStateExtractor  # noqa: E402
from gcs_plugin.acoustic.onnx_localizer import OnnxLocalizer  # noqa: E402
from gcs_plugin.acoustic.uncertainty import direction_coverage, range_coverage  # noqa: E402
from models.eval_localizer import eval_windows  # noqa: E402
from sim_harness.world.benchmarks import materialize_benchmark  # noqa: E402

MODEL = REPO / "models" / "artifacts" / "localizer_dr.onnx"
Q_MIN, C_MIN = 0.3, 0.7  # the tracker's presence gate (gcs_plugin.loop.tracker defaults)
PROBE_S = 0.1


def collect(benchmark: str, stride: int, windows: tuple[float, ...], model: Path = MODEL,
            exclude: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Per window: W, theta (rad), log ratio, raw sigma_u (rad), raw sigma_log_range, Q, C_clo
    (sessions whose name contains a string of `exclude` are skipped)."""
    cols: dict[str, list[float]] = {k: [] for k in ("W", "theta", "lr", "su", "sr", "Q", "C")}
    for d in materialize_benchmark(benchmark, REPO / "data_cache"):
        if any(x in Path(d).name for x in exclude):
            continue
        s = read_session(d)
        c = np.asarray(s.geometry.mic_positions).mean(axis=0)
        loc = OnnxLocalizer(model, s.geometry)
        ex = AcousticStateExtractor(np.asarray(s.geometry.mic_positions), s.geometry.fs)
        n_probe = int(s.geometry.fs * PROBE_S)
        for W, win, g in eval_windows(s, windows, stride):
            p, sig = loc.localize_with_sigma(win, 1.0)
            assert sig is not None, "localizer_dr.onnx has sigma outputs"
            a = win.shape[1] // 2 - n_probe // 2
            cues = ex.probe_cues(np.ascontiguousarray(win[:, a:a + n_probe]))
            u, t = p - c, np.asarray(g) - c
            cos = float(u @ t / (np.linalg.norm(u) * np.linalg.norm(t)))
            cols["W"].append(W)
            cols["theta"].append(float(np.arccos(np.clip(cos, -1.0, 1.0))))
            cols["lr"].append(float(np.log(np.linalg.norm(u) / np.linalg.norm(t))))
            cols["su"].append(sig[0] / loc.sigma_scale[0])
            cols["sr"].append(sig[1] / loc.sigma_scale[1])
            cols["Q"].append(float(cues.Q))
            cols["C"].append(float(cues.C_clo))
        print(f"[sigma coverage] {benchmark}: {d.name} ({len(cols['W'])} windows)",
              file=sys.stderr, flush=True)
    return {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}


def mapped(W: np.ndarray, s: np.ndarray, p: np.ndarray) -> np.ndarray:
    """sqrt((f W^d)^2 + (k s^gamma)^2) with p = (ln f, d, ln k, ln gamma)."""
    return np.sqrt((np.exp(p[0]) * W ** p[1]) ** 2 + (np.exp(p[2]) * s ** np.exp(p[3])) ** 2)


def _z(D: dict[str, np.ndarray], kind: str, sigma: np.ndarray) -> tuple[np.ndarray, float,
                                                                          float]:
    if kind == "u":
        return D["theta"] / sigma, float(np.sqrt(2.296)), float(np.sqrt(6.180))
    return np.abs(D["lr"]) / sigma, 1.0, 2.0


def fit_map(D: dict[str, np.ndarray], kind: str) -> np.ndarray:
    """The map's parameters minimising the smoothed squared coverage misses over W."""
    s = D["su"] if kind == "u" else D["sr"]

    def loss(p: np.ndarray) -> float:
        z, t1, t2 = _z(D, kind, mapped(D["W"], s, p))
        sg = lambda x: 1.0 / (1.0 + np.exp(-x / 0.05))  # noqa: E731
        out = 0.0
        for w in np.unique(D["W"]):
            m = D["W"] == w
            out += (sg(np.log(t1 / z[m])).mean() - 0.6827) ** 2
            out += (sg(np.log(t2 / z[m])).mean() - 0.9545) ** 2
        return float(out)

    base = np.log(0.005) if kind == "u" else np.log(0.5)
    starts = [[base, 0.0, np.log(0.5), 0.0], [base + 0.7, -0.5, 0.0, np.log(1.5)],
              [base - 0.9, 0.0, np.log(0.2), np.log(0.7)]]
    best = min((so.minimize(loss, np.asarray(p0), method="Nelder-Mead",
                            options={"maxiter": 8000, "xatol": 1e-6, "fatol": 1e-11})
                for p0 in starts), key=lambda r: r.fun)
    return np.asarray(best.x)


def table(D: dict[str, np.ndarray], scales: tuple[float, float], pu: np.ndarray,
          pr: np.ndarray) -> dict[str, Any]:
    """Coverage (%) per W of the raw, card-scaled and mapped sigmas, all and gated windows."""
    gated = (D["Q"] >= Q_MIN) & (D["C"] >= C_MIN)
    out: dict[str, Any] = {}
    for w in np.unique(D["W"]):
        for label, m in (("all", D["W"] == w), ("gated", (D["W"] == w) & gated)):
            if not m.any():
                continue
            row: dict[str, Any] = {
                "n": int(m.sum()),
                "median_theta_deg": float(np.degrees(np.median(D["theta"][m]))),
                "median_raw_sigma_u_deg": float(np.degrees(np.median(D["su"][m]))),
                "median_abs_log_ratio": float(np.median(np.abs(D["lr"][m]))),
                "median_raw_sigma_log_range": float(np.median(D["sr"][m]))}
            for name, su, sr in (
                    ("raw", D["su"][m], D["sr"][m]),
                    ("card", scales[0] * D["su"][m], scales[1] * D["sr"][m]),
                    ("map", mapped(D["W"][m], D["su"][m], pu),
                     mapped(D["W"][m], D["sr"][m], pr))):
                d1, d2 = direction_coverage(D["theta"][m], su)
                r1, r2 = range_coverage(D["lr"][m], sr)
                row[name] = {"dir": [100 * d1, 100 * d2], "log_range": [100 * r1, 100 * r2]}
            out[f"W={w:g} {label}"] = row
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("benchmarks", nargs="+", help="BENCHMARK:STRIDE; the first is the fit set")
    ap.add_argument("--windows", type=float, nargs="+", default=[0.23, 1.0, 2.0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--model", type=Path, default=MODEL, help="ONNX artifact with sigma outputs")
    ap.add_argument("--exclude", nargs="*", default=[],
                    help="skip sessions whose name contains one of these (e.g. a fit half)")
    args = ap.parse_args(argv)
    specs = [(b.split(":")[0], int(b.split(":")[1]) if ":" in b else 30) for b in args.benchmarks]
    if "test" in specs[0][0]:
        raise SystemExit(f"the fit set {specs[0][0]!r} is a test benchmark; fit on validation")
    card_p = args.model.with_suffix(".json")
    card = json.loads(card_p.read_text()) if card_p.is_file() else {}
    cal = card.get("sigma_calibration") or {}
    scales = (float(cal.get("scale_u", 1.0)), float(cal.get("scale_log_range", 1.0)))
    data = {}
    for i, (b, stride) in enumerate(specs):
        ws = tuple(args.windows) if i == 0 else tuple(w for w in args.windows if w <= 1.0)
        data[b] = collect(b, stride, ws, args.model, tuple(args.exclude))
    fit = data[specs[0][0]]
    g = (fit["Q"] >= Q_MIN) & (fit["C"] >= C_MIN)
    fit_g = {k: v[g] for k, v in fit.items()}
    pu, pr = fit_map(fit_g, "u"), fit_map(fit_g, "r")
    res: dict[str, Any] = {
        "model": args.model.name, "exclude": list(args.exclude), "card_scales": scales,
        "fit_set": specs[0][0],
        "map_u": {"floor_deg": float(np.degrees(np.exp(pu[0]))), "floor_W_exp": float(pu[1]),
                  "k": float(np.exp(pu[2])), "gamma": float(np.exp(pu[3]))},
        "map_log_range": {"floor": float(np.exp(pr[0])), "floor_W_exp": float(pr[1]),
                          "k": float(np.exp(pr[2])), "gamma": float(np.exp(pr[3]))},
        "benchmarks": {b: table(data[b], scales, pu, pr) for b, _ in specs},
        "command": "python docs/experiments/learned_sigma_coverage.py " + " ".join(
            sys.argv[1:] if argv is None else argv)}
    print("| set | W | windows | direction raw / card / map (1 / 2 sigma, %) "
          "| log range raw / card / map |")
    print("|---|---|---|---|---|")
    for b, rows in res["benchmarks"].items():
        for key, r in rows.items():
            f = lambda x: f"{x[0]:.0f} / {x[1]:.0f}"  # noqa: E731
            print(f"| {b} | {key} | {r['n']} | {f(r['raw']['dir'])}, {f(r['card']['dir'])}, "
                  f"{f(r['map']['dir'])} | {f(r['raw']['log_range'])}, "
                  f"{f(r['card']['log_range'])}, {f(r['map']['log_range'])} |")
    if args.out is not None:
        args.out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
