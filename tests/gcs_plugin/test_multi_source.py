"""The multi-source direction front-end, its place in the pipeline step and in the site
frame: two sources 20 deg apart found within 1 deg, one source one detection, noise none,
the pipeline with sources off unchanged, the extras as bearing-only measurements."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from adapters.placement import ArrayPlacement
from adapters.types import ArrayGeometry, AudioChunk
from gcs_plugin.acoustic.aacs import AcousticStateExtractor
from gcs_plugin.acoustic.localizer import ClassicalLocalizer
from gcs_plugin.acoustic.multi_source import MultiSourceFrontEnd, angle_deg
from gcs_plugin.acoustic.uncertainty import UncertaintyModel
from gcs_plugin.loop.measurement import measurement_from_step, measurements_from_step
from gcs_plugin.loop.pipeline import Pipeline, StepResult
from gcs_plugin.loop.policy import FixedPolicy
from gcs_plugin.loop.tracker import Tracker
from gcs_plugin.types import DirectionDetection

FS = 48_000
C = 343.0
RIG = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
GEOM = ArrayGeometry(RIG, FS, "mmaud-rig")


def unit(az_deg: float, el_deg: float) -> np.ndarray:
    az, el = math.radians(az_deg), math.radians(el_deg)
    return np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])


def pair_20_deg_apart(el_deg: float = 15.0) -> tuple[np.ndarray, np.ndarray]:
    """Two directions at one elevation whose angle is exactly 20 deg."""
    s2, c2 = math.sin(math.radians(el_deg)) ** 2, math.cos(math.radians(el_deg)) ** 2
    daz = math.degrees(math.acos((math.cos(math.radians(20.0)) - s2) / c2))
    return unit(35.0, el_deg), unit(35.0 + daz, el_deg)


def comb(f0: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """A rotor-like harmonic comb (random phases, 1/sqrt(h) amplitudes) below 7 kHz."""
    t = np.arange(n) / FS
    return sum(np.cos(2 * np.pi * f0 * h * t + rng.uniform(0, 2 * np.pi)) / math.sqrt(h)
               for h in range(1, 60) if f0 * h < 7000)


def render(signals: list[np.ndarray], dirs: list[np.ndarray], noise: float,
           rng: np.random.Generator) -> np.ndarray:
    """(M, n) float32: plane waves from `dirs` (exact fractional delays) + white noise."""
    n = signals[0].size
    pad = 4096
    f = np.fft.rfftfreq(n + pad, 1 / FS)
    out = np.zeros((len(RIG), n + pad))
    for s, u in zip(signals, dirs, strict=True):
        S = np.fft.rfft(np.concatenate([s, np.zeros(pad)]))
        for m, pos in enumerate(RIG):
            out[m] += np.fft.irfft(S * np.exp(-2j * np.pi * f * (-(pos @ u) / C) ), n + pad)
    x = out[:, :n] / np.abs(out[:, :n]).max() * 0.3
    return (x + noise * rng.standard_normal(x.shape)).astype(np.float32)


@pytest.mark.parametrize("kind", ["comb", "noise"])
def test_two_sources_20_deg_apart_are_both_found_within_1_deg(kind: str) -> None:
    rng = np.random.default_rng(1)
    n = FS // 2
    d1, d2 = pair_20_deg_apart()
    assert angle_deg(d1, d2) == pytest.approx(20.0, abs=1e-9)
    if kind == "comb":
        sig = [comb(173.0, n, rng), 0.8 * comb(211.0, n, rng)]
    else:
        sig = [rng.standard_normal(n), 0.8 * rng.standard_normal(n)]
    det = MultiSourceFrontEnd(GEOM).detect(render(sig, [d1, d2], 0.01, rng))
    assert len(det) == 2
    errs = sorted((angle_deg(d.u, d1), angle_deg(d.u, d2)) for d in det)
    # each truth has its own detection within 1 deg
    assert min(angle_deg(d.u, d1) for d in det) < 1.0
    assert min(angle_deg(d.u, d2) for d in det) < 1.0
    assert {int(np.argmin(e)) for e in errs} == {0, 1}
    assert all(d.score >= 10 and d.sigma_u_rad > 0 and np.isnan(d.level_db) for d in det)


def test_one_source_gives_one_detection_with_its_level() -> None:
    rng = np.random.default_rng(2)
    n = FS // 2
    u = unit(-120.0, 30.0)
    front = MultiSourceFrontEnd(GEOM, full_scale_pa=20.0)
    for sig in (comb(190.0, n, rng), rng.standard_normal(n)):
        det = front.detect(render([sig], [u], 0.01, rng))
        assert len(det) == 1
        assert angle_deg(det[0].u, u) < 1.0
        assert 40.0 < det[0].level_db < 140.0


def test_silence_and_noise_give_no_source() -> None:
    rng = np.random.default_rng(3)
    front = MultiSourceFrontEnd(GEOM)
    assert front.detect(0.05 * rng.standard_normal((4, FS // 2))) == ()
    assert front.detect(np.zeros((4, FS // 4))) == ()


def test_bad_arguments_are_refused_with_the_value() -> None:
    with pytest.raises(ValueError, match="max_sources"):
        MultiSourceFrontEnd(GEOM, max_sources=0)
    with pytest.raises(ValueError, match="band"):
        MultiSourceFrontEnd(GEOM, band_hz=(100.0, 30000.0))
    with pytest.raises(ValueError, match=r"shape \(M=4"):
        MultiSourceFrontEnd(GEOM).detect(np.zeros((3, 4800)))
    with pytest.raises(ValueError, match="unit vector"):
        DirectionDetection(u=np.array([1.0, 1.0, 0.0]), sigma_u_rad=0.1, score=12.0)


def _pipe(front: MultiSourceFrontEnd | None) -> Pipeline:
    ticks = itertools.count()
    return Pipeline(GEOM, AcousticStateExtractor(RIG, FS), FixedPolicy(0.5, 1.0),
                    ClassicalLocalizer(GEOM, full_scale_pa=1.0), Tracker(),
                    clock=lambda: next(ticks) * 1e-3, multi_source=front)


def _feed(pipe: Pipeline, audio: np.ndarray) -> list[StepResult]:
    out: list[StepResult] = []
    for seq, a in enumerate(range(0, audio.shape[1], 4800)):
        out += pipe.push(AudioChunk("mmaud-rig", seq, a, 0, FS, audio[:, a:a + 4800]))
    return out + pipe.flush()


def test_the_pipeline_carries_the_second_source_and_is_unchanged_without_the_front_end(
) -> None:
    rng = np.random.default_rng(4)
    n = int(1.2 * FS)
    d1, d2 = pair_20_deg_apart()
    audio = render([comb(173.0, n, rng), 0.8 * comb(211.0, n, rng)], [d1, d2], 0.01, rng)
    off = _feed(_pipe(None), audio)
    on = _feed(_pipe(MultiSourceFrontEnd(GEOM)), audio)
    assert len(off) == len(on) > 3
    assert all(s.sources == () for s in off)
    for a, b in zip(off, on, strict=True):  # the dominant path does not see the front-end
        np.testing.assert_array_equal(a.estimate.p, b.estimate.p)
        np.testing.assert_array_equal(a.track.x, b.track.x)
        assert a.t_k == b.t_k and a.localized == b.localized
    full = [s for s in on if s.estimate.W >= 0.5 - 1e-9]
    assert full
    for s in full:  # every detection: the dominant drone's and the other's
        u_dom = s.estimate.p / np.linalg.norm(s.estimate.p)
        mine, other = (d1, d2) if angle_deg(u_dom, d1) < angle_deg(u_dom, d2) else (d2, d1)
        assert len(s.sources) == 2
        assert min(angle_deg(d.u, mine) for d in s.sources) < 1.5
        assert min(angle_deg(d.u, other) for d in s.sources) < 1.5

    placement = ArrayPlacement("mmaud-rig", east_m=5.0, north_m=-2.0, up_m=1.0, yaw_deg=90.0)
    model = UncertaintyModel("classical", coef_u=(math.log(0.02),), coef_logr=(math.log(0.3),),
                             features=("1",))
    step = full[0]
    ms = measurements_from_step(step, placement, model)
    first = measurement_from_step(step, placement, model)
    assert first is not None and len(ms) == 2
    u_dom = step.estimate.p / np.linalg.norm(step.estimate.p)
    near = min(step.sources, key=lambda d: angle_deg(d.u, u_dom))
    far = next(d for d in step.sources if d is not near)
    # the dominant measurement: the front-end's direction nearest the localizer's, with the
    # localizer's range; the other detection bearing-only
    np.testing.assert_allclose(ms[0].u, placement.dir_to_site(near.u), atol=1e-12)
    assert ms[0].sigma_u_rad == near.sigma_u_rad
    assert ms[0].source_index == 0 and ms[0].has_range and ms[0].range_m == first.range_m
    extra = ms[1]
    assert extra.source_index == 1 and not extra.has_range
    assert math.isnan(extra.range_m) and extra.sigma_log_range == math.inf
    assert extra.sigma_u_rad == far.sigma_u_rad
    np.testing.assert_allclose(extra.u, placement.dir_to_site(far.u), atol=1e-12)
    np.testing.assert_array_equal(extra.origin, placement.origin)
    assert (extra.t_k, extra.utc, extra.W) == (first.t_k, first.utc, first.W)
    plain = measurements_from_step(off[-1], placement, model)
    assert [m.source_index for m in plain] == [0]
    np.testing.assert_array_equal(plain[0].u, measurement_from_step(off[-1], placement,
                                                                    model).u)
