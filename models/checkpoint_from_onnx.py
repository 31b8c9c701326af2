"""Recover the torch checkpoint of the shipped Mamba localizer from its ONNX artifact.

The batched policy-cache builder (`models.env.build_cache_torch`) needs the torch
model; the checkpoints live under `runs/` (not committed), the ONNX file and its
card are. The exporter (torch.onnx dynamo) keeps most parameters under their
state-dict names (`model.<name>`) and folds a few into graph constants: the
linear weights it transposes for MatMul (`embed`, and per Mamba block `in_proj`,
`x_proj`, `dt_proj`, `out_proj`) and `A = -exp(A_log)`. This module maps those
back by block order and shape, rebuilds the rest from the card's architecture,
and refuses to write a checkpoint whose outputs differ from the ONNX graph's.

    python -m models.checkpoint_from_onnx --out runs/loc_shipped/stage2_best.pt
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from gcs_plugin.artifacts import LOCALIZER_ONNX, read_card
from models.export import parity
from models.localizer import LocalizerConfig, MambaLocalizer
from models.range_calibration import strip

# per Mamba block, in graph order: (state-dict suffix, how the graph holds it)
_BLOCK_FOLDED = (("in_proj.weight", "T"), ("A_log", "neg_exp"), ("x_proj.weight", "T"),
                 ("dt_proj.weight", "T"), ("out_proj.weight", "T"))


def _folded_constants(inits: dict[str, np.ndarray], shapes: list[tuple[int, ...]]
                      ) -> list[np.ndarray]:
    """Graph constants (not `model.*`) of the given shapes, in graph order, one per shape."""
    out = []
    pool = [(k, v) for k, v in inits.items() if not k.startswith("model.")]
    used: set[str] = set()
    for shape in shapes:
        hit = next(((k, v) for k, v in pool if v.shape == shape and k not in used), None)
        if hit is None:
            raise ValueError(f"the ONNX graph has no unused constant of shape {shape}")
        used.add(hit[0])
        out.append(hit[1])
    return out


def model_from_onnx(onnx_path: Path, card: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
    """(MambaLocalizer with the ONNX graph's weights, its config dict).

    Raises:
        ValueError: a parameter of the card's architecture is not in the graph.
    """
    cfg = LocalizerConfig.from_json_dict(card["architecture"])
    model = MambaLocalizer(cfg)
    sd = model.state_dict()
    graph = onnx.load(str(onnx_path)).graph
    inits = {i.name: numpy_helper.to_array(i) for i in graph.initializer}
    new: dict[str, Any] = {}
    for k in sd:
        if f"model.{k}" in inits:
            new[k] = torch.tensor(inits[f"model.{k}"].copy())
    # transposed / folded: embed, then each block in order
    wanted = [("embed.weight", "T")] + [(f"blocks.{i}.{s}", how)
                                         for i in range(cfg.n_layers) for s, how in _BLOCK_FOLDED]
    shapes = []
    for k, how in wanted:
        shp = tuple(sd[k].shape)
        shapes.append(shp[::-1] if how == "T" else shp)
    for (k, how), v in zip(wanted, _folded_constants(inits, shapes), strict=True):
        v = v.T if how == "T" else np.log(-v)
        new[k] = torch.tensor(np.ascontiguousarray(v))
    norm = card.get("normalisation", {})
    for k in ("pos_mean", "pos_scale"):
        if k in norm:
            new[k] = torch.tensor(norm[k], dtype=torch.float32)
    for k, v in sd.items():  # constructor-made buffers (filter banks, pair indices)
        new.setdefault(k, v)
    missing = [k for k in sd if k not in new]
    if missing:
        raise ValueError(f"parameters not recovered from {onnx_path}: {missing}")
    model.load_state_dict(new)
    return model.eval(), cfg.to_json_dict()


def parity_with_onnx(model: Any, onnx_path: Path,
                     windows_s: tuple[float, ...] = (0.1, 0.5, 2.0), seed: int = 0) -> float:
    """Largest |torch - ONNX| over windows of `windows_s` and alpha in {0, .5, 1}, m.

    The artifact appends its range calibration to the network; the comparison runs on
    the graph without it (`models.range_calibration.strip`), through `models.export.parity`,
    the exporter's own check.
    """
    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.onnx"
        onnx.save(strip(onnx.load(str(onnx_path))), str(raw))
        return max(parity(model, raw, windows=windows_s, seed=seed).values())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.checkpoint_from_onnx",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--onnx", type=Path, default=LOCALIZER_ONNX)
    ap.add_argument("--out", type=Path, required=True, help="checkpoint (.pt) to write")
    ap.add_argument("--tol-m", type=float, default=1e-2,
                    help="largest allowed torch-vs-ONNX difference, m")
    a = ap.parse_args(argv)
    if not a.onnx.is_file():
        ap.error(f"--onnx {a.onnx} does not exist")
    card = read_card(a.onnx)
    model, cfg = model_from_onnx(a.onnx, card)
    diff = parity_with_onnx(model, a.onnx)
    print(f"torch vs ONNX: max |diff| {diff:.3g} m")
    if not diff <= a.tol_m:
        print(f"error: recovered model differs from {a.onnx} by {diff:.3g} m > {a.tol_m} m")
        return 1
    a.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model_state": model.state_dict(), "config": cfg,
                "args": card.get("training", {}).get("stages", [{}])[-1].get("args", {}),
                "recovered_from_onnx": str(a.onnx), "parity_max_abs_m": diff}, a.out)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
