"""Multi-target metrics on hand-made cases whose answers are worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from adapters.session import Truth
from sim_harness.eval.mot_metrics import (
    GOSPA_CUTOFF_M,
    compute_mot_metrics,
    gospa_step,
    track_rows,
)

C = GOSPA_CUTOFF_M
STEPS = np.arange(10) / 10.0


def _still(*points: tuple[float, float, float]) -> Truth:
    """Drones standing at `points` for the 10 steps."""
    return Truth.of_drones([Truth(t=STEPS.copy(), pos=np.tile(p, (STEPS.size, 1)),
                                  present=np.ones(STEPS.size, dtype=bool)) for p in points])


def test_gospa_of_one_step_by_hand():
    assert gospa_step(np.zeros((1, 3)), np.zeros((1, 3))).gospa == 0.0
    assert gospa_step(np.zeros((1, 3)), np.zeros((0, 3))).gospa == pytest.approx(C / 2 ** 0.5)
    assert gospa_step(np.zeros((0, 3)), np.ones((1, 3))).gospa == pytest.approx(C / 2 ** 0.5)
    # 7 m off (beyond c): a miss and a false track, c^2/2 + c^2/2 = c^2
    far = gospa_step(np.zeros((1, 3)), np.array([[7.0, 0, 0]]))
    assert far.gospa == pytest.approx(C) and far.pairs == ()
    # drones (0,0,0), (10,0,0); tracks 3 m and 4 m off and one 20 m away:
    # 3^2 + 4^2 + c^2/2 = 25 + 12.5
    g = gospa_step(np.array([[0, 0, 0], [10, 0, 0]]),
                   np.array([[0, 3, 0], [30, 0, 0], [10, 0, 4]]))
    assert g.loc == pytest.approx(25.0) and g.false == pytest.approx(C**2 / 2)
    assert g.missed == 0.0 and g.gospa == pytest.approx(math.sqrt(37.5))
    assert sorted(g.pairs) == [(0, 0), (1, 2)]


def test_a_perfect_match_is_zero_everywhere():
    truth = _still((0, 0, 3), (10, 0, 3))
    rows = [(t, 1, (0, 0, 3)) for t in STEPS] + [(t, 2, (10, 0, 3)) for t in STEPS]
    m = compute_mot_metrics(truth, STEPS, track_rows(rows))
    assert m.gospa_mean == 0.0 and m.E == (0.0, 0.0) and m.detect == (1.0, 1.0)
    assert (m.id_switches, m.fragmentations, m.false_track_steps, m.false_tracks) == (0, 0, 0, ())


def test_one_missed_drone_and_a_one_metre_error():
    truth = _still((0, 0, 3), (10, 0, 3))
    m = compute_mot_metrics(truth, STEPS, track_rows([(t, 1, (1, 0, 3)) for t in STEPS]))
    assert m.gospa == pytest.approx(np.full(10, math.sqrt(1 + C**2 / 2)))
    assert m.loc_m2 == pytest.approx(1.0) and m.missed_m2 == pytest.approx(C**2 / 2)
    assert m.false_m2 == 0.0
    assert m.E[0] == pytest.approx(1.0) and math.isnan(m.E[1])
    assert m.detect == (1.0, 0.0)


def test_a_ghost_track_counts_as_false():
    truth = _still((0, 0, 3), (10, 0, 3))
    rows = ([(t, 1, (0, 0, 3)) for t in STEPS] + [(t, 2, (10, 0, 3)) for t in STEPS]
            + [(t, 7, (5, 20, 3)) for t in STEPS])  # where the bearings cross, no drone
    m = compute_mot_metrics(truth, STEPS, track_rows(rows))
    assert m.false_tracks == (7,) and m.false_track_steps == 10
    assert m.gospa_mean == pytest.approx(C / 2 ** 0.5)
    assert m.false_m2 == pytest.approx(C**2 / 2) and m.detect == (1.0, 1.0)


def test_a_new_id_on_one_drone_is_one_switch_and_a_swap_is_one_event():
    truth = _still((0, 0, 3), (10, 0, 3))
    relabel = [(t, 1 if k < 5 else 2, (0, 0, 3)) for k, t in enumerate(STEPS)]
    m = compute_mot_metrics(truth, STEPS, track_rows(relabel))
    assert (m.id_switches, m.id_swap_events, m.per_drone_switches) == (1, 1, (1, 0))
    swap = ([(t, 1 if k < 5 else 2, (0, 0, 3)) for k, t in enumerate(STEPS)]
            + [(t, 2 if k < 5 else 1, (10, 0, 3)) for k, t in enumerate(STEPS)])
    m = compute_mot_metrics(truth, STEPS, track_rows(swap))
    assert m.id_switches == 2  # CLEAR-MOT: one per drone
    assert m.id_swap_events == 1  # the exchange itself
    assert m.gospa_mean == 0.0 and m.fragmentations == 0


def test_an_interrupted_track_is_one_fragmentation():
    truth = _still((0, 0, 3))
    rows = [(t, 4, (0, 0, 3)) for k, t in enumerate(STEPS) if k not in (3, 4)]
    m = compute_mot_metrics(truth, STEPS, track_rows(rows))
    assert m.fragmentations == 1 and m.id_switches == 0
    assert m.detect == (pytest.approx(0.8),)
    assert m.gospa[3] == pytest.approx(C / 2 ** 0.5) and m.gospa[5] == 0.0


def test_an_absent_drone_is_not_missed():
    t = STEPS.copy()
    truth = Truth(t=t, pos=np.zeros((10, 3)), present=t < 0.45)  # gone after step 4
    m = compute_mot_metrics(truth, STEPS, track_rows([(x, 1, (0, 0, 0)) for x in STEPS[:5]]))
    assert m.gospa_mean == 0.0 and m.present_steps == (5,) and m.detect == (1.0,)


def test_a_track_row_at_no_step_is_refused():
    with pytest.raises(ValueError, match="at none of the step times"):
        compute_mot_metrics(_still((0, 0, 0)), STEPS, track_rows([(0.05, 1, (0, 0, 0))]))
