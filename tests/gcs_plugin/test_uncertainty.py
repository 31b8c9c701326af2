"""UncertaintyModel, its card, the coverage conventions, and the fit of models.fit_uncertainty."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from gcs_plugin.acoustic.registry import LOCALIZER_NAMES
from gcs_plugin.acoustic.uncertainty import (
    FALLBACK_SIGMA_LOG_RANGE,
    FALLBACK_SIGMA_U_RAD,
    UncertaintyModel,
    direction_coverage,
    features,
    load_uncertainty,
    range_coverage,
    read_uncertainty_card,
    write_uncertainty_card,
)
from gcs_plugin.artifacts import UNCERTAINTY_JSON
from models.fit_uncertainty import fit_log_sigma, fit_trimmed

ALL = ("1", "Q", "C_clo", "ln_W", "sin_el")
TRUE_U = np.array([-4.0, -2.0, 0.5, -0.5, -1.0])


def rayleigh_sample(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(X (n, 5), theta (n,)): angles of isotropic 2-D errors whose sigma follows TRUE_U."""
    X = features(rng.uniform(0.2, 0.9, n), rng.uniform(0.7, 1.0, n),
                 rng.choice([0.23, 0.5, 1.0], n), rng.uniform(0.2, 1.0, n), ALL)
    sigma = np.exp(X @ TRUE_U)
    theta = sigma * np.linalg.norm(rng.standard_normal((n, 2)), axis=1)
    return X, theta


def test_the_fit_recovers_known_coefficients_and_covers_68_and_95_percent() -> None:
    rng = np.random.default_rng(0)
    X, theta = rayleigh_sample(rng, 20000)
    b = fit_log_sigma(X, theta, dof=2)
    np.testing.assert_allclose(b, TRUE_U, atol=0.1)
    c1, c2 = direction_coverage(theta, np.exp(X @ b))
    assert abs(c1 - 0.6827) < 0.01 and abs(c2 - 0.9545) < 0.01


def test_the_trimmed_fit_ignores_outliers_and_reports_their_fraction() -> None:
    rng = np.random.default_rng(1)
    X, theta = rayleigh_sample(rng, 20000)
    bad = rng.random(len(theta)) < 0.1
    theta = np.where(bad, rng.uniform(0.2, 0.7, len(theta)), theta)  # 10-40 deg off
    plain = fit_log_sigma(X, theta, dof=2)
    b, out = fit_trimmed(X, theta, dof=2)
    assert abs(b[0] - TRUE_U[0]) < 0.15 < abs(plain[0] - TRUE_U[0])
    assert 0.08 < out < 0.12


def test_range_fit_and_coverage_are_one_dimensional() -> None:
    rng = np.random.default_rng(2)
    X = features(rng.uniform(0.2, 0.9, 5000), 0.9, 0.5, 0.7, ("1", "Q"))
    s = np.exp(X @ np.array([-1.5, -1.0]))
    e = s * rng.standard_normal(5000)
    b = fit_log_sigma(X, e, dof=1)
    c1, c2 = range_coverage(e, np.exp(X @ b))
    assert abs(c1 - 0.6827) < 0.02 and abs(c2 - 0.9545) < 0.01


def test_card_round_trip_and_fallback(tmp_path: Path) -> None:
    m = UncertaintyModel("onnx", coef_u=(-4.0, 0, 1.0), coef_logr=(-1.0, 0, 0),
                         info={"n_steps": 3})
    path = write_uncertainty_card([m], tmp_path / "u.json", meta={"benchmark": "x"})
    back = read_uncertainty_card(path)
    assert back["onnx"] == m and back["onnx"].info["n_steps"] == 3
    assert back["onnx"].features == ("1", "ln_W", "sin_el")
    assert math.isclose(back["onnx"].sigma_u(0.5, 0.9, 0.5, 0.3), math.exp(-4.0 + 0.3))
    fb = load_uncertainty("classical", path)
    assert not fb.calibrated
    assert math.isclose(fb.sigma_u(0.5, 0.9, 0.5, 0.3), FALLBACK_SIGMA_U_RAD)
    assert math.isclose(fb.sigma_log_range(0.1, 0.1, 2.0, 0.9), FALLBACK_SIGMA_LOG_RANGE)
    assert not load_uncertainty("onnx", None).calibrated


def test_bad_cards_are_refused_by_name(tmp_path: Path) -> None:
    p = tmp_path / "u.json"
    p.write_text("{")
    with pytest.raises(ValueError, match="not JSON"):
        read_uncertainty_card(p)
    p.write_text(json.dumps({"localizers": {"onnx": {"features": ["1", "loudness"],
                                                     "coef_u": [0, 0], "coef_logr": [0, 0]}}}))
    with pytest.raises(ValueError, match="loudness"):
        read_uncertainty_card(p)
    with pytest.raises(ValueError, match="coef_u"):
        UncertaintyModel("x", coef_u=(1.0, 2.0), coef_logr=(0, 0, 0))


def test_the_shipped_card_calibrates_every_localizer_on_validation() -> None:
    """Every localizer has a fitted entry, fitted on a validation set, with its coverage."""
    card = json.loads(UNCERTAINTY_JSON.read_text())
    assert "val" in card["benchmark"] and "test" not in card["benchmark"]
    models = read_uncertainty_card()
    assert set(models) == set(LOCALIZER_NAMES)
    for name, m in models.items():
        assert m.calibrated
        for key in ("direction_coverage_1sigma", "direction_coverage_2sigma",
                    "range_coverage_1sigma", "range_coverage_2sigma", "n_steps"):
            assert key in m.info, (name, key)
        assert 0 < m.sigma_u(0.5, 0.95, 0.5, 0.5) < 0.6
