"""SiteFusion: pipeline steps of three placed arrays -> fused tracks; the release rule."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from adapters.clock import Utc
from adapters.placement import ArrayPlacement
from gcs_plugin.acoustic.uncertainty import UncertaintyModel
from gcs_plugin.loop.fusion import FusionTracker
from gcs_plugin.loop.measurement import measurement_from_step
from gcs_plugin.loop.pipeline import StepResult
from gcs_plugin.loop.site_fusion import SiteFusion
from gcs_plugin.types import (
    AcousticState,
    Action,
    DirectionDetection,
    Estimate,
    ProbeCues,
    Track,
    TrackStatus,
)

UTC0 = Utc.parse("2025-01-01T00:00:00Z")
DT = 0.1
SIGMA_U = 0.007  # rad
MODEL = UncertaintyModel("classical", coef_u=(math.log(SIGMA_U),), coef_logr=(math.log(0.4),),
                         features=("1",))
PLACEMENTS = {p.array_id: p for p in (ArrayPlacement("a", 0.0, 0.0, 0.0, 0.0),
                                      ArrayPlacement("b", 20.0, 0.0, 1.0, 90.0),
                                      ArrayPlacement("c", 10.0, 18.0, 2.0, 200.0))}
CUES = ProbeCues(Q=0.8, D=0.1, C_clo=0.95, tau=np.zeros(6), q=np.ones(6))


def target(t: float) -> np.ndarray:
    """(3,) site frame: a drone flying east at 2 m/s, 15 m up."""
    return np.array([5.0 + 2.0 * t, 8.0, 15.0])


def step(placement: ArrayPlacement, k: int, rng: np.random.Generator | None,
         localized: bool = True, W: float = 0.23) -> StepResult:
    """Step k of one array: the array-frame estimate of target(k DT) with bearing noise and a
    30 % range error (the localizer's loudness range)."""
    t_k = k * DT
    p_site = target(t_k)
    d = placement.dir_to_array(p_site - placement.origin)
    if rng is not None:
        d = d / np.linalg.norm(d) + SIGMA_U * rng.standard_normal(3)
        d = d / np.linalg.norm(d) * np.linalg.norm(p_site - placement.origin) * 1.3
    p = d if localized else np.full(3, np.nan)
    track = Track(track_id=0, t=t_k, x=np.full(6, np.nan), P=np.full((6, 6), np.nan),
                  xi=math.nan, xi_bar=0.0, status=TrackStatus.NONE, utc=UTC0 + t_k)
    est = Estimate(t_k=t_k, W=W, alpha=1.0, p=p, t_out=t_k + W / 2, L_i=0.0)
    return StepResult(t_k=t_k, cues=CUES, state=AcousticState(0.8, 0.1, 0.95, 0.0),
                      action=Action(W=W, alpha=1.0), estimate=est, track=track,
                      localized=localized, gap=False, utc_k=UTC0 + t_k,
                      utc_out=UTC0 + (t_k + W / 2))


def feed(fusion: SiteFusion, n_steps: int, seed: int = 0, skip: set[tuple[str, int]] = frozenset()
         ) -> list:
    rng = np.random.default_rng(seed)
    scans = []
    for k in range(n_steps):
        for aid, p in PLACEMENTS.items():
            scans.extend(fusion.push_step(aid, step(p, k, rng, localized=(aid, k) not in skip)))
    return scans + fusion.flush()


def test_three_arrays_give_one_confirmed_track_near_the_truth() -> None:
    fusion = SiteFusion(PLACEMENTS, MODEL, use_range=False)
    scans = feed(fusion, 40)
    assert [s.utc for s in scans] == sorted(s.utc for s in scans)
    assert len(scans) == 40 and fusion.n_measurements == 120 and fusion.dropped_late == 0
    last = scans[-1]
    confirmed = [t for t in last.tracks if t.status == TrackStatus.CONFIRMED]
    assert len(confirmed) == 1 and len(last.tracks) == 1
    err = [np.linalg.norm(s.tracks[0].x[:3] - target(s.t)) for s in scans[10:]]
    assert np.mean(err) < 0.3, np.mean(err)  # bearings of 0.4 deg at ~20 m: decimetres
    assert last.updated == (confirmed[0].track_id,)


def test_a_scan_is_released_when_its_last_array_reports() -> None:
    fusion = SiteFusion(PLACEMENTS, MODEL)
    rng = np.random.default_rng(1)
    released = []
    for k in range(3):
        for aid in ("a", "b", "c"):
            out = fusion.push_step(aid, step(PLACEMENTS[aid], k, rng))
            released.append((k, aid, [round(s.t, 3) for s in out]))
    # scan k goes out with array c's step k (the last of the three), not a step later
    assert [r for r in released if r[2]] == [(0, "c", [0.0]), (1, "c", [0.1]), (2, "c", [0.2])]


def test_a_step_that_did_not_localize_still_moves_the_release() -> None:
    fusion = SiteFusion(PLACEMENTS, MODEL)
    rng = np.random.default_rng(2)
    fusion.push_step("a", step(PLACEMENTS["a"], 0, rng))
    fusion.push_step("b", step(PLACEMENTS["b"], 0, rng))
    out = fusion.push_step("c", step(PLACEMENTS["c"], 0, rng, localized=False))
    assert [s.n_measurements for s in out] == [2]


def test_a_silent_array_holds_the_site_only_for_lag_s() -> None:
    fusion = SiteFusion(PLACEMENTS, MODEL, lag_s=0.5)
    rng = np.random.default_rng(3)
    out = []
    for k in range(20):
        for aid in ("a", "b"):  # c never reports
            out.extend(fusion.push_step(aid, step(PLACEMENTS[aid], k, rng)))
    # released: the scans that end by the newest step (1.9 s) less lag_s
    assert out and out[-1].t == pytest.approx(19 * DT - 0.5 - DT, abs=1e-9)
    # c's late steps now: older than the released scans, so dropped and counted
    fusion.push_step("c", step(PLACEMENTS["c"], 2, rng))
    assert fusion.dropped_late == 0  # held until the next release
    fusion.push_step("a", step(PLACEMENTS["a"], 20, rng))
    assert fusion.dropped_late == 1


def test_the_same_stream_gives_the_same_tracks_as_the_tracker_fed_in_order() -> None:
    """SiteFusion's release adds no behaviour of its own: the in-order tracker agrees."""
    fusion = SiteFusion(PLACEMENTS, MODEL)
    scans = feed(fusion, 30, seed=4)
    rng = np.random.default_rng(4)
    ref = FusionTracker(lag_s=0.0)
    ms = []
    for k in range(30):
        for p in PLACEMENTS.values():
            m = measurement_from_step(step(p, k, rng), p, MODEL)
            assert m is not None
            ms.append(m)
    out = []
    for m in sorted(ms, key=lambda m: (m.utc, m.array_id)):
        out.extend(ref.push(m))
    out.extend(ref.flush())
    assert len(out) == len(scans)
    for a, b in zip(scans, out, strict=True):
        assert a.utc == b.utc and len(a.tracks) == len(b.tracks)
        for ta, tb in zip(a.tracks, b.tracks, strict=True):
            np.testing.assert_allclose(ta.x, tb.x, atol=1e-9)
            assert ta.status == tb.status


def test_unknown_array_and_bad_arguments_are_refused() -> None:
    fusion = SiteFusion(PLACEMENTS, MODEL)
    with pytest.raises(ValueError, match="array 'z' is not in this site"):
        fusion.push_step("z", step(PLACEMENTS["a"], 0, None))
    with pytest.raises(ValueError, match="no uncertainty model for arrays"):
        SiteFusion(PLACEMENTS, {"a": MODEL})
    with pytest.raises(ValueError, match="lag_s"):
        SiteFusion(PLACEMENTS, MODEL, lag_s=-1.0)
    with pytest.raises(ValueError, match="ArrayPlacement of 'x'"):
        SiteFusion({"x": PLACEMENTS["a"]}, MODEL)


def second_drone(t: float) -> np.ndarray:
    """(3,) site frame: a second drone 40 deg of azimuth from target(), flying north."""
    return np.array([-6.0, 12.0 + 1.5 * t, 10.0])


def test_a_single_array_site_tracks_an_extra_source_as_a_second_drone() -> None:
    """One array with ranges; each step's dominant is target() (with a range), the
    front-end's extra source is second_drone() (bearing only): two confirmed tracks, each
    within 2 deg of its drone in direction; without the extra (sources ()) one track."""
    pl = PLACEMENTS["a"]
    rng = np.random.default_rng(5)

    def steps(with_extra: bool) -> list[StepResult]:
        out = []
        for k in range(40):
            s = step(pl, k, rng)
            d = pl.dir_to_array(second_drone(k * DT) - pl.origin)
            d = d / np.linalg.norm(d) + SIGMA_U * rng.standard_normal(3)
            extra = DirectionDetection(u=d / np.linalg.norm(d), sigma_u_rad=SIGMA_U, score=8.0)
            p = np.asarray(s.estimate.p)  # the front-end's detection of the dominant drone
            dom = DirectionDetection(u=p / np.linalg.norm(p), sigma_u_rad=SIGMA_U, score=20.0)
            out.append(replace(s, sources=(dom, extra) if with_extra else ()))
        return out

    for with_extra in (True, False):
        fusion = SiteFusion({"a": pl}, MODEL, xi_min=0.3)
        scans = [sc for s in steps(with_extra) for sc in fusion.push_step("a", s)]
        scans += fusion.flush()
        conf = [t for t in scans[-1].tracks if t.status == TrackStatus.CONFIRMED]
        assert len(fusion.last_measurements) == (2 if with_extra else 1)
        if not with_extra:
            assert len(conf) == 1
            continue
        assert len(conf) == 2, [(t.track_id, t.status) for t in scans[-1].tracks]
        for p in (target(scans[-1].t), second_drone(scans[-1].t)):
            ang = min(np.degrees(np.arccos(np.clip(
                (t.x[:3] - pl.origin) @ (p - pl.origin) / np.linalg.norm(t.x[:3] - pl.origin)
                / np.linalg.norm(p - pl.origin), -1, 1))) for t in conf)
            assert ang < 2.0, ang
