"""`make bench` suite "models": localizer latency, onnxruntime vs PyTorch, one thread each.

Median wall time of one `localize` call of the shipped artifact through
`OnnxLocalizer` (the plugin's path) at W = 0.23 s and 2.0 s; baseline: the
network of the card's architecture in PyTorch (eager, sequential reference
scan, `torch.set_num_threads(1)`), measured in the same run. Its weights are
freshly initialised (the checkpoint is not shipped): the cost is the same.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from sim_harness.bench import BenchRow

ARTIFACT = Path(__file__).resolve().parent / "artifacts" / "localizer.onnx"
GOALS_MS = {0.23: 3.0, 2.0: 15.0}


def _median_ms(fn: object, reps: int) -> float:
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))


def bench(quick: bool) -> list[BenchRow]:
    import torch

    from adapters.types import ArrayGeometry
    from gcs_plugin.acoustic.onnx_localizer import OnnxLocalizer
    from models.localizer import LocalizerConfig, MambaLocalizer

    card = json.loads(ARTIFACT.with_suffix(".json").read_text())
    geo = ArrayGeometry(mic_positions=np.asarray(card["mic_positions_m"]), fs=int(card["fs"]),
                        array_id="bench")
    loc = OnnxLocalizer(ARTIFACT, geo, intra_op_threads=1)
    model = MambaLocalizer(LocalizerConfig.from_json_dict(card["architecture"])).eval()
    reps = 5 if quick else 30
    rows = []
    rng = np.random.default_rng(0)
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for W, goal in GOALS_MS.items():
            x = (0.01 * rng.standard_normal((geo.n_mics, int(W * geo.fs)))).astype(np.float32)
            loc.localize(x, 1.0)  # warm-up
            ort_ms = _median_ms(lambda x=x: loc.localize(x, 1.0), reps)
            xt = torch.from_numpy(x)[None]
            al = torch.tensor([1.0])
            with torch.no_grad():
                model(xt, al)
                pt_ms = _median_ms(lambda xt=xt, al=al: model(xt, al), max(3, reps // 3))
            rows.append(BenchRow(suite="models",
                                 name=f"localizer onnxruntime W={W:g} s, 1 thread",
                                 value=ort_ms, unit="ms",
                                 baseline_name="same network, PyTorch 1 thread",
                                 baseline_value=pt_ms, goal=f"< {goal:g} ms", met=ort_ms < goal))
    finally:
        torch.set_num_threads(prev)
    return rows
