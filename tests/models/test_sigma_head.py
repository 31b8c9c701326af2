"""The learned sigma: a tiny direction+range model with a sigma head, trained a few steps by
the NLL, exported by `cuas export localizer`, read by OnnxLocalizer and used by the
uncertainty model; the NLL's minimum sits at the residual's size."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from adapters.types import ArrayGeometry
from cuas.cli import main as cli_main
from gcs_plugin.acoustic.onnx_localizer import OnnxLocalizer
from gcs_plugin.acoustic.uncertainty import (
    LearnedSigmaModel,
    UncertaintyModel,
    load_uncertainty,
    uncertainty_for,
)
from gcs_plugin.artifacts import read_card
from models.dataset import SessionFeatures
from models.export import SIGMA_OUTPUTS, parity
from models.features import FrontEnd
from models.localizer import sigma_nll
from models.train_localizer import TrainArgs, build_model, load_checkpoint, save_checkpoint, train

POS = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
FS = 48000
C = 343.0


def _plane_wave_session(front: FrontEnd, u: np.ndarray, r: float, seconds: float,
                        seed: int) -> SessionFeatures:
    """A static source at r u (far field): white noise delayed per mic, plus a little noise."""
    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    s = rng.standard_normal(n + 200)
    delays = -(POS @ u) / C * FS  # samples, t_m = -m.u / c
    t = np.arange(n)
    audio = np.stack([np.interp(t + 100 - d, np.arange(n + 200), s) for d in delays])
    audio = (0.05 * audio / r + 0.002 * rng.standard_normal(audio.shape)).astype(np.float32)
    from models.dataset import session_features

    feats = session_features(front, audio)
    tt = np.arange(0.0, seconds, 0.1)
    pos = np.repeat((r * u)[None], tt.size, axis=0)
    return SessionFeatures(name=f"pw{seed}", feats=feats, truth_t=tt, truth_pos=pos,
                           all_t=tt, all_pos=pos, fs=FS, scene={})


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(stage II checkpoint, exported .onnx) of a tiny sigma-head model."""
    tmp = tmp_path_factory.mktemp("sigma")
    args = TrainArgs(stage=2, features="gcc", head="direction+range", sigma_head=True,
                     d_model=8, n_layers=1, d_state=4, steps=10, batch_size=8, val_every=10,
                     warmup=5, w_min=0.1, w_max=0.3, threads=1, progress=False,
                     out_dir=str(tmp / "run"))
    front = FrontEnd(build_model(args, POS, FS).cfg.features, 4)
    dirs = [np.array([1.0, 0.2, 0.3]), np.array([-0.5, 1.0, 0.4]), np.array([0.2, -1.0, 0.6])]
    sess = [_plane_wave_session(front, d / np.linalg.norm(d), 8.0 + 3 * i, 2.6, i)
            for i, d in enumerate(dirs)]
    res = train(args, sess, sess[:1], POS)
    out = tmp / "art" / "localizer_dr.onnx"
    rc = cli_main(["export", "localizer", "--checkpoint", str(res.best_checkpoint), "--out",
                   str(out), "--eval-benchmark", ""])
    assert rc == 0
    return res.best_checkpoint, out


def test_graph_has_the_documented_outputs_and_parity(trained: tuple[Path, Path]) -> None:
    ck, path = trained
    g = onnx.load(str(path))
    assert [o.name for o in g.graph.output] == ["position", *SIGMA_OUTPUTS]
    card = read_card(path)
    assert set(card["outputs"]) == {"position", "sigma_u", "sigma_log_range"}
    model, _ = load_checkpoint(ck)
    par = parity(model, path)
    assert max(v for k, v in par.items() if not k.startswith("sigma")) < 1e-4
    assert max(v for k, v in par.items() if k.startswith("sigma")) < 1e-4


def test_onnx_localizer_reads_the_sigmas_and_uncertainty_uses_them(
        trained: tuple[Path, Path]) -> None:
    _, path = trained
    geo = ArrayGeometry(mic_positions=POS, fs=FS, array_id="rig")
    loc = OnnxLocalizer(path, geo)
    assert loc.has_sigma and loc.last_sigma is None
    rng = np.random.default_rng(5)
    win = (0.01 * rng.standard_normal((4, int(0.23 * FS)))).astype(np.float32)
    p, sig = loc.localize_with_sigma(win, 1.0)
    assert p.shape == (3,) and sig is not None
    su, sr = sig
    assert 1e-3 <= su <= 0.6 and 0.02 <= sr <= 3.0
    model = uncertainty_for(loc, "onnx")
    assert isinstance(model, LearnedSigmaModel)
    assert model.sigma_u(0.5, 0.5, 0.23, 0.3) == pytest.approx(su)
    assert model.sigma_log_range(0.5, 0.5, 0.23, 0.3) == pytest.approx(sr)
    # another window gives other sigmas, and the model follows the localizer
    win2 = (0.3 * rng.standard_normal((4, int(1.0 * FS)))).astype(np.float32)
    loc.localize(win2, 0.0)
    assert loc.last_sigma is not None and loc.last_sigma != sig
    assert model.sigma_u(0.5, 0.5, 1.0, 0.3) == pytest.approx(loc.last_sigma[0])


def test_the_cards_sigma_calibration_scales_the_graphs_sigmas(
        trained: tuple[Path, Path], tmp_path: Path) -> None:
    _, path = trained
    geo = ArrayGeometry(mic_positions=POS, fs=FS, array_id="rig")
    win = (0.01 * np.random.default_rng(2).standard_normal((4, int(0.5 * FS)))).astype(
        np.float32)
    raw = OnnxLocalizer(path, geo).localize_with_sigma(win, 1.0)[1]
    copy = tmp_path / "m.onnx"
    shutil.copy(path, copy)
    card = json.loads(path.with_suffix(".json").read_text())
    card["sigma_calibration"] = {"scale_u": 2.0, "scale_log_range": 0.5}
    copy.with_suffix(".json").write_text(json.dumps(card))
    got = OnnxLocalizer(copy, geo).localize_with_sigma(win, 1.0)[1]
    assert raw is not None and got is not None
    assert got[0] == pytest.approx(2.0 * raw[0]) and got[1] == pytest.approx(0.5 * raw[1])


def test_without_sigma_outputs_the_card_model_is_used() -> None:
    class NoSigma:
        has_sigma = False
        last_sigma = None

    base = load_uncertainty("onnx")
    got = uncertainty_for(NoSigma(), "onnx")
    assert not isinstance(got, LearnedSigmaModel)
    assert got == base
    # a sigma-capable localizer that has not localized yet answers with the card model
    class Fresh:
        has_sigma = True
        last_sigma = None

    fresh = uncertainty_for(Fresh(), "onnx")
    assert isinstance(fresh, UncertaintyModel)
    assert fresh.sigma_u(0.5, 0.5, 0.5, 0.2) == pytest.approx(base.sigma_u(0.5, 0.5, 0.5, 0.2))


def test_nll_minimum_is_at_the_residual_size() -> None:
    centre = torch.zeros(3)
    target = torch.tensor([[10.0, 0.0, 0.0]])
    theta = 0.05
    p = torch.tensor([[12.0 * math.cos(theta), 12.0 * math.sin(theta), 0.0]])
    grid = np.linspace(0.01, 0.2, 400)
    nll_u = [float(sigma_nll(p, torch.tensor([[s, 0.3]]), target, centre)[0]) for s in grid]
    # 2-dof isotropic: theta^2 / (2 s^2) + 2 ln s is least at s = theta / sqrt(2)
    assert grid[int(np.argmin(nll_u))] == pytest.approx(theta / math.sqrt(2), abs=1e-3)
    grid_r = np.linspace(0.02, 1.0, 500)
    nll_r = [float(sigma_nll(p, torch.tensor([[0.05, s]]), target, centre)[1]) for s in grid_r]
    assert grid_r[int(np.argmin(nll_r))] == pytest.approx(math.log(1.2), abs=2e-3)


def test_sigma_head_does_not_change_the_position_path() -> None:
    """Gradients of the NLL reach only the sigma head."""
    torch.manual_seed(0)
    args = TrainArgs(features="gcc", head="direction+range", sigma_head=True, d_model=8,
                     n_layers=1, d_state=4)
    m = build_model(args, POS, FS)
    m.set_normalisation(np.zeros(m.frontend.n_features), np.ones(m.frontend.n_features),
                        np.zeros(3), np.ones(3), (2.3, 0.4))
    feats = m.frontend(torch.randn(2, 4, 9600) * 0.01)
    p, sig = m.forward_features_with_sigma(feats, torch.tensor([1.0, 0.5]))
    assert sig is not None
    assert m.direction is not None and m.sigma_net is not None
    target = torch.tensor([[5.0, 1.0, 2.0], [-3.0, 4.0, 1.0]])
    nu, nr = sigma_nll(p, sig, target, m.direction.centre)
    (nu + nr).backward()
    sig_ids = {id(q) for q in m.sigma_net.parameters()}
    for q in m.parameters():
        if id(q) not in sig_ids:
            assert q.grad is None or float(q.grad.abs().max()) == 0.0
    assert any(float(q.grad.abs().max()) > 0 for q in m.sigma_net.parameters())


def test_checkpoint_round_trip_keeps_the_sigma_head(tmp_path: Path) -> None:
    args = TrainArgs(features="gcc", head="direction+range", sigma_head=True, d_model=8,
                     n_layers=1, d_state=4)
    m = build_model(args, POS, FS)
    save_checkpoint(tmp_path / "c.pt", m, {})
    m2, _ = load_checkpoint(tmp_path / "c.pt")
    assert m2.cfg.sigma_head and m2.sigma_net is not None
