"""Constant-velocity tracker: velocity, xi, coasting and the lifecycle."""

from __future__ import annotations

import numpy as np
import pytest

from gcs_plugin.loop.tracker import Tracker, make_cv_filter
from gcs_plugin.types import ProbeCues, TrackStatus

GOOD = ProbeCues(Q=0.9, D=0.01, C_clo=0.99, tau=np.zeros(6), q=np.full(6, 0.9))
BAD = ProbeCues(Q=0.1, D=0.3, C_clo=0.4, tau=np.zeros(6), q=np.full(6, 0.1))


def line(k: int, v: np.ndarray, p0: np.ndarray, dt: float = 0.1) -> np.ndarray:
    return p0 + v * k * dt


def test_make_cv_filter_is_complete() -> None:
    kf = make_cv_filter(0.1, 1.0, 0.5)
    assert kf.F.shape == (6, 6) and kf.H.shape == (3, 6)
    np.testing.assert_allclose(kf.F[:3, 3:], 0.1 * np.eye(3))
    np.testing.assert_allclose(kf.R, 0.25 * np.eye(3))
    assert np.all(np.linalg.eigvalsh(kf.Q) > 0)
    with pytest.raises(ValueError, match="sigma_r"):
        make_cv_filter(0.1, 1.0, 0.0)


def test_noisy_straight_line_gives_expected_velocity() -> None:
    rng = np.random.default_rng(0)
    v = np.array([5.0, -3.0, 1.0])
    p0 = np.array([20.0, 10.0, 15.0])
    tr = Tracker()
    for k in range(100):
        track = tr.step(0.1 * k, line(k, v, p0) + rng.normal(0, 0.3, 3), GOOD)
    assert track.status == TrackStatus.CONFIRMED
    np.testing.assert_allclose(track.x[3:], v, atol=0.5)
    np.testing.assert_allclose(track.x[:3], line(99, v, p0), atol=0.5)
    assert track.xi_bar > 0.5


def test_xi_in_unit_interval_and_falls_on_outlier() -> None:
    rng = np.random.default_rng(1)
    v = np.array([2.0, 0.0, 0.0])
    p0 = np.array([10.0, 0.0, 10.0])
    tr = Tracker()
    xis = []
    for k in range(40):
        t = tr.step(0.1 * k, line(k, v, p0) + rng.normal(0, 0.2, 3), GOOD)
        if k > 0:
            xis.append(t.xi)
    assert all(0.0 < x <= 1.0 for x in xis)
    before_bar = tr.xi_bar
    out = tr.step(4.0, line(40, v, p0) + np.array([8.0, -6.0, 5.0]), GOOD)
    assert out.xi >= 0.0  # exp(-d2/2) may underflow to 0 for a far outlier
    assert out.xi < 0.01 < np.median(xis)
    assert out.xi_bar < before_bar
    # the outlier was gated: the state stays on the line
    np.testing.assert_allclose(out.x[:3], line(40, v, p0), atol=0.6)


def test_missed_step_coasts_then_recovers() -> None:
    v = np.array([3.0, 1.0, 0.0])
    p0 = np.array([0.0, 30.0, 20.0])
    tr = Tracker()
    for k in range(20):
        tr.step(0.1 * k, line(k, v, p0), GOOD)
    assert tr.status == TrackStatus.CONFIRMED
    coast = tr.step(2.0, None, GOOD)
    assert coast.status == TrackStatus.COASTING
    np.testing.assert_allclose(coast.x[:3], line(20, v, p0), atol=0.2)
    back = tr.step(2.1, line(21, v, p0), GOOD)
    assert back.status == TrackStatus.CONFIRMED
    assert back.track_id == coast.track_id


def test_coasting_too_long_deletes_then_none() -> None:
    tr = Tracker(max_coast=3)
    for k in range(10):
        tr.step(0.1 * k, np.array([10.0, 0, 5]), GOOD)
    statuses = [tr.step(1.0 + 0.1 * k, None, None).status for k in range(5)]
    assert statuses[:3] == [TrackStatus.COASTING] * 2 + [TrackStatus.DELETED]
    assert statuses[3:] == [TrackStatus.NONE] * 2
    assert tr.xi_bar == 0.0


def test_presence_gate_blocks_confirmation() -> None:
    tr = Tracker()
    for k in range(30):
        t = tr.step(0.1 * k, np.array([10.0, 5.0, 3.0]), BAD)
        assert t.status == TrackStatus.NONE


def test_confirms_after_n_consecutive_hits() -> None:
    tr = Tracker(n_confirm=3)
    st = [tr.step(0.1 * k, np.array([10.0, 5.0, 3.0]), GOOD).status for k in range(4)]
    assert st == [TrackStatus.TENTATIVE, TrackStatus.TENTATIVE, TrackStatus.CONFIRMED,
                  TrackStatus.CONFIRMED]


def test_random_estimates_never_confirm() -> None:
    rng = np.random.default_rng(3)
    tr = Tracker()
    for k in range(300):
        t = tr.step(0.1 * k, rng.uniform(-50, 50, 3), GOOD)
        assert t.status != TrackStatus.CONFIRMED
