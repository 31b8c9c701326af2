"""A tiny-budget training run lowers the error, is deterministic for a seed, and the CLI
dispatcher errors clearly."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cuas.cli import main as cli_main
from models.dataset import SessionFeatures, WindowSampler
from models.features import FeatureConfig
from models.train_localizer import TrainArgs, evaluate_windows, load_checkpoint, train

POS = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
N_FEAT = 4 * 64  # feature set "mel", M = 4


def _flight(seed: int, seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A synthetic flight: truth times t (K,) s, positions (K, 3) m, and the positions at
    the centres of the 10 ms feature frames (frames, 3) m."""
    t = np.arange(0.0, seconds, 0.1)
    pos = np.stack([8 * np.sin(0.3 * t + seed), 6 * np.cos(0.2 * t), 10 + 3 * np.sin(0.1 * t)],
                   -1)
    tf = (np.arange(int(seconds * 100)) * 480 + 512) / 48000
    return t, pos, np.stack([np.interp(tf, t, pos[:, a]) for a in range(3)], -1)


def _session(seed: int, seconds: float = 30.0) -> SessionFeatures:
    """Synthetic features whose first three columns encode the drone's position."""
    rng = np.random.default_rng(seed)
    t, pos, p_f = _flight(seed, seconds)
    feats = rng.normal(size=(p_f.shape[0], N_FEAT)).astype(np.float32)
    feats[:, :3] = p_f + 0.3 * feats[:, :3]
    return SessionFeatures(name=f"syn{seed}", feats=feats, truth_t=t, truth_pos=pos, all_t=t,
                           all_pos=pos, fs=48000, scene={"drone": "synthetic", "seed": seed})


def _args(tmp: Path, **kw: object) -> TrainArgs:
    base = dict(stage=2, features="mel", steps=60, batch_size=16, lr=3e-3, warmup=5,
                val_every=30, val_stride=10, out_dir=str(tmp), threads=1, progress=False,
                d_model=16, n_layers=1, d_state=4, w_max=0.6)
    return TrainArgs(**(base | kw))  # type: ignore[arg-type]


def test_tiny_training_lowers_the_error_and_is_deterministic(tmp_path: Path) -> None:
    tr, va = [_session(0), _session(1)], [_session(7)]
    r1 = train(_args(tmp_path / "a"), tr, va, POS)
    # the constant predictor (mean training position) on the same validation windows
    sampler = WindowSampler(va, FeatureConfig())
    rows = sampler.fixed(0.5, 10)
    bt = sampler.assemble(rows, 0.5, 1.0)
    mean_pos = np.concatenate([s.truth_pos for s in tr]).mean(0)
    const_E = float(np.linalg.norm(bt.target.numpy() - mean_pos, axis=-1).mean())
    model, ck = load_checkpoint(r1.best_checkpoint)
    err, n = evaluate_windows(model, sampler, 0.5, 1.0, stride=10)
    assert n == len(rows)
    assert err < 0.6 * const_E, (err, const_E)
    assert r1.history[-1]["val_E"] <= r1.history[0]["val_E"] * 1.05
    r2 = train(_args(tmp_path / "b"), tr, va, POS)
    assert [h["val_E"] for h in r1.history] == [h["val_E"] for h in r2.history]
    assert ck["args"]["seed"] == 0 and ck["train_sessions"][0]["drone"] == "synthetic"


def test_bad_stage_is_rejected(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="stage"):
        train(_args(tmp_path, stage=3), [_session(0)], [_session(1)], POS)


def test_cli_train_localizer_bad_benchmark_is_one_line_error(capsys: pytest.CaptureFixture[str],
                                                             tmp_path: Path) -> None:
    rc = cli_main(["train", "localizer", "--stage", "1", "--train-benchmark", "nope",
                   "--out-dir", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "nope" in err and "Traceback" not in err


def _gcc_session(seed: int, seconds: float = 30.0) -> SessionFeatures:
    """Synthetic `gcc` features: each pair's GCC peaks at the lag of the drone's true
    direction (so the fixed direction layer finds it), and one far lag carries ln range."""
    from models.features import gcc_half_lags_for, mic_pairs

    K = gcc_half_lags_for(POS, 48000)
    L = 2 * K + 1
    pairs = mic_pairs(4)
    rng = np.random.default_rng(seed)
    t, pos, p_f = _flight(seed, seconds)
    n_frames = p_f.shape[0]
    u = p_f / np.linalg.norm(p_f, axis=1, keepdims=True)
    lags = np.arange(-K, K + 1)
    feats = 0.02 * rng.normal(size=(n_frames, len(pairs), L))
    for q, (i, j) in enumerate(pairs):
        lag = (u @ (POS[j] - POS[i])) * 48000 / 343.0  # (frames,) samples
        feats[:, q] += np.exp(-0.5 * ((lags[None] - lag[:, None]) / 1.5) ** 2)
    feats[:, 0, 0] = -0.3 * np.log(np.linalg.norm(p_f, axis=1))  # the range cue (never a peak)
    return SessionFeatures(name=f"gcc{seed}", feats=feats.reshape(n_frames, -1).astype(np.float32),
                           truth_t=t, truth_pos=pos, all_t=t, all_pos=pos, fs=48000,
                           scene={"drone": "synthetic", "seed": seed})


def test_tiny_training_of_the_direction_range_head(tmp_path: Path) -> None:
    from models.features import gcc_half_lags_for

    tr, va = [_gcc_session(0), _gcc_session(1)], [_gcc_session(7)]
    r = train(_args(tmp_path, features="gcc", head="direction+range"), tr, va, POS)
    model, ck = load_checkpoint(r.best_checkpoint)
    assert model.cfg.head == "direction+range" and ck["args"]["head"] == "direction+range"
    fcfg = FeatureConfig(feature_set="gcc", gcc_half_lags=gcc_half_lags_for(POS, 48000))
    sampler = WindowSampler(va, fcfg)
    rows = sampler.fixed(0.5, 10)
    bt = sampler.assemble(rows, 0.5, 1.0)
    mean_pos = np.concatenate([s.truth_pos for s in tr]).mean(0)
    const_E = float(np.linalg.norm(bt.target.numpy() - mean_pos, axis=-1).mean())
    err, _ = evaluate_windows(model, sampler, 0.5, 1.0, stride=10)
    assert err < 0.4 * const_E, (err, const_E)
    import torch

    with torch.no_grad():
        p = model.forward_features(bt.feats, bt.alpha, bt.n_valid).numpy()
    g = bt.target.numpy()
    cos = (p * g).sum(1) / np.linalg.norm(p, axis=1) / np.linalg.norm(g, axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 3.0  # the layer's direction
