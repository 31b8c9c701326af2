"""`cuas export range-calibration`: fit the range calibration on validation, put it in the graph.

Steps (models.range_calibration for the method):

1. strip any calibration the artifact already carries (the network's raw output);
2. r0 = geometric-mean range of the prior benchmark's truth (`rooftop-train`);
3. raw positions on the fit benchmark (`rooftop-val-levels`, every `--fit-stride`-th
   truth row, W in FIT_WINDOWS, alpha in FIT_ALPHAS); w = the grid weight with the
   lowest mean E (the classical localizer has its own, fitted the same way by
   `cuas train classical` and stored in its JSON);
4. append the calibration to the graph, check onnxruntime against the numpy formula
   on raw outputs at every parity window, write the artifact and its card
   (`range_calibration`, and `evaluation` re-made on `--eval-benchmark` with rows
   before and after calibration).

Glossary: M microphones, N samples of a window.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import onnx

from adapters.session import read_session
from gcs_plugin.acoustic.localizer import ClassicalCalibration
from gcs_plugin.acoustic.reflection_ranging import site_from_scene
from gcs_plugin.artifacts import CLASSICAL_JSON, onnx_session, read_card
from models.eval_localizer import (
    Predictions,
    classical_predictions,
    collect_predictions,
    truth_ranges,
)
from models.range_calibration import (
    RangeCalibration,
    append,
    fit_weight,
    is_calibrated,
    prior_range,
    strip,
)
from sim_harness.world.benchmarks import materialize_benchmark

FIT_WINDOWS = (0.23, 0.5, 1.0, 2.0)
FIT_ALPHAS = (0.0, 0.5, 1.0)
PARITY_WINDOWS = (0.1, 0.23, 0.5, 1.0, 2.0)
PARITY_TOL_M = 1e-4
REFLECTION_KEY = "classical with range from the ground reflection"
"""The card's evaluation row of the classical localizer with range from the reflection."""


def _conditions(pred: Predictions, learned: bool) -> list[tuple[np.ndarray, np.ndarray]]:
    if learned:
        return [(pred.learned[a][w], pred.truth[w]) for a in pred.alphas for w in pred.windows]
    return [(pred.classical[w], pred.truth[w]) for w in pred.windows]


def _classical_E(dirs: list[Path], pred: Predictions, calibration: ClassicalCalibration | None,
                 reflection: bool = False) -> dict[str, float]:
    """E by window of the classical localizer (models.eval_localizer.classical_predictions)
    on the same windows as `pred`."""
    truth, p = classical_predictions(dirs, pred.windows, pred.stride, calibration, reflection)
    return {f"W={W:g}": float(np.linalg.norm(p[W] - truth[W], axis=-1).mean())
            for W in pred.windows}


def _shipped_calibration() -> ClassicalCalibration | None:
    """models/artifacts/classical.json, or None (uncalibrated defaults) if it is missing."""
    return (ClassicalCalibration.from_json(CLASSICAL_JSON)
            if CLASSICAL_JSON.is_file() else None)


def _classical_without_range_calibration(dirs: list[Path], pred: Predictions
                                         ) -> dict[str, float]:
    """E by window of the classical localizer with the range calibration of its JSON removed
    (the card's baseline before calibration); uncalibrated defaults if there is no JSON."""
    cal = _shipped_calibration()
    raw = None if cal is None else dataclasses.replace(cal, range_calibration=None,
                                                       range_calibration_fit=None)
    return _classical_E(dirs, pred, raw)


def _classical_with_reflection(dirs: list[Path], pred: Predictions) -> dict[str, float] | None:
    """E by window of the classical localizer as shipped plus range from the ground
    reflection (gcs_plugin.acoustic.reflection_ranging); None when a session records no reflecting
    plane."""
    if any(site_from_scene(read_session(d, load_audio=False).scene) is None for d in dirs):
        return None
    return _classical_E(dirs, pred, _shipped_calibration(), reflection=True)


def _surgery_parity(raw_path: Path, cal_path: Path, cal: RangeCalibration, n_mics: int,
                    fs: int, seed: int = 0) -> float:
    """Max |calibrated graph - cal.apply(raw graph)| (m) over windows of PARITY_WINDOWS."""
    rng = np.random.default_rng(seed)
    raw = onnx_session(raw_path)
    calibrated = onnx_session(cal_path)
    worst = 0.0
    for W in PARITY_WINDOWS:
        x = (0.02 * rng.standard_normal((1, n_mics, int(W * fs)))).astype(np.float32)
        for a in (0.0, 1.0):
            feed = {"audio": x, "alpha": np.array([a], np.float32)}
            p_raw = np.asarray(raw.run(None, feed)[0], np.float64)
            p_cal = np.asarray(calibrated.run(None, feed)[0], np.float64)
            worst = max(worst, float(np.max(np.abs(p_cal - cal.apply(p_raw)))))
    return worst


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of the `range-calibration` target (the shared ones are in models.export)."""
    parser.add_argument("--model", type=Path, default=None,
                        help="range-calibration: the .onnx to calibrate in place, with its card "
                             "(default: --out, i.e. models/artifacts/localizer.onnx)")
    parser.add_argument("--fit-benchmark", default="rooftop-val-levels",
                        help="range-calibration: validation benchmark w is fitted on "
                             "(default rooftop-val-levels; never a test benchmark)")
    parser.add_argument("--prior-benchmark", default="rooftop-train",
                        help="range-calibration: benchmark whose truth gives r0 "
                             "(default rooftop-train)")
    parser.add_argument("--fit-stride", type=int, default=10,
                        help="range-calibration: every n-th truth row of the fit benchmark")
    parser.add_argument("--quick", action="store_true",
                        help="range-calibration: use the benchmarks' quick (2 x 20 s) "
                             "variants (tests)")


def run(args: argparse.Namespace) -> int:
    src: Path = args.model or args.out
    out = src  # in place: the artifact and its card are rewritten together
    if not src.is_file():
        raise FileNotFoundError(f"model {src} does not exist (export it with "
                                "`cuas export localizer`)")
    if args.fit_stride < 1 or args.eval_stride < 1:
        raise ValueError(f"--fit-stride and --eval-stride must be >= 1, got {args.fit_stride}, "
                       f"{args.eval_stride}")
    if "test" in args.fit_benchmark or "test" in args.prior_benchmark:
        raise ValueError(f"refusing to fit on a test benchmark ({args.fit_benchmark!r}, "
                       f"{args.prior_benchmark!r}): test sets are for reporting only")
    def dirs_of(name: str) -> list[Path]:
        return [Path(p) for p in materialize_benchmark(name, args.cache_dir, quick=args.quick)]

    t0 = time.perf_counter()
    card = read_card(src)
    model = onnx.load(str(src))
    had = is_calibrated(model)
    with tempfile.TemporaryDirectory(prefix="cuas-range-") as tmp:
        raw_path = Path(tmp) / src.name
        onnx.save(strip(model), str(raw_path))
        shutil.copy(src.with_suffix(".json"), raw_path.with_suffix(".json"))
        r0 = prior_range(truth_ranges(dirs_of(args.prior_benchmark)))
        fit_dirs = dirs_of(args.fit_benchmark)
        print(f"r0 = {r0:.3f} m from {args.prior_benchmark}; raw positions on "
              f"{len(fit_dirs)} sessions of {args.fit_benchmark} ...", file=sys.stderr)
        fit = collect_predictions(raw_path, fit_dirs, FIT_WINDOWS, FIT_ALPHAS,
                                  args.fit_stride)
        w, table = fit_weight(_conditions(fit, learned=True), r0)
        cal = RangeCalibration(w, r0)
        calibrated = append(model, cal)
        tmp_out = Path(tmp) / ("calibrated_" + src.name)
        onnx.save(calibrated, str(tmp_out))
        worst = _surgery_parity(raw_path, tmp_out, cal, int(card["n_mics"]), int(card["fs"]))
        if worst > PARITY_TOL_M:
            raise ValueError(f"calibrated graph differs from the formula by {worst:.3e} m "
                           f"(> {PARITY_TOL_M} m)")
        evaluation: dict[str, Any] | None = None
        if args.eval_benchmark:
            if args.eval_benchmark == args.fit_benchmark:
                raise ValueError("--eval-benchmark must differ from --fit-benchmark")
            dirs = dirs_of(args.eval_benchmark)
            pred = collect_predictions(raw_path, dirs, stride=args.eval_stride)
            fs_name = card["feature_set"]
            evaluation = {k: v for k, v in (card.get("evaluation") or {}).items()
                          if k not in ("benchmark", "stride", REFLECTION_KEY)
                          and not k.startswith(fs_name)}
            after, before = pred.table(cal.apply), pred.table()
            raw_classical = _classical_without_range_calibration(dirs, pred)
            refl_classical = _classical_with_reflection(dirs, pred)
            evaluation = {
                "benchmark": args.eval_benchmark, "stride": args.eval_stride,
                fs_name: after.to_json_dict(),
                f"{fs_name} before range calibration": before.to_json_dict(),
                "classical without its range calibration": raw_classical,
                **({} if refl_classical is None else {REFLECTION_KEY: refl_classical}),
                **evaluation}
            print(after.markdown(f"{args.eval_benchmark}, {fs_name}, range-calibrated "
                                 f"(w = {w:g})"))
            print(before.markdown(f"{args.eval_benchmark}, {fs_name}, before calibration"))
            print("| classical without its range calibration | " + " | ".join(
                f"{raw_classical[f'W={W:g}']:.2f}" for W in pred.windows) + " |")
            if refl_classical is not None:
                print(f"| {REFLECTION_KEY} | " + " | ".join(
                    f"{refl_classical[f'W={W:g}']:.2f}" for W in pred.windows) + " |")
        shutil.copy(tmp_out, out)
    card["file"] = out.name
    card["size_bytes"] = out.stat().st_size
    card["outputs"]["position"]["note"] = ("range-calibrated (card: range_calibration); the "
                                           "network's own output is the graph tensor "
                                           "'position_raw'")
    card["range_calibration"] = {
        **cal.to_json_dict(),
        "method": "log r' = w log r + (1 - w) log r0, direction kept "
                  "(gcs_plugin/acoustic/range_calibration.py; graph nodes: "
                  "models/range_calibration.py)",
        "prior_range_from": f"geometric mean of the truth ranges of {args.prior_benchmark}",
        "fitted_on": args.fit_benchmark, "fit_stride": args.fit_stride,
        "fit_windows_s": list(FIT_WINDOWS), "fit_alphas": list(FIT_ALPHAS),
        "fit_windows": {f"W={W:g}": int(len(fit.truth[W])) for W in FIT_WINDOWS},
        "objective": "mean over (W, alpha) of E, m; grid of w step 0.05",
        "E_by_weight": {f"{k:g}": v for k, v in table.items()},
        "replaced_an_earlier_calibration": had,
        "surgery_parity_max_abs_m": worst,
        "command": "cuas export range-calibration " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in (
                ("model", args.model), ("fit_benchmark", args.fit_benchmark),
                ("prior_benchmark", args.prior_benchmark), ("fit_stride", args.fit_stride),
                ("eval_benchmark", args.eval_benchmark), ("eval_stride", args.eval_stride))
            if v not in (None, "")) + (" --quick" if args.quick else ""),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    if evaluation is not None:
        card["evaluation"] = evaluation
    out.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    print(f"w = {w:g} (E {table[w]:.3f} m vs {table[1.0]:.3f} m uncalibrated on "
          f"{args.fit_benchmark}); wrote {out} and its card", file=sys.stderr)
    return 0
