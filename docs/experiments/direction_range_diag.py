"""Direction and range errors of the shipped localizers on rooftop-test (a diagnostic).

For windows of 1 s centred on every 30th truth row with the drone present (the card's
evaluation windows), prints per localizer the angle between estimate and truth seen
from the array (median, p90, deg), the ratio of estimated to true range (median, p10,
p90) and E. Run from the repository root:

    .venv/bin/python docs/experiments/direction_range_diag.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from models.eval_localizer import collect_predictions
from sim_harness.world.benchmarks import materialize_benchmark

ARTIFACTS = Path("models/artifacts")


def summary(p: np.ndarray, gt: np.ndarray) -> str:
    """(K, 3) estimates and truth, m -> one line of angle / range-ratio / E figures."""
    u = p / np.linalg.norm(p, axis=1, keepdims=True)
    g = gt / np.linalg.norm(gt, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip((u * g).sum(1), -1.0, 1.0)))
    ratio = np.linalg.norm(p, axis=1) / np.linalg.norm(gt, axis=1)
    return (f"angle median {np.median(ang):.2f} p90 {np.percentile(ang, 90):.2f} deg; "
            f"range ratio median {np.median(ratio):.2f} (p10 {np.percentile(ratio, 10):.2f}, "
            f"p90 {np.percentile(ratio, 90):.2f}); E {np.linalg.norm(p - gt, axis=1).mean():.2f} m")


def main() -> None:
    dirs = materialize_benchmark("rooftop-test", Path("data_cache"), progress=False)
    for name in ("localizer.onnx", "localizer_gcc.onnx", "localizer_melgcc.onnx"):
        pr = collect_predictions(ARTIFACTS / name, dirs, windows=(1.0,), alphas=(1.0,),
                                 stride=30, progress=False)
        print(f"{name}, alpha 1: {summary(pr.learned[1.0][1.0], pr.truth[1.0])}")
    print(f"classical: {summary(pr.classical[1.0], pr.truth[1.0])}")


if __name__ == "__main__":
    main()
