"""FusionTracker: synthetic bearings from three placed arrays, the lag buffer, the gate, and a
single-array site against today's Tracker on the same replayed steps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from adapters.clock import Utc
from adapters.placement import ArrayPlacement
from gcs_plugin.acoustic.uncertainty import load_uncertainty
from gcs_plugin.loop.fusion import (
    BIRTH_SCANS,
    QUALITY_SINGLE_RANGE,
    QUALITY_TRIANGULATED,
    FusionTracker,
    cv_transition,
    tangent_basis,
)
from gcs_plugin.loop.measurement import measurement_from_step
from gcs_plugin.loop.tracker import Tracker
from gcs_plugin.types import Measurement, ProbeCues, TrackStatus

UTC0 = Utc.parse("2025-01-01T00:00:00Z")
DT = 0.1
SIGMA_U = 0.007  # rad, 0.4 deg
CUES = ProbeCues(Q=0.8, D=0.1, C_clo=0.95, tau=np.zeros(6), q=np.ones(6))
ARRAYS = [ArrayPlacement("a", 0.0, 0.0, 0.0, 0.0), ArrayPlacement("b", 20.0, 0.0, 1.0, 90.0),
          ArrayPlacement("c", 10.0, 18.0, 2.0, 200.0)]


def truth_run(rng: np.random.Generator, k: int, q: float = 1.0) -> np.ndarray:
    """(k, 6) a nearly-constant-velocity target sampled from the filter's own model."""
    F, Q = cv_transition(DT, q)
    L = np.linalg.cholesky(Q + 1e-12 * np.eye(6))
    x = np.array([10.0, 8.0, 15.0, 2.0, 1.0, 0.0])
    out = []
    for _ in range(k):
        out.append(x)
        x = F @ x + L @ rng.standard_normal(6)
    return np.array(out)


def bearing(placement: ArrayPlacement, p: np.ndarray, t_k: float, rng: np.random.Generator,
            sigma: float = SIGMA_U, offset_rad: float = 0.0) -> Measurement:
    d = p - placement.origin
    u = d / np.linalg.norm(d)
    B = tangent_basis(u)
    v = u + B @ (sigma * rng.standard_normal(2)) + offset_rad * B[:, 0]
    return Measurement(array_id=placement.array_id, t_k=t_k, utc=UTC0 + t_k,
                       u=v / np.linalg.norm(v), origin=placement.origin, sigma_u_rad=sigma,
                       range_m=float("nan"), sigma_log_range=float("inf"), W=0.23,
                       alpha=1.0, cues=CUES)


def run(ms: list[Measurement], lag_s: float = 0.3) -> list:
    f = FusionTracker(lag_s=lag_s)
    steps = []
    for m in ms:
        steps.extend(f.push(m))
    steps.extend(f.flush())
    return steps


def scenario(seed: int, k: int = 100) -> tuple[np.ndarray, list[Measurement]]:
    rng = np.random.default_rng(seed)
    x = truth_run(rng, k)
    ms = [bearing(a, x[i, :3], i * DT, rng) for i in range(k) for a in ARRAYS]
    return x, ms


NEES_SCANS = (25, 50, 75, 99)
"""Scans whose NEES is sampled: 2.5 s apart, so one run's samples are nearly independent (the
filter forgets in a few scans; the NEES of consecutive scans is correlated, which would make a
band computed as if they were independent too narrow)."""


def test_three_arrays_recover_a_moving_target_within_its_covariance() -> None:
    """Position NEES over 30 runs x 4 spaced scans: mean inside its chi-2 95 % band (3 dof);
    every scan after birth confirmed, E over scans 10.. below 0.3 m."""
    nees, err = [], []
    for seed in range(30):
        x, ms = scenario(seed)
        steps = run(ms)
        assert len(steps) == len(x)
        for i, s in enumerate(steps):
            assert len(s.tracks) == 1
            tr = s.tracks[0]
            assert tr.utc == UTC0 + i * DT
            if i < 10:
                continue
            assert tr.status == TrackStatus.CONFIRMED
            e = tr.x[:3] - x[i, :3]
            err.append(float(np.linalg.norm(e)))
            if i in NEES_SCANS:
                nees.append(float(e @ np.linalg.solve(tr.P[:3, :3], e)))
    n = len(nees)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * n) / n
    print(f"NEES mean {np.mean(nees):.3f} in [{lo:.3f}, {hi:.3f}] (n={n}); "
          f"E {np.mean(err):.3f} m")
    assert lo <= np.mean(nees) <= hi, (np.mean(nees), lo, hi)
    assert np.mean(err) < 0.3  # 0.4 deg bearings from 20 m apart: decimetres


def test_a_target_heard_by_sixteen_arrays_is_born_and_tracked() -> None:
    """A birth from the free bearings of many arrays at once needs the joint gate of 2n - 3
    dof (29 at 16 arrays), beyond the few dof a small site uses; the track then follows."""
    rng = np.random.default_rng(3)
    ring = [ArrayPlacement(f"r{i}", 40.0 * np.cos(2 * np.pi * i / 16),
                           40.0 * np.sin(2 * np.pi * i / 16), 0.5 * (i % 3), 22.5 * i)
            for i in range(16)]
    x = truth_run(rng, 40)
    steps = run([bearing(a, x[i, :3], i * DT, rng) for i in range(40) for a in ring])
    assert len(steps) == 40
    last = steps[-1].tracks
    assert len(last) == 1 and last[0].status == TrackStatus.CONFIRMED
    assert float(np.linalg.norm(last[0].x[:3] - x[-1, :3])) < 0.3
    f = FusionTracker()
    assert f.gate(29) == pytest.approx(chi2.ppf(f.gate_p, 29))
    with pytest.raises(ValueError, match="dof must be >= 1"):
        f.gate(0)


def test_two_drones_heard_by_three_arrays_give_two_tracks() -> None:
    """Nearest-neighbour association keeps two targets 26 m apart on two tracks, no ghost."""
    rng = np.random.default_rng(1)
    xa = truth_run(rng, 60)
    xb = xa.copy()
    xb[:, :3] += np.array([-15.0, 20.0, 5.0])
    ms = [bearing(a, x[i, :3], i * DT, rng) for i in range(60) for a in ARRAYS
          for x in (xa, xb)]
    last = run(ms)[-1]
    assert len(last.tracks) == 2
    assert all(t.status == TrackStatus.CONFIRMED for t in last.tracks)
    errs = sorted(min(np.linalg.norm(t.x[:3] - x[-1, :3]) for t in last.tracks)
                  for x in (xa, xb))
    assert errs[1] < 0.3


def test_track_is_born_from_two_crossing_bearings_once_they_persist() -> None:
    """Two arrays hearing: the pair's track is shown only once it has been hit BIRTH_SCANS
    scans in a row (until then it is an unverified track, in no FusionStep)."""
    rng = np.random.default_rng(5)
    p = np.array([10.0, 8.0, 15.0])
    f = FusionTracker()
    for k in range(BIRTH_SCANS):
        f.push(bearing(ARRAYS[0], p, k * DT, rng))
        f.push(bearing(ARRAYS[1], p, k * DT, rng))
    steps = f.flush()
    assert [len(s.tracks) for s in steps] == [0] * (BIRTH_SCANS - 1) + [1]
    (tr,) = steps[-1].tracks
    assert tr.status in (TrackStatus.TENTATIVE, TrackStatus.CONFIRMED)
    assert f.quality(tr.track_id) == QUALITY_TRIANGULATED
    assert np.linalg.norm(tr.x[:3] - p) < 0.5


def test_one_bearing_without_range_starts_no_track_but_a_range_does() -> None:
    rng = np.random.default_rng(6)
    p = np.array([10.0, 8.0, 15.0])
    f = FusionTracker()
    f.push(bearing(ARRAYS[0], p, 0.0, rng))
    assert f.flush()[0].tracks == []
    m = bearing(ARRAYS[0], p, 0.1, rng)
    ranged = Measurement(array_id="a", t_k=0.1, utc=m.utc, u=m.u, origin=m.origin,
                         sigma_u_rad=SIGMA_U, range_m=float(np.linalg.norm(p)),
                         sigma_log_range=0.15, W=0.23, alpha=1.0, cues=CUES)
    f2 = FusionTracker()
    f2.push(ranged)
    (tr,) = f2.flush()[0].tracks
    assert f2.quality(tr.track_id) == QUALITY_SINGLE_RANGE


def test_parallel_bearings_do_not_triangulate() -> None:
    """Two arrays side by side seeing a far target: crossing angle < 10 deg, no birth."""
    rng = np.random.default_rng(7)
    near = [ArrayPlacement("a", 0, 0, 0, 0), ArrayPlacement("b", 1.0, 0, 0, 0)]
    p = np.array([0.0, 60.0, 10.0])
    f = FusionTracker()
    for a in near:
        f.push(bearing(a, p, 0.0, rng, sigma=1e-4))
    assert f.flush()[0].tracks == []


def test_late_measurements_within_the_lag_give_the_in_order_result() -> None:
    x, ms = scenario(11, k=60)
    in_order = run(ms)
    late = list(ms)
    rng = np.random.default_rng(3)
    # array c's measurements arrive 0.25 s late (within the 0.3 s lag), the rest shuffled
    # within each scan
    late.sort(key=lambda m: m.utc.ns + (250_000_000 if m.array_id == "c" else 0)
              + int(rng.integers(0, 1000)))
    assert [m.array_id for m in late] != [m.array_id for m in ms]
    shuffled = run(late)
    assert len(shuffled) == len(in_order)
    for a, b in zip(in_order, shuffled, strict=True):
        assert a.utc == b.utc
        assert [t.status for t in a.tracks] == [t.status for t in b.tracks]
        for ta, tb in zip(a.tracks, b.tracks, strict=True):
            np.testing.assert_allclose(ta.x, tb.x, rtol=0, atol=1e-9)
            np.testing.assert_allclose(ta.P, tb.P, rtol=0, atol=1e-9)


def test_a_measurement_later_than_the_lag_is_dropped_and_counted() -> None:
    _, ms = scenario(12, k=20)
    late = ms[-1]
    f = FusionTracker(lag_s=0.3)
    for m in ms[:-1]:
        f.push(m)
    f.push(Measurement(**{**late.__dict__, "utc": UTC0 + 0.0, "t_k": 0.0}))
    assert f.dropped_late == 1


def test_an_out_of_gate_outlier_is_rejected() -> None:
    """A 20 deg-off bearing of array b at scan 40 updates nothing: the track is the same as
    when that measurement is simply missing."""
    x, ms = scenario(13, k=60)
    idx = next(i for i, m in enumerate(ms) if m.array_id == "b" and abs(m.t_k - 4.0) < 1e-9)
    rng = np.random.default_rng(0)
    outlier = bearing(ARRAYS[1], x[40, :3], 4.0, rng, offset_rad=np.radians(20))
    with_outlier = run(ms[:idx] + [outlier] + ms[idx + 1:])
    without = run(ms[:idx] + ms[idx + 1:])
    assert with_outlier[40].n_used == 2 and with_outlier[40].n_measurements == 3
    for a, b in zip(with_outlier, without, strict=True):
        np.testing.assert_allclose(a.tracks[0].x, b.tracks[0].x, atol=1e-12)
        assert a.tracks[0].xi_bar == b.tracks[0].xi_bar  # xi counts the measurements taken


def test_a_track_without_measurements_coasts_then_is_deleted() -> None:
    x, ms = scenario(14, k=20)
    f = FusionTracker()
    for m in ms:
        f.push(m)
    steps = f.flush()
    assert steps[-1].tracks[0].status == TrackStatus.CONFIRMED
    lc = Tracker()
    statuses = []
    for i in range(1, lc.max_coast + 5):
        for s in f.tick(UTC0 + (19 + i) * DT + 0.3 + DT / 2):
            statuses.append(s.tracks[0].status if s.tracks else TrackStatus.NONE)
    assert statuses[:lc.max_coast - 1] == [TrackStatus.COASTING] * (lc.max_coast - 1)
    assert statuses[lc.max_coast - 1] == TrackStatus.DELETED
    assert statuses[lc.max_coast] == TrackStatus.NONE


def test_measurement_rejects_bad_values() -> None:
    m = bearing(ARRAYS[0], np.array([1.0, 2.0, 3.0]), 0.0, np.random.default_rng(0))
    base = dict(m.__dict__)
    with pytest.raises(ValueError, match="unit vector"):
        Measurement(**{**base, "u": np.array([1.0, 1.0, 0.0])})
    with pytest.raises(ValueError, match="sigma_u_rad"):
        Measurement(**{**base, "sigma_u_rad": 0.0})
    with pytest.raises(ValueError, match="sigma_log_range = inf"):
        Measurement(**{**base, "sigma_log_range": 0.2})
    with pytest.raises(ValueError, match="range_m"):
        Measurement(**{**base, "range_m": -3.0, "sigma_log_range": 0.2})
    with pytest.raises(TypeError, match="Utc"):
        Measurement(**{**base, "utc": 0.0})


CACHE = Path(__file__).resolve().parents[2] / "data_cache"


def single_array_errors(session_dir: Path, out_dir: Path) -> tuple[list[float], list[float]]:
    """Per-step 3-D errors (m) of the confirmed track with the drone present: today's
    Tracker (the replay's own), and the FusionTracker fed the same steps as Measurements."""
    from sim_harness.eval.replay import confirmed_mask, replay_session

    res = replay_session(session_dir, policy_spec="fixed:0.5", localizer_name="classical",
                         out_dir=out_dir)
    assert res.truth is not None and res.present is not None
    placement = ArrayPlacement("mmaud-rig")  # the site frame is the array frame
    model = load_uncertainty("classical")
    f = FusionTracker()
    fused: dict[int, np.ndarray] = {}

    def keep(new: list) -> None:
        for fs in new:
            conf = [t for t in fs.tracks if t.status == TrackStatus.CONFIRMED]
            if conf:
                fused[round(fs.t * 10)] = conf[0].x[:3]

    for s in res.steps:
        m = measurement_from_step(s, placement, model)
        keep(f.push(m) if m is not None else f.tick(s.utc_k))
    keep(f.flush())
    mask = confirmed_mask(res.steps) & res.present
    e_today = [float(np.linalg.norm(s.track.x[:3] - p)) for s, p, ok in
               zip(res.steps, res.truth, mask, strict=True) if ok]
    e_fused = [float(np.linalg.norm(fused[round(s.t_k * 10)] - p)) for s, p, pres in
               zip(res.steps, res.truth, res.present, strict=True)
               if pres and round(s.t_k * 10) in fused]
    return e_today, e_fused


@pytest.mark.parametrize("benchmark", ["rooftop-val", "rooftop-test"])
def test_a_single_array_site_matches_todays_tracker(benchmark: str, tmp_path: Path) -> None:
    """Pooled over a benchmark's two quick sessions (classical, fixed 0.5 s): the fused
    E_track is within 5 % of the Tracker's, with as many confirmed steps within 10 %."""
    from sim_harness.world.benchmarks import materialize_benchmark

    today, fused = [], []
    for i, d in enumerate(materialize_benchmark(benchmark, CACHE, quick=True, progress=False)):
        a, b = single_array_errors(d, tmp_path / f"r{i}")
        today += a
        fused += b
    e_today, e_fused = float(np.mean(today)), float(np.mean(fused))
    print(f"{benchmark}-quick: E_track today {e_today:.3f} m ({len(today)} steps), fused "
          f"{e_fused:.3f} m ({len(fused)} steps), {100 * (e_fused / e_today - 1):+.1f} %")
    assert abs(e_fused - e_today) <= 0.05 * e_today
    assert abs(len(fused) - len(today)) <= 0.1 * len(today)
