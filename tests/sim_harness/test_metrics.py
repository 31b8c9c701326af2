"""Table I metrics on hand-made inputs with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs_plugin.cues.tracks_csv import emitted_positions
from sim_harness.eval.metrics import (
    CUE_METRIC_KEYS,
    FALSE_CUE_RADIUS_M,
    METRIC_KEYS,
    compute_cue_metrics,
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


def _line(K: int, v: float, step_s: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Truth flying along x at v m/s: (t (K,), positions (K, 3))."""
    t = np.arange(K) * step_s
    return t, np.stack([v * t, np.zeros(K), np.full(K, 10.0)], axis=1)


def test_track_offset_gives_e_track_and_lead_error_gives_e_cue() -> None:
    K, v, lat = 20, 5.0, 0.4  # drone at 5 m/s, cue sent 0.4 s after t_k
    t, truth = _line(K, v)
    track = truth + np.array([0.0, 3.0, 4.0])  # 5 m off, every step
    t_out = t + lat
    _, truth_out = _line(K, v)
    truth_out[:, 0] = v * t_out
    # the track's velocity is 2 m/s too slow: the lead misses by 2 * 0.4 = 0.8 m along x
    x = np.hstack([track, np.tile([v - 2.0, 0.0, 0.0], (K, 1))])
    cue = emitted_positions(x, t, t_out)
    np.testing.assert_allclose(cue[:, 0], track[:, 0] + (v - 2.0) * lat)
    ones = np.ones(K, dtype=bool)
    m = compute_cue_metrics(track, cue, ones, truth, ones, truth_out, ones, step_s=0.1)
    assert m.E_track == pytest.approx(5.0)
    assert m.E_cue == pytest.approx(math.hypot(0.8, 5.0))
    assert m.detect == pytest.approx(1.0) and m.false_cue_s == 0.0 and m.cue_steps == K
    assert tuple(m.as_dict()) == CUE_METRIC_KEYS
    # a track with the right velocity: E_cue = E_track (the lead cancels the latency)
    x[:, 3] = v
    m2 = compute_cue_metrics(track, emitted_positions(x, t, t_out), ones, truth, ones,
                             truth_out, ones, step_s=0.1)
    assert m2.E_cue == pytest.approx(5.0)
    # a stale cue (no lead, velocity 0): E_cue includes the v * latency = 2 m the drone flew
    x[:, 3] = 0.0
    m3 = compute_cue_metrics(track, emitted_positions(x, t, t_out), ones, truth, ones,
                             truth_out, ones, step_s=0.1)
    assert m3.E_cue == pytest.approx(math.hypot(v * lat, 5.0))


def test_detect_counts_gaps_and_steps_without_a_track_are_not_scored() -> None:
    K = 10
    t, truth = _line(K, 0.0)
    track = truth + np.array([1.0, 0.0, 0.0])
    confirmed = np.ones(K, dtype=bool)
    confirmed[[2, 3, 7]] = False  # gaps: no confirmed track
    track[~confirmed] = 1e6  # whatever is there is not scored
    present = np.ones(K, dtype=bool)
    present[9] = False  # drone gone at the last step (and the track still confirmed there)
    m = compute_cue_metrics(track, track, confirmed, truth, present, truth, present, 0.1)
    # detect: 9 present steps, of which 6 have a confirmed track (0, 1, 4, 5, 6, 8)
    assert m.detect == pytest.approx(6 / 9)
    assert m.E_track == pytest.approx(1.0) and m.E_cue == pytest.approx(1.0)
    assert m.cue_steps == 6
    assert m.false_cue_s == pytest.approx(0.1)  # step 9: confirmed, no drone
    none = compute_cue_metrics(track, track, np.zeros(K, bool), truth, present, truth,
                               present, 0.1)
    assert none.detect == 0.0 and math.isnan(none.E_track) and math.isnan(none.E_cue)
    assert none.false_cue_s == 0.0 and none.cue_steps == 0


def test_false_cue_seconds_count_drone_absent_and_far_tracks() -> None:
    K, step = 40, 0.1
    _, truth = _line(K, 0.0, step)
    present = np.ones(K, dtype=bool)
    present[10:20] = False  # a 1 s drone-absent stretch, track still confirmed
    track = truth.copy()
    track[30:35] += np.array([FALSE_CUE_RADIUS_M + 1.0, 0.0, 0.0])  # 0.5 s far off the drone
    track[35:37] += np.array([FALSE_CUE_RADIUS_M - 1.0, 0.0, 0.0])  # near enough: not false
    ones = np.ones(K, dtype=bool)
    m = compute_cue_metrics(track, track, ones, truth, present, truth, present, step)
    assert m.false_cue_s == pytest.approx(1.0 + 0.5)
    # the far track still counts in E_track (the drone is present): 30 present steps
    assert m.E_track == pytest.approx((5 * 16.0 + 2 * 14.0) / 30)
    assert m.detect == 1.0


def test_cue_metric_input_errors() -> None:
    z, b = np.zeros((3, 3)), np.ones(3, dtype=bool)
    with pytest.raises(ValueError, match="cue must be"):
        compute_cue_metrics(z, np.zeros((2, 3)), b, z, b, z, b, 0.1)
    with pytest.raises(ValueError, match="present_out must be"):
        compute_cue_metrics(z, z, b, z, b, z, np.ones(2, bool), 0.1)
    with pytest.raises(ValueError, match="step_s"):
        compute_cue_metrics(z, z, b, z, b, z, b, 0.0)
    with pytest.raises(ValueError, match=r"\(K, 6\)"):
        emitted_positions(np.zeros((3, 3)), np.zeros(3), np.zeros(3))


def test_table_shows_cue_columns_beside_e() -> None:
    m = compute_metrics(np.ones((2, 3)), np.zeros((2, 3)), np.ones(2), np.zeros(2))
    z, b = np.zeros((2, 3)), np.ones(2, dtype=bool)
    c = compute_cue_metrics(z + 2.0, z + 2.0, b, z, b, z, b, 0.1)
    table = format_table({"run-a": m}, {"run-a": c})
    head, _, row = table.splitlines()
    for col in ("E", "E_trk", "E_cue", "detect", "false_s"):
        assert col in head.split()
    assert row.split()[-4:] == [f"{c.E_track:.2f}", f"{c.E_cue:.2f}", "1.000", "0.0"]
