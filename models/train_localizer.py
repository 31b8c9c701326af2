"""`cuas train localizer`: stages I and II of the Mamba localizer (paper Sec. III-E).

Stage I: W = W_max, alpha = 1. Stage II: W ~ U(W_min, W_max), alpha ~ U(0, 1),
one draw per window. Both minimise the mean Euclidean error (1/b) sum ||p - p_gt||;
with `sigma_head` the sigma head's Gaussian negative log-likelihood of the detached
direction and log-range residuals is added (`models.localizer.sigma_nll`; it trains only
the sigma head, so the position path sees the same loss as without it).
Windows are centred on truth times of the training benchmark; the checkpoint
kept is the one with the lowest error on the validation benchmark (never the
test benchmark). Deterministic for a seed on a fixed thread count.

Glossary: b windows per batch, l frames, f features per frame.
"""

from __future__ import annotations

import json
import math
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from adapters.session import read_session
from gcs_plugin.loop.policy import W_MAX, W_MIN
from models.dataset import (
    SessionFeatures,
    WindowSampler,
    feature_stats,
    load_sessions,
    position_stats,
    range_log_stats,
)
from models.features import FeatureConfig, FrontEnd, gcc_half_lags_for
from models.localizer import LocalizerConfig, MambaLocalizer, count_parameters, sigma_nll
from sim_harness.world.benchmarks import materialize_benchmark


@dataclass(frozen=True)
class TrainArgs:
    """Arguments of one training stage (cleanrl style: everything in one place)."""

    stage: int = 1
    """1: W = W_max, alpha = 1; 2: W ~ U(W_min, W_max), alpha ~ U(0, 1)."""
    seed: int = 0
    """seeds torch, numpy and Python; with a fixed thread count the run is deterministic."""
    features: str = "mel+gcc"
    """feature set: "mel" (the paper), "mel+gcc" (log-Mel + per-pair GCC-PHAT) or "gcc"
    (GCC-PHAT only, level-free)."""
    head: str = "position"
    """output head: "position" (the network gives p) or "direction+range" (the direction from
    the fixed GCC-PHAT layer of models.direction, the network gives the range; GCC features)."""
    sigma_head: bool = False
    """also learn sigma_u and sigma_log_range (heteroscedastic, Gaussian NLL of the residuals;
    head direction+range only); exported as the graph's outputs sigma_u, sigma_log_range."""
    train_benchmark: str = "rooftop-train"
    """benchmark whose sessions are fitted."""
    val_benchmark: str = "rooftop-val"
    """benchmark used to pick the checkpoint (model selection only)."""
    cache_dir: str = "data_cache"
    """where the benchmarks' sessions are materialised (simulated if missing)."""
    quick: bool = False
    """materialise the benchmarks' quick (short) variants."""
    steps: int = 1500
    """optimiser steps of this stage."""
    batch_size: int = 32
    """windows per step."""
    lr: float = 2e-3
    """peak AdamW learning rate (linear warm-up then cosine decay to 5 %)."""
    warmup: int = 50
    """warm-up steps."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """gradient-norm clip."""
    gain_aug_db: float = 0.0
    """half-width (dB) of a uniform random gain per training window, applied to its log-Mel
    features (the same as scaling its audio; GCC-PHAT is gain-free), so that range cannot be
    read from the absolute level alone (drones differ in source level); 0: off."""
    w_min: float = W_MIN
    """shortest window, s (stage II)."""
    w_max: float = W_MAX
    """longest window, s (stage I uses only this)."""
    val_every: int = 250
    """steps between validations (and checkpoints)."""
    val_stride: int = 5
    """use every val_stride-th truth row of the validation sessions."""
    init_checkpoint: str = ""
    """checkpoint to start from (stage II: the stage I best); empty: from scratch."""
    out_dir: str = "runs/localizer"
    """where checkpoints and the history go."""
    threads: int = 2
    """torch intra-op threads."""
    d_model: int = 32
    """token width."""
    n_layers: int = 2
    """Mamba blocks."""
    d_state: int = 8
    """SSM state size."""
    dropout: float = 0.1
    """dropout on the blocks' outputs."""
    progress: bool = True
    """tqdm progress bars on stderr."""


@dataclass
class TrainResult:
    """What a stage produced."""

    best_checkpoint: Path
    best_val_err_m: float
    history: list[dict[str, float]] = field(default_factory=list)
    wall_s: float = 0.0
    train_sessions: list[SessionFeatures] = field(default_factory=list, repr=False)
    val_sessions: list[SessionFeatures] = field(default_factory=list, repr=False)
    mic_positions: np.ndarray | None = field(default=None, repr=False)


def set_determinism(seed: int, threads: int) -> None:
    """Seed every generator and fix the thread count."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True, warn_only=True)


def build_model(args: TrainArgs, mic_positions: np.ndarray, fs: int) -> MambaLocalizer:
    """A fresh model for the array (the GCC lag crop follows its largest mic distance)."""
    K = gcc_half_lags_for(mic_positions, fs) if "gcc" in args.features else 0
    fcfg = FeatureConfig(feature_set=args.features, fs=fs, gcc_half_lags=K)
    mics = (tuple(tuple(float(x) for x in row) for row in np.asarray(mic_positions))
            if args.head == "direction+range" else ())
    cfg = LocalizerConfig(n_mics=int(mic_positions.shape[0]), features=fcfg,
                          d_model=args.d_model, n_layers=args.n_layers, d_state=args.d_state,
                          dropout=args.dropout, head=args.head, mic_positions=mics,
                          sigma_head=args.sigma_head)
    return MambaLocalizer(cfg)


def save_checkpoint(path: Path, model: MambaLocalizer, extra: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model_state": model.state_dict(), "config": model.cfg.to_json_dict(),
                **extra}, path)


def load_checkpoint(path: str | Path) -> tuple[MambaLocalizer, dict[str, Any]]:
    """(model in eval mode, the checkpoint dict). FileNotFoundError naming the path."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {p} does not exist")
    ck = torch.load(p, map_location="cpu", weights_only=False)
    model = MambaLocalizer(LocalizerConfig.from_json_dict(ck["config"]))
    model.load_state_dict(ck["model_state"])
    return model.eval(), ck


def evaluate_windows(model: MambaLocalizer, sampler: WindowSampler, W: float, alpha: float,
                     stride: int = 1, batch_size: int = 64) -> tuple[float, int]:
    """Mean Euclidean error (m) and window count over truth rows at fixed W and alpha."""
    rows = sampler.fixed(W, stride)
    if not rows:
        raise ValueError(f"no validation window of {W} s fits inside the sessions")
    model.eval()
    errs = []
    with torch.no_grad():
        for i in range(0, len(rows), batch_size):
            bt = sampler.assemble(rows[i:i + batch_size], W, alpha)
            p = model.forward_features(bt.feats, bt.alpha, bt.n_valid)
            errs.append(torch.linalg.norm(p - bt.target, dim=-1).numpy())
    return float(np.concatenate(errs).mean()), len(rows)


def _val_grid(stage: int, w_max: float) -> list[tuple[float, float]]:
    if stage == 1:
        return [(w_max, 1.0)]
    return [(0.23, 1.0), (0.5, 0.5), (1.0, 1.0), (2.0, 0.5)]


def _lr_at(step: int, args: TrainArgs) -> float:
    if step < args.warmup:
        return args.lr * (step + 1) / args.warmup
    frac = (step - args.warmup) / max(1, args.steps - args.warmup)
    return args.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))


def materialize(name: str, cache_dir: str, quick: bool) -> list[Path]:
    """Session directories of a benchmark (simulating the missing ones)."""
    return [Path(p) for p in materialize_benchmark(name, Path(cache_dir), quick=quick)]


def session_summary(sessions: list[SessionFeatures]) -> list[dict[str, Any]]:
    """What the card records about the data: name, scene keys, duration, rows."""
    out = []
    for s in sessions:
        scene = {k: v for k, v in s.scene.items() if isinstance(v, str | int | float | bool)}
        out.append({"session": s.name, "frames": int(s.feats.shape[0]),
                    "truth_rows_present": int(len(s.truth_t)), **scene})
    return out


def train(args: TrainArgs, train_sessions: list[SessionFeatures] | None = None,
          val_sessions: list[SessionFeatures] | None = None,
          mic_positions: np.ndarray | None = None) -> TrainResult:
    """Run one stage. Sessions may be passed in (tests); otherwise the benchmarks are
    materialised and read. Returns the best checkpoint (lowest validation E)."""
    if args.stage not in (1, 2):
        raise ValueError(f"stage must be 1 or 2, got {args.stage}")
    if not 0 < args.w_min < args.w_max:
        raise ValueError(f"need 0 < w_min < w_max, got {args.w_min}, {args.w_max}")
    t_start = time.perf_counter()
    set_determinism(args.seed, args.threads)
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.init_checkpoint:
        model, _ = load_checkpoint(args.init_checkpoint)
        if model.cfg.features.feature_set != args.features:
            raise ValueError(f"--init checkpoint has features "
                             f"{model.cfg.features.feature_set!r}, not {args.features!r}")
        if model.cfg.head != args.head:
            raise ValueError(f"--init checkpoint has head {model.cfg.head!r}, not {args.head!r}")
        if model.cfg.sigma_head != args.sigma_head:
            raise ValueError(f"--init checkpoint has sigma_head {model.cfg.sigma_head}, not "
                             f"{args.sigma_head}")
    if train_sessions is None or val_sessions is None:
        train_dirs = materialize(args.train_benchmark, args.cache_dir, args.quick)
        val_dirs = materialize(args.val_benchmark, args.cache_dir, args.quick)
        if not train_dirs or not val_dirs:
            raise ValueError(f"benchmarks {args.train_benchmark!r}/{args.val_benchmark!r} "
                             "have no sessions")
        s0 = read_session(train_dirs[0])
        mic_positions = np.asarray(s0.geometry.mic_positions)
        fs = s0.fs
    else:
        if mic_positions is None:
            raise ValueError("train(): pass mic_positions along with in-memory sessions")
        fs = train_sessions[0].fs
        train_dirs, val_dirs = [], []
    if not args.init_checkpoint:
        model = build_model(args, mic_positions, fs)
    front = FrontEnd(model.cfg.features, model.cfg.n_mics)
    if train_sessions is None or val_sessions is None:
        train_sessions = load_sessions(train_dirs, front, args.progress)
        val_sessions = load_sessions(val_dirs, front, args.progress)
    if not args.init_checkpoint:
        fm, fsd = feature_stats(train_sessions)
        pm, ps = position_stats(train_sessions)
        rls = (range_log_stats(train_sessions, np.asarray(mic_positions).mean(axis=0))
               if args.head == "direction+range" else None)
        model.set_normalisation(fm, fsd, pm, ps, rls)
    tr = WindowSampler(train_sessions, model.cfg.features)
    va = WindowSampler(val_sessions, model.cfg.features)
    rng = np.random.default_rng(args.seed)
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    history: list[dict[str, float]] = []
    best_E = float("inf")
    best_path = out_dir / f"stage{args.stage}_best.pt"
    meta = {"args": asdict(args), "n_params": count_parameters(model),
            "mic_positions": np.asarray(mic_positions).tolist(),
            "train_sessions": session_summary(train_sessions),
            "val_sessions": session_summary(val_sessions)}
    bar = tqdm(range(args.steps), desc=f"stage {args.stage}", disable=not args.progress)
    run_loss = float("nan")
    for step in bar:
        model.train()
        if args.stage == 1:
            W = np.full(args.batch_size, args.w_max)
            alpha = np.ones(args.batch_size, dtype=np.float32)
        else:
            W = rng.uniform(args.w_min, args.w_max, args.batch_size)
            alpha = rng.uniform(0.0, 1.0, args.batch_size).astype(np.float32)
        bt = tr.batch(rng, args.batch_size, W, alpha)
        if args.gain_aug_db > 0 and "mel" in args.features:
            n_mel = model.cfg.n_mics * model.cfg.features.n_mels
            gain_db = rng.uniform(-args.gain_aug_db, args.gain_aug_db, args.batch_size)
            bt.feats[:, :, :n_mel] += torch.from_numpy(
                (gain_db * math.log(10.0) / 10.0).astype(np.float32))[:, None, None]
        for g in opt.param_groups:
            g["lr"] = _lr_at(step, args)
        p, sig = model.forward_features_with_sigma(bt.feats, bt.alpha, bt.n_valid)
        err = torch.linalg.norm(p - bt.target, dim=-1).mean()
        loss = err
        if sig is not None and model.direction is not None:
            nll_u, nll_r = sigma_nll(p, sig, bt.target, model.direction.centre)
            loss = err + nll_u + nll_r
        opt.zero_grad(set_to_none=True)
        loss.backward()
        # the sigma head is clipped on its own: its NLL gradients must not scale the rest's
        sig_ids = ({id(q) for q in model.sigma_net.parameters()}
                   if model.sigma_net is not None else set())
        torch.nn.utils.clip_grad_norm_([q for q in model.parameters() if id(q) not in sig_ids],
                                       args.grad_clip)
        if model.sigma_net is not None:
            torch.nn.utils.clip_grad_norm_(model.sigma_net.parameters(), args.grad_clip)
        opt.step()
        lv = float(err.detach())  # the position error (the NLL is not in the EMA)
        run_loss = lv if run_loss != run_loss else 0.95 * run_loss + 0.05 * lv
        bar.set_postfix(loss=f"{run_loss:.3f}")
        if (step + 1) % args.val_every == 0 or step + 1 == args.steps:
            vals = {f"val_E_W{W_}_a{a_}": evaluate_windows(model, va, W_, a_, args.val_stride)[0]
                    for W_, a_ in _val_grid(args.stage, args.w_max)}
            vE = float(np.mean(list(vals.values())))
            rec = {"step": step + 1, "train_loss_ema": run_loss, "val_E": vE, **vals,
                   "wall_s": time.perf_counter() - t_start}
            history.append(rec)
            tqdm.write(json.dumps(rec))
            if vE < best_E:
                best_E = vE
                save_checkpoint(best_path, model, meta | {"history": history, "step": step + 1,
                                                          "val_E": vE})
    wall = time.perf_counter() - t_start
    save_checkpoint(out_dir / f"stage{args.stage}_last.pt", model,
                    meta | {"history": history, "step": args.steps})
    ck = torch.load(best_path, map_location="cpu", weights_only=False)
    ck["wall_s"] = wall
    ck["history"] = history
    torch.save(ck, best_path)
    (out_dir / f"stage{args.stage}_history.json").write_text(json.dumps(
        {"args": asdict(args), "history": history, "wall_s": wall, "best_val_err_m": best_E},
        indent=2))
    return TrainResult(best_checkpoint=best_path, best_val_err_m=best_E, history=history,
                       wall_s=wall, train_sessions=train_sessions, val_sessions=val_sessions,
                       mic_positions=mic_positions)
