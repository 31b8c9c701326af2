"""Classical localizer against synthetic truth; calibration round trip; registry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from adapters.session import Session, Site, Truth
from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.localizer import ClassicalCalibration, ClassicalLocalizer
from gcs_plugin.acoustic.registry import LocalizerSpec, make_localizer
from models.train_classical import calibrate_source_level

FS = 48_000
C = 343.0
RIG = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
PLANAR = np.array([[0.03, 0.03, 0.0], [-0.03, 0.03, 0.0], [-0.03, -0.03, 0.0],
                   [0.03, -0.03, 0.0]])
FULL_SCALE_PA = 20.0
SRC_RMS_PA_AT_1M = 0.2  # 80 dB SPL broadband


def pink_source(n: int, rng: np.random.Generator) -> np.ndarray:
    s = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, 1 / FS)
    s[1:] /= np.sqrt(f[1:] / 100.0)
    s[0] = 0
    x = np.fft.irfft(s, n)
    return x / x.std()


def free_field(src: np.ndarray, mics: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(M, n) float32 full-scale audio of a source at src (3,) m, 1/r spreading, in pascals
    SRC_RMS_PA_AT_1M at 1 m."""
    pad = 16384
    S = np.fft.rfft(pink_source(n + pad, rng) * SRC_RMS_PA_AT_1M)
    f = np.fft.rfftfreq(n + pad, 1 / FS)
    r = np.linalg.norm(mics - src, axis=1)
    x = np.stack([np.fft.irfft(S * np.exp(-2j * np.pi * f * rm / C), n + pad) / rm
                  for rm in r])[:, pad // 2: pad // 2 + n]
    return (x / FULL_SCALE_PA).astype(np.float32)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


@pytest.mark.parametrize("src", [(15.0, 10.0, 8.0), (-20.0, 5.0, 12.0), (3.0, -25.0, 6.0)])
def test_direction_of_rig_within_one_degree(src: tuple) -> None:
    rng = np.random.default_rng(0)
    geom = ArrayGeometry(RIG, FS, "rig1")
    loc = ClassicalLocalizer(geom, full_scale_pa=FULL_SCALE_PA)
    x = free_field(np.array(src), RIG, FS // 2, rng)
    u = loc.direction(x)
    assert angle_deg(u, np.array(src)) < 1.0


def test_planar_array_takes_the_upper_hemisphere() -> None:
    rng = np.random.default_rng(1)
    geom = ArrayGeometry(PLANAR, FS, "c4")
    loc = ClassicalLocalizer(geom, full_scale_pa=FULL_SCALE_PA)
    src = np.array([10.0, 10.0, 6.0])
    u = loc.direction(free_field(src, PLANAR, FS // 2, rng))
    assert u[2] > 0
    assert angle_deg(u, src) < 5.0


def make_session(src: np.ndarray, seconds: float, rng: np.random.Generator) -> Session:
    n = int(seconds * FS)
    audio = free_field(src, RIG, n, rng)
    t = np.arange(0, seconds + 0.05, 0.1)
    truth = Truth(t=t, pos=np.tile(src, (len(t), 1)), present=np.ones(len(t), bool))
    return Session(geometry=ArrayGeometry(RIG, FS, "rig1"), audio=audio, sample_format="float32",
                   full_scale_pa=FULL_SCALE_PA, site=Site("test", 0.0, 0.0, 0.0), truth=truth)


def test_calibrated_range_recovers_distance(tmp_path) -> None:
    rng = np.random.default_rng(2)
    cal = calibrate_source_level([make_session(np.array([10.0, 0.0, 5.0]), 3.0, rng)])
    assert cal.n_steps >= 4
    path = cal.to_json(tmp_path / "classical.json")
    cal2 = ClassicalCalibration.from_json(path)
    assert cal2 == cal
    loc = make_localizer(LocalizerSpec("classical", path), ArrayGeometry(RIG, FS, "rig1"),
                         full_scale_pa=FULL_SCALE_PA)
    src = np.array([-20.0, 25.0, 10.0])
    p = loc.localize(free_field(src, RIG, FS, rng), 1.0)
    r_true = float(np.linalg.norm(src))
    assert abs(np.linalg.norm(p) - r_true) < 0.1 * r_true
    assert angle_deg(p, src) < 1.0


def test_registry_and_errors(tmp_path) -> None:
    geom = ArrayGeometry(RIG, FS, "rig1")
    with pytest.raises(ValueError, match="unknown localizer"):
        make_localizer("nosuch", geom)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        make_localizer(LocalizerSpec("classical", tmp_path / "missing.json"), geom)
    loc = make_localizer("classical", geom)
    with pytest.raises(ValueError, match=r"\(M=4, N\)"):
        loc.localize(np.zeros((2, 4800), np.float32), 1.0)
    with pytest.raises(ValueError, match="no session has truth"):
        s = make_session(np.array([10.0, 0, 5]), 1.0, np.random.default_rng(0))
        calibrate_source_level([Session(s.geometry, s.audio, s.sample_format, s.full_scale_pa,
                                        s.site)])


def test_curvature_fit_corrects_a_wrong_level_range_near_the_array() -> None:
    rng = np.random.default_rng(4)
    geom = ArrayGeometry(RIG, FS, "rig1")
    # calibration 6 dB too loud: the level alone reads twice the true range
    wrong = ClassicalCalibration(source_level_db=80.0 + 6.0, band_hz=(100.0, 4000.0), n_steps=1,
                                 spread_db=6.0)
    src = np.array([2.5, 1.5, 1.0])
    x = free_field(src, RIG, FS // 2, rng)
    level_only = ClassicalLocalizer(geom, wrong, FULL_SCALE_PA, curvature=False).localize(x, 1.0)
    fitted = ClassicalLocalizer(geom, wrong, FULL_SCALE_PA, curvature=True).localize(x, 1.0)
    r = float(np.linalg.norm(src))
    assert np.linalg.norm(level_only) > 1.6 * r
    assert abs(np.linalg.norm(fitted) - r) < 0.1 * r
    assert angle_deg(fitted, src) < 1.0


def test_calibrate_main_writes_json(tmp_path, capsys) -> None:
    from adapters.session import write_session
    from models.train_classical import calibrate_main

    sdir = write_session(make_session(np.array([8.0, 4.0, 5.0]), 2.0, np.random.default_rng(6)),
                         tmp_path / "s")
    out = tmp_path / "cal.json"
    assert calibrate_main([str(sdir), "--out", str(out), "--range-fit-benchmark", "",
                           "--reflection-fit-benchmark", ""]) == 0
    cal = ClassicalCalibration.from_json(out)
    direct = calibrate_source_level([sdir])
    assert cal.source_level_db == pytest.approx(direct.source_level_db)
    assert cal.range_calibration is None
    assert "dB SPL" in capsys.readouterr().out
    with pytest.raises(FileNotFoundError, match="does not exist"):
        calibrate_main([str(tmp_path / "nope"), "--out", str(out)])
    with pytest.raises(ValueError, match="test"):
        calibrate_main([str(sdir), "--out", str(out), "--range-fit-benchmark", "rooftop-test"])
    with pytest.raises(ValueError, match="test"):
        calibrate_main([str(sdir), "--out", str(out), "--reflection-fit-benchmark",
                        "carpark-test"])


def test_range_calibration_is_fitted_on_validation_and_applied(tmp_path) -> None:
    from adapters.session import write_session
    from gcs_plugin.acoustic.range_calibration import RangeCalibration
    from models.train_classical import calibrate_main

    sdir = write_session(make_session(np.array([8.0, 4.0, 5.0]), 2.0, np.random.default_rng(6)),
                         tmp_path / "s")
    out = tmp_path / "cal.json"
    assert calibrate_main([str(sdir), "--out", str(out), "--quick", "--cache",
                           str(tmp_path / "cache"), "--range-fit-stride", "20"]) == 0
    cal = ClassicalCalibration.from_json(out)
    rc = cal.range_calibration
    assert rc is not None and 0.0 <= rc.weight <= 1.0
    assert rc.prior_range_m == pytest.approx(float(np.linalg.norm(
        np.array([8.0, 4.0, 5.0]) - RIG.mean(axis=0))), rel=1e-6)  # a hovering truth
    e = cal.range_calibration_fit["E_by_weight"]
    assert e[f"{rc.weight:g}"] == min(e.values())
    fu = cal.reflection  # chosen on the quick rooftop-val-levels, the lowest E of its grid
    assert fu is not None and cal.reflection_fit["fitted_on"] == "rooftop-val-levels"
    e = cal.reflection_fit["E_by_fusion"]
    assert e[f"ws={fu.width_scale:g},ds={fu.delay_sigma_m:g},mp={fu.min_peak_score:g}"] == min(
        e.values())
    assert ClassicalCalibration.from_json(cal.to_json(tmp_path / "again.json")) == cal
    # the localizer's range is the calibrated map of the level range
    geom = ArrayGeometry(RIG, FS, "rig1")
    x = free_field(np.array([12.0, 3.0, 4.0]), RIG, FS // 2, np.random.default_rng(7))
    shrink = dataclasses.replace(cal, range_calibration=RangeCalibration(0.5, 20.0))
    raw = dataclasses.replace(cal, range_calibration=None)
    r_raw = ClassicalLocalizer(geom, raw, FULL_SCALE_PA).range_m(x)
    r_cal = ClassicalLocalizer(geom, shrink, FULL_SCALE_PA).range_m(x)
    assert r_cal == pytest.approx(math.sqrt(r_raw * 20.0), rel=1e-9)
