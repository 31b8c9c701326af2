"""`cuas export localizer`: torch checkpoint -> ONNX, parity check, model card.

The graph (the ONNX contract of docs/models.md): `audio` float32 [1, M, N] with N dynamic and
`alpha` float32 [1] -> `position` float32 [1, 3] (ENU m), and for a model with a sigma
head also `sigma_u` float32 [1] (rad) and `sigma_log_range` float32 [1]. The Mel (+GCC)
front-end, the feature standardisation and the output scaling are inside.
The selective scan is exported through torch's `scan` higher-order op, so it
becomes one ONNX `Scan` whose trip count follows N.

Parity: the exported graph is run by onnxruntime at W = 0.1, 0.23, 0.5, 1.0
and 2.0 s (an axis can silently freeze at the tracing length) and compared
with the torch model using the sequential reference scan; the export fails
if any position differs by more than `PARITY_TOL_M`.

Glossary: M microphones, N samples of a window.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from adapters.session import read_meta
from gcs_plugin.artifacts import LOCALIZER_ONNX, onnx_session, read_card, write_card
from gcs_plugin.loop.policy import W_MAX, W_MIN
from models.eval_localizer import evaluate_artifact
from models.export_range import add_arguments as add_range_arguments
from models.export_range import run as run_range
from models.localizer import MambaLocalizer, count_parameters
from models.train_localizer import load_checkpoint
from sim_harness.world.benchmarks import materialize_benchmark

PARITY_TOL_M = 1e-4
SIGMA_PARITY_RTOL = 1e-4
PARITY_WINDOWS = (0.1, 0.23, 0.5, 1.0, 2.0)
DEFAULT_OUT = LOCALIZER_ONNX
DEFAULT_CHECKPOINT = Path("runs/localizer_melgcc/stage2_best.pt")


SIGMA_OUTPUTS = ("sigma_u", "sigma_log_range")


class OnnxGraph(nn.Module):
    """The exported function: (audio (1, M, N), alpha (1,)) -> position (1, 3), and with a
    sigma head sigma_u (1,) rad and sigma_log_range (1,)."""

    def __init__(self, model: MambaLocalizer) -> None:
        super().__init__()
        self.model = model

    def forward(self, audio: torch.Tensor, alpha: torch.Tensor
                ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if self.model.sigma_net is None:
            return self.model(audio, alpha, scan_impl="hop")
        p, sig = self.model.forward_with_sigma(audio, alpha, scan_impl="hop")
        assert sig is not None
        return p, sig[:, 0], sig[:, 1]


def output_names(model: MambaLocalizer) -> list[str]:
    """The graph's output names (docs/models.md, ONNX contract)."""
    return ["position", *(SIGMA_OUTPUTS if model.sigma_net is not None else ())]


def export_onnx(model: MambaLocalizer, out: Path, w_max: float = W_MAX) -> Path:
    """Write `out` (.onnx) with a dynamic sample axis N."""
    model = model.eval()
    fs = model.cfg.features.fs
    M = model.cfg.n_mics
    out.parent.mkdir(parents=True, exist_ok=True)
    example = (torch.zeros(1, M, int(0.5 * fs)), torch.tensor([0.5]))
    n_dim = torch.export.Dim("N", min=model.cfg.features.n_fft,
                             max=int(math.ceil(w_max * fs)) * 2)
    torch.onnx.export(OnnxGraph(model), example, str(out), input_names=["audio", "alpha"],
                      output_names=output_names(model), dynamo=True,
                      dynamic_shapes={"audio": {2: n_dim}, "alpha": None}, optimize=True,
                      external_data=False)
    return out


def parity(model: MambaLocalizer, onnx_path: Path, windows: tuple[float, ...] = PARITY_WINDOWS,
           seed: int = 0) -> dict[str, float]:
    """Max |position_onnx - position_torch| (m) per window length, over alpha in {0, .5, 1};
    random audio at -40 dBFS plus a tone, so every frame differs. With a sigma head, also
    the max relative difference of the sigmas (keys `sigma W=...`)."""
    sess = onnx_session(onnx_path)
    rng = np.random.default_rng(seed)
    fs = model.cfg.features.fs
    M = model.cfg.n_mics
    out: dict[str, float] = {}
    for W in windows:
        N = int(math.floor(W * fs))
        t = np.arange(N) / fs
        x = (0.01 * rng.standard_normal((1, M, N))
             + 0.05 * np.sin(2 * np.pi * 180.0 * t)[None, None]).astype(np.float32)
        worst = 0.0
        worst_sig = 0.0
        names = output_names(model)
        for a in (0.0, 0.5, 1.0):
            al = np.array([a], dtype=np.float32)
            with torch.no_grad():
                ref_t, sig_t = model.forward_with_sigma(torch.from_numpy(x), torch.from_numpy(al),
                                                        scan_impl="ref")
            ref = ref_t.numpy()
            outs = sess.run(names, {"audio": x, "alpha": al})
            got = outs[0]
            if got.shape != (1, 3):
                raise RuntimeError(f"ONNX output shape {got.shape} != (1, 3) at W={W} s")
            worst = max(worst, float(np.abs(got - ref).max()))
            if sig_t is not None:
                for k in (0, 1):
                    want = float(sig_t[0, k])
                    worst_sig = max(worst_sig, abs(float(outs[1 + k][0]) - want) / want)
        out[f"W={W:g}"] = worst
        if model.sigma_net is not None:
            out[f"sigma W={W:g}"] = worst_sig
    return out


def git_commit() -> str:
    """`git rev-parse HEAD` of the working tree ("unknown" outside git)."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=Path(__file__).resolve().parent).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def build_card(model: MambaLocalizer, ck: dict[str, Any], onnx_path: Path,
               parity_m: dict[str, float], stage1: dict[str, Any] | None,
               mic_positions: list[list[float]] | None) -> dict[str, Any]:
    """The model card (JSON-ready). mic_positions: (M, 3) m of the training array."""
    fcfg = model.cfg.features
    fs = fcfg.fs
    args = ck.get("args", {})
    stages: list[dict[str, Any]] = []
    for name, c in (("stage I", stage1), ("stage II" if args.get("stage") == 2 else "stage I",
                                          ck)):
        if c is None:
            continue
        hist = c.get("history") or []
        wall_s = c.get("wall_s")
        completed = wall_s is not None
        if wall_s is None and hist:  # stopped before the end: time of its last validation
            wall_s = hist[-1].get("wall_s")
        stages.append({"stage": name, "args": c.get("args"), "best_step": c.get("step"),
                       "best_val_E_m": c.get("val_E"), "wall_s": wall_s,
                       "ran_to_completion": completed,
                       "last_validated_step": hist[-1].get("step") if hist else None,
                       "history": hist})
    wall = sum(float(s["wall_s"]) for s in stages if s.get("wall_s") is not None)
    return {
        "name": "mamba-localizer",
        "file": onnx_path.name,
        "size_bytes": onnx_path.stat().st_size,
        "inputs": {"audio": {"dtype": "float32", "shape": [1, model.cfg.n_mics, "N"],
                             "units": "digital full scale (1.0 = full scale)",
                             "N": f"dynamic, floor(W fs) for W in [{W_MIN}, {W_MAX}] s"},
                   "alpha": {"dtype": "float32", "shape": [1], "range": [0.0, 1.0]}},
        "outputs": {"position": {"dtype": "float32", "shape": [1, 3],
                                 "units": "m, ENU in the array frame"},
                    **({"sigma_u": {"dtype": "float32", "shape": [1],
                                    "units": "rad, 1-sigma direction error per tangent axis"},
                        "sigma_log_range": {"dtype": "float32", "shape": [1],
                                            "units": "1-sigma of ln(r_hat / r_true)"}}
                       if model.sigma_net is not None else {})},
        "fs": fs,
        "n_mics": model.cfg.n_mics,
        "W_min": W_MIN,
        "W_max": W_MAX,
        "frames": {"W_min": fcfg.n_frames(int(W_MIN * fs)),
                   "W_max": fcfg.n_frames(int(W_MAX * fs))},
        "feature_set": fcfg.feature_set,
        "features": fcfg.to_json_dict(),
        "mic_positions_m": mic_positions,
        "architecture": model.cfg.to_json_dict(),
        "n_params": count_parameters(model),
        "normalisation": {"pos_mean": model.pos_mean.tolist(),
                          "pos_scale": model.pos_scale.tolist()},
        "training": {"stages": stages, "wall_s_stages_I_II": wall,
                     "train_sessions": ck.get("train_sessions"),
                     "val_sessions": ck.get("val_sessions"),
                     "train_benchmark": args.get("train_benchmark"),
                     "val_benchmark": args.get("val_benchmark"),
                     "seed": args.get("seed")},
        "parity_max_abs_m": parity_m,
        "parity_tol_m": PARITY_TOL_M,
        "code_commit": git_commit(),
        "exported_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def _train_array(ck: dict[str, Any], cache_dir: Path) -> list[list[float]] | None:
    """Mic positions of the first training session found under cache_dir (older checkpoints
    do not record them)."""
    args = ck.get("args", {})
    for s in ck.get("train_sessions") or []:
        d = cache_dir / str(args.get("train_benchmark", "")) / str(s.get("session"))
        if d.is_dir():
            return [list(map(float, r)) for r in read_meta(d)["array"]["mic_positions"]]
    return None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", choices=("localizer", "range-calibration"),
                        help="localizer: checkpoint -> ONNX + card; range-calibration: fit "
                             "the range calibration on validation and append it to the ONNX "
                             "(models/export_range.py)")
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT,
                        help=f"stage II checkpoint (default {DEFAULT_CHECKPOINT})")
    parser.add_argument("--stage1-checkpoint", type=Path, default=None,
                        help="stage I checkpoint, for the card's training record "
                             "(default: stage1_best.pt beside --checkpoint)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help=f"ONNX path; the card goes beside it as .json (default {DEFAULT_OUT})")
    parser.add_argument("--eval-benchmark", default="rooftop-test",
                        help="held-out benchmark for the card's table ('' to skip)")
    parser.add_argument("--cache-dir", type=Path, default=Path("data_cache"),
                        help="where benchmark sessions are (simulated if missing)")
    parser.add_argument("--eval-stride", type=int, default=10,
                        help="evaluate every n-th truth row (default 10: 1 Hz)")
    parser.add_argument("--extra-eval", type=Path, default=None,
                        help="another artifact (.onnx) to evaluate on the same windows and "
                             "add to the card (e.g. the other feature set)")
    add_range_arguments(parser)


def run(args: argparse.Namespace) -> int:
    if args.target == "range-calibration":
        return run_range(args)
    if not args.checkpoint.is_file():
        raise FileNotFoundError(f"checkpoint {args.checkpoint} does not exist "
                                "(train with `cuas train localizer`)")
    if args.eval_stride < 1:
        raise ValueError(f"--eval-stride must be >= 1, got {args.eval_stride}")
    model, ck = load_checkpoint(args.checkpoint)
    s1_path = args.stage1_checkpoint or args.checkpoint.parent / "stage1_best.pt"
    stage1 = None
    if ck.get("args", {}).get("stage") == 2 and Path(s1_path).is_file():
        stage1 = torch.load(s1_path, map_location="cpu", weights_only=False)
    t0 = time.perf_counter()
    export_onnx(model, args.out)
    par = parity(model, args.out)
    worst = max(v for k, v in par.items() if not k.startswith("sigma"))
    worst_sig = max([v for k, v in par.items() if k.startswith("sigma")], default=0.0)
    if worst_sig > SIGMA_PARITY_RTOL:
        raise ValueError(f"sigma parity failed: onnxruntime vs torch differ by {worst_sig:.3e} "
                         f"(relative, > {SIGMA_PARITY_RTOL}): {par}")
    print(f"exported {args.out} ({args.out.stat().st_size / 1e6:.2f} MB) in "
          f"{time.perf_counter() - t0:.1f} s; parity max |dp| = {worst:.2e} m", file=sys.stderr)
    if worst > PARITY_TOL_M:
        raise ValueError(f"parity failed: onnxruntime vs torch differ by {worst:.3e} m "
                       f"(> {PARITY_TOL_M} m): {par}")
    mic_positions = ck.get("mic_positions") or _train_array(ck, args.cache_dir)
    card = build_card(model, ck, args.out, par, stage1, mic_positions)
    card_file = write_card(args.out, card)
    if args.eval_benchmark:
        dirs = [Path(p) for p in materialize_benchmark(args.eval_benchmark, args.cache_dir)]
        tab = evaluate_artifact(args.out, dirs, stride=args.eval_stride)
        card["evaluation"] = {"benchmark": args.eval_benchmark, "stride": args.eval_stride,
                              card["feature_set"]: tab.to_json_dict()}
        print(tab.markdown(f"{args.eval_benchmark}, features {card['feature_set']}"))
        if args.extra_eval is not None:
            other = read_card(args.extra_eval)
            tab2 = evaluate_artifact(args.extra_eval, dirs, stride=args.eval_stride)
            card["evaluation"][f"{other['feature_set']} ({args.extra_eval})"] = \
                tab2.to_json_dict()
            print(tab2.markdown(f"{args.eval_benchmark}, features {other['feature_set']}"))
        write_card(args.out, card)
    print(f"card: {card_file}")
    return 0

