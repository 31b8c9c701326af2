"""models.eval_generalization's figures: E, bearing error and sigma coverage on known
residuals."""

from __future__ import annotations

import numpy as np
import pytest

from models.eval_generalization import angle_deg, fit_sigma_scale, markdown, score


def test_angle_and_error_of_known_estimates() -> None:
    truth = np.array([[10.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    p = np.array([[10.0, 10.0 * np.tan(np.radians(2.0)), 0.0], [0.0, 7.0, 0.0]])
    np.testing.assert_allclose(angle_deg(p, truth, np.zeros(3)), [2.0, 0.0], atol=1e-9)
    s = score(p, truth, np.zeros(3))
    assert s["E_m"] == pytest.approx((10.0 * np.tan(np.radians(2.0)) + 2.0) / 2)
    assert s["bearing_median_deg"] == pytest.approx(1.0)
    assert "cov_dir_1sigma" not in s


def test_coverage_of_calibrated_and_too_narrow_sigmas() -> None:
    rng = np.random.default_rng(0)
    K = 20000
    r_true = rng.uniform(5, 20, K)
    u = rng.standard_normal((K, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    truth = r_true[:, None] * u
    su, sr = 0.02, 0.3
    # a tangent-plane error of std su per axis and a log-range error of std sr
    t1 = np.cross(u, [0.0, 0.0, 1.0])
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(u, t1)
    d = u + su * (rng.standard_normal(K)[:, None] * t1 + rng.standard_normal(K)[:, None] * t2)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = (r_true * np.exp(sr * rng.standard_normal(K)))[:, None] * d
    good = score(p, truth, np.zeros(3), np.tile([su, sr], (K, 1)))
    assert good["cov_dir_1sigma"] == pytest.approx(0.683, abs=0.02)
    assert good["cov_dir_2sigma"] == pytest.approx(0.954, abs=0.01)
    assert good["cov_logr_1sigma"] == pytest.approx(0.683, abs=0.02)
    assert good["cov_logr_2sigma"] == pytest.approx(0.954, abs=0.01)
    narrow = score(p, truth, np.zeros(3), np.tile([su / 3, sr / 3], (K, 1)))
    assert narrow["cov_dir_1sigma"] < 0.3 and narrow["cov_logr_1sigma"] < 0.3
    res = {"benchmark": "b", "stride": 1, "alpha": 1.0, "windows_s": [1.0],
           "methods": {"onnx m.onnx": {"W=1": good}}}
    assert "coverage of onnx m.onnx" in markdown(res)


def test_sigma_scale_fit_recovers_a_known_miscalibration() -> None:
    rng = np.random.default_rng(1)
    K = 20000
    su, sr = 0.02, 0.3
    theta = su * np.sqrt(rng.standard_normal(K) ** 2 + rng.standard_normal(K) ** 2)
    e = sr * rng.standard_normal(K)
    sig = np.tile([su / 3, sr * 2], (K, 1))  # direction 3x too narrow, range 2x too wide
    k_u, k_r = fit_sigma_scale(theta, e, sig)
    assert k_u == pytest.approx(3.0, rel=0.05)
    assert k_r == pytest.approx(0.5, rel=0.05)
