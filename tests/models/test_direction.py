"""The fixed GCC-PHAT direction layer and the localizer's "direction+range" head."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.direction import GccDirection
from models.features import FeatureConfig, FrontEnd, gcc_half_lags_for
from models.localizer import LocalizerConfig, MambaLocalizer

FS = 48000
POS = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
K = gcc_half_lags_for(POS, FS)


def plane_wave(u: np.ndarray, n: int, seed: int = 0, snr_db: float = 20.0) -> np.ndarray:
    """(1, M, n) float32: white noise arriving from unit vector u (far field), plus
    independent sensor noise snr_db below it."""
    rng = np.random.default_rng(seed)
    src = rng.standard_normal(n + 4000)
    X = np.fft.rfft(src)
    f = np.fft.rfftfreq(src.size, 1.0 / FS)
    chans = []
    for m in POS:
        delay = -(m @ u) / 343.0  # a mic nearer the source hears it earlier
        x = np.fft.irfft(X * np.exp(-2j * np.pi * f * delay), n=src.size)[2000:2000 + n]
        chans.append(x + 10 ** (-snr_db / 20) * rng.standard_normal(n))
    return (0.05 * np.array(chans, dtype=np.float32))[None]


def unit(az_deg: float, el_deg: float) -> np.ndarray:
    a, e = np.radians(az_deg), np.radians(el_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


@pytest.mark.parametrize("az,el", [(0.0, 30.0), (123.0, 10.0), (-70.0, 65.0), (200.0, -20.0)])
def test_recovers_the_direction_of_a_plane_wave(az: float, el: float) -> None:
    fe = FrontEnd(FeatureConfig(feature_set="gcc", gcc_half_lags=K), 4)
    layer = GccDirection(POS, K, FS)
    u0 = unit(az, el)
    with torch.no_grad():
        u = layer(fe(torch.from_numpy(plane_wave(u0, 24000))))[0].numpy()
    assert np.linalg.norm(u) == pytest.approx(1.0, abs=1e-5)
    ang = np.degrees(np.arccos(np.clip(u @ u0, -1.0, 1.0)))
    assert ang < 0.5, (az, el, u, ang)  # below the horizon too: the rig is not planar


def test_masked_frames_do_not_count() -> None:
    fe = FrontEnd(FeatureConfig(feature_set="gcc", gcc_half_lags=K), 4)
    layer = GccDirection(POS, K, FS)
    with torch.no_grad():
        f = fe(torch.from_numpy(plane_wave(unit(40.0, 20.0), 9600)))
        junk = fe(torch.from_numpy(plane_wave(unit(-140.0, 50.0), 9600, seed=1)))
        both = torch.cat([f, junk], dim=1)
        u_short = layer(f)
        u_masked = layer(both, n_valid=torch.tensor([f.shape[1]]))
    torch.testing.assert_close(u_masked, u_short)


def test_rejects_a_planar_array_and_wrong_feature_width() -> None:
    flat = POS.copy()
    flat[:, 2] = 0.0
    with pytest.raises(ValueError, match="span 3D"):
        GccDirection(flat, K, FS)
    layer = GccDirection(POS, K, FS)
    with pytest.raises(ValueError, match="GCC features per frame"):
        layer.peak_lags(torch.zeros(1, 8, 100))


def _range_head_model() -> MambaLocalizer:
    cfg = LocalizerConfig(n_mics=4, features=FeatureConfig(feature_set="gcc", gcc_half_lags=K),
                          d_model=16, d_state=4, mlp_hidden=32, head="direction+range",
                          mic_positions=tuple(map(tuple, POS.tolist())))
    torch.manual_seed(0)
    m = MambaLocalizer(cfg).eval()
    nf = m.frontend.n_features
    m.set_normalisation(np.zeros(nf), np.ones(nf), np.zeros(3), np.ones(3),
                        range_log_stats=(np.log(12.0), 0.5))
    return m


def test_range_head_puts_the_range_on_the_layers_direction() -> None:
    m = _range_head_model()
    with torch.no_grad():
        for p in m.head[-1].parameters():
            p.zero_()  # the network's output 0 -> range exp(range_log_mean)
        u0 = unit(75.0, 35.0)
        p = m(torch.from_numpy(plane_wave(u0, 11040)), torch.tensor([1.0]))[0].numpy()
    assert np.linalg.norm(p) == pytest.approx(12.0, rel=1e-5)
    assert np.degrees(np.arccos(p @ u0 / 12.0)) < 0.5


def test_range_head_config_errors() -> None:
    gcc = FeatureConfig(feature_set="gcc", gcc_half_lags=K)
    with pytest.raises(ValueError, match="GCC features"):
        LocalizerConfig(n_mics=4, features=FeatureConfig(feature_set="mel"),
                        head="direction+range", mic_positions=tuple(map(tuple, POS.tolist())))
    with pytest.raises(ValueError, match="mic_positions"):
        LocalizerConfig(n_mics=4, features=gcc, head="direction+range")
    with pytest.raises(ValueError, match="head must be"):
        LocalizerConfig(n_mics=4, features=gcc, head="range")
    m = _range_head_model()
    with pytest.raises(ValueError, match="range_log_stats"):
        m.set_normalisation(np.zeros(m.frontend.n_features), np.ones(m.frontend.n_features),
                            np.zeros(3), np.ones(3))


def test_config_round_trips_through_json() -> None:
    cfg = _range_head_model().cfg
    back = LocalizerConfig.from_json_dict(cfg.to_json_dict())
    assert back == cfg


def test_range_head_exports_with_parity_and_a_dynamic_axis(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import onnxruntime as ort

    from models.export import PARITY_TOL_M, export_onnx, parity

    m = _range_head_model()
    path = export_onnx(m, tmp_path / "dr.onnx")
    assert max(parity(m, path).values()) < PARITY_TOL_M
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    u0 = unit(-30.0, 25.0)
    for n in (4800, 11041, 48000):
        x = plane_wave(u0, n, seed=n)
        got = sess.run(None, {"audio": x, "alpha": np.array([0.7], np.float32)})[0]
        with torch.no_grad():
            ref = m(torch.from_numpy(x), torch.tensor([0.7])).numpy()
        np.testing.assert_allclose(got, ref, atol=PARITY_TOL_M)
        assert np.degrees(np.arccos(got[0] @ u0 / np.linalg.norm(got[0]))) < 1.0
