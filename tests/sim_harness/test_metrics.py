"""Table I metrics on hand-made inputs with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_harness.metrics import (
    METRIC_KEYS,
    compute_metrics,
    coverage,
    direction_error_deg,
    format_table,
)


def test_known_errors() -> None:
    truth = np.zeros((4, 3))
    est = np.array([[0.1, 0, 0], [0, 0.4, 0], [0, 0, -1.0], [0.3, 0.4, 0]])
    W = np.array([0.1, 0.2, 0.3, 0.4])
    L = np.full(4, 0.01)
    m = compute_metrics(est, truth, W, L)
    assert m.steps == 4
    assert m.Dx == pytest.approx(0.1) and m.Dy == pytest.approx(0.2)
    assert m.Dz == pytest.approx(0.25)
    assert pytest.approx((0.1 + 0.4 + 1.0 + 0.5) / 4) == m.E
    assert pytest.approx(25.0) == m.SR03 and pytest.approx(75.0) == m.SR05
    assert pytest.approx(np.percentile([0.1, 0.4, 1.0, 0.5], 95)) == m.P95
    assert m.Lw == pytest.approx(0.25) and m.Li == pytest.approx(0.01)
    assert m.Lt == pytest.approx(0.135)
    assert tuple(m.as_dict()) == METRIC_KEYS


def test_invalid_and_missing_steps_are_excluded() -> None:
    truth = np.zeros((3, 3))
    est = np.array([[1.0, 0, 0], [np.nan, np.nan, np.nan], [100.0, 0, 0]])
    valid = np.array([True, True, False])
    m = compute_metrics(est, truth, np.ones(3), np.zeros(3), valid)
    assert m.steps == 1 and pytest.approx(1.0) == m.E
    assert coverage(est, valid) == pytest.approx(0.5)
    empty = compute_metrics(est, truth, np.ones(3), np.zeros(3), np.zeros(3, bool))
    assert empty.steps == 0 and math.isnan(empty.E)


def test_shape_errors_and_table() -> None:
    with pytest.raises(ValueError, match=r"\(K, 3\)"):
        compute_metrics(np.zeros((3, 2)), np.zeros((3, 3)), np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="K=3"):
        compute_metrics(np.zeros((3, 3)), np.zeros((3, 3)), np.ones(2), np.ones(3))
    m = compute_metrics(np.ones((2, 3)), np.zeros((2, 3)), np.ones(2), np.zeros(2))
    table = format_table({"run-a": m})
    assert "run-a" in table and "SR0.5" in table and f"{m.E:.2f}" in table


def test_direction_error() -> None:
    d = direction_error_deg(np.array([[1.0, 0, 0], [0, 2.0, 0]]), np.array([[5.0, 0, 0],
                                                                           [1.0, 1.0, 0]]))
    np.testing.assert_allclose(d, [0.0, 45.0], atol=1e-9)
