"""Range from the ground reflection: synthetic direct + image fields, the fusion with a prior,
the classical localizer and the site config that switch it on."""

from __future__ import annotations

import numpy as np
import pytest

from adapters.types import ArrayGeometry
from gcs_plugin.acoustic.localizer import ClassicalLocalizer
from gcs_plugin.acoustic.reflection_ranging import (
    ReflectionFusion,
    ReflectionRanger,
    ReflectorSite,
    site_from_scene,
    speed_of_sound,
)
from gcs_plugin.acoustic.registry import REFLECTION_LOCALIZER, LocalizerSpec, make_localizer

FS = 48_000
RIG = np.array([[0.3, 0.3, 0.1], [-0.3, 0.3, -0.1], [-0.3, -0.3, 0.1], [0.3, -0.3, -0.1]])
SITE = ReflectorSite(plane_z_m=-1.5, speed_of_sound_m_s=speed_of_sound(20.0))
FUSION = ReflectionFusion(width_scale=0.25, delay_sigma_m=0.01)


def direct_and_image(src: np.ndarray, n: int, rng: np.random.Generator, rho: float = 0.8,
                     snr_db: float = 30.0) -> np.ndarray:
    """(M, n) float32: white noise from src (3,) m, 1/r spreading, plus its image in the plane
    z = -1.5 m with coefficient rho, plus independent noise at snr_db below the direct path at
    the array (exact fractional delays in the frequency domain)."""
    pad = 8192
    c = SITE.speed_of_sound_m_s
    S = np.fft.rfft(rng.standard_normal(n + pad))
    f = np.fft.rfftfreq(n + pad, 1 / FS)
    img = src.copy()
    img[2] = 2 * SITE.plane_z_m - img[2]
    x = []
    for m in RIG:
        d, e = np.linalg.norm(src - m), np.linalg.norm(img - m)
        spec = S * (np.exp(-2j * np.pi * f * d / c) / d + rho * np.exp(-2j * np.pi * f * e / c) / e)
        x.append(np.fft.irfft(spec, n + pad)[pad // 2: pad // 2 + n])
    out = np.array(x)
    noise = rng.standard_normal(out.shape) / np.linalg.norm(src) * 10 ** (-snr_db / 20)
    return (0.01 * (out + noise)).astype(np.float32)


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def test_speed_of_sound_and_site_validation() -> None:
    assert speed_of_sound(20.0) == pytest.approx(343.2, abs=0.1)
    assert speed_of_sound(0.0) == pytest.approx(331.3)
    with pytest.raises(ValueError, match="temperature"):
        speed_of_sound(80.0)
    with pytest.raises(ValueError, match="below the array"):
        ReflectorSite(plane_z_m=1.0, speed_of_sound_m_s=343.0)
    with pytest.raises(ValueError, match="speed_of_sound"):
        ReflectorSite(plane_z_m=-1.5, speed_of_sound_m_s=34.3)
    with pytest.raises(ValueError, match="width_scale"):
        ReflectionFusion(width_scale=0.0)


@pytest.mark.parametrize("src", [(6.0, 4.0, 5.0), (-12.0, 3.0, 6.0), (2.0, -15.0, 9.0)])
def test_fix_finds_the_range_that_the_level_cannot(src: tuple) -> None:
    p = np.array(src)
    x = direct_and_image(p, FS // 2, np.random.default_rng(1))
    ranger = ReflectionRanger(RIG, FS, SITE)
    r_true = float(np.linalg.norm(p))
    fix = ranger.fuse(x, unit(p), r_prior=2.0 * r_true, sigma_logr=0.3, fusion=FUSION)
    assert fix.fix_range_m == pytest.approx(r_true, rel=0.05)
    assert fix.range_m == pytest.approx(r_true, rel=0.15)  # the prior was 100 % off
    assert fix.fix_weight > 0.7
    assert np.linalg.norm(fix.position - p) < 0.15 * r_true


def test_a_fix_below_the_minimum_score_is_not_used() -> None:
    p = np.array([6.0, 4.0, 5.0])
    x = direct_and_image(p, FS // 2, np.random.default_rng(5))
    ranger = ReflectionRanger(RIG, FS, SITE)
    used = ranger.fuse(x, unit(p), r_prior=20.0, sigma_logr=0.3, fusion=FUSION)
    strict = ReflectionFusion(FUSION.width_scale, FUSION.delay_sigma_m, min_peak_score=0.99)
    unused = ranger.fuse(x, unit(p), r_prior=20.0, sigma_logr=0.3, fusion=strict)
    assert used.peak_score < 0.99 and used.fix_weight > 0.7
    assert unused.fix_weight == 0.0 and unused.range_m == pytest.approx(20.0)
    with pytest.raises(ValueError, match="min_peak_score"):
        ReflectionFusion(0.25, 0.01, min_peak_score=-1.0)


def test_far_away_the_prior_decides() -> None:
    # at 150 m the path difference changes by < 0.1 mm per metre of range: no range in it
    p = np.array([140.0, 30.0, 40.0])
    x = direct_and_image(p, FS // 2, np.random.default_rng(2))
    ranger = ReflectionRanger(RIG, FS, SITE)
    assert ranger.delay_slope(p) < 1e-3 < ranger.delay_slope(p / 20)
    fix = ranger.fuse(x, unit(p), r_prior=100.0, sigma_logr=0.3, fusion=FUSION)
    assert fix.fix_weight < 0.5
    assert 80.0 < fix.range_m < 160.0


def test_bad_input() -> None:
    p = np.array([6.0, 4.0, 5.0])
    x = direct_and_image(p, FS // 2, np.random.default_rng(3))
    ranger = ReflectionRanger(RIG, FS, SITE)
    with pytest.raises(ValueError, match="M=4"):
        ranger.correlations(np.zeros((3, 4800), np.float32))
    with pytest.raises(ValueError, match="r_prior"):
        ranger.fuse(x, unit(p), r_prior=-1.0, sigma_logr=0.3, fusion=FUSION)
    with pytest.raises(ValueError, match="band_hz"):
        ReflectionRanger(RIG, FS, SITE, band_hz=(400.0, 30000.0))


def test_site_from_scene() -> None:
    params = {"ground_z_m": -1.5, "temp_c": 30.0, "reflection_coeff": 0.8}
    site = site_from_scene({"scene_params": params})
    assert site == ReflectorSite(-1.5, speed_of_sound(30.0))
    assert site_from_scene({"scene_params": {**params, "reflection_coeff": 0.0}}) is None
    assert site_from_scene({}) is None


def test_classical_localizer_with_reflector_beats_a_wrong_level() -> None:
    geom = ArrayGeometry(RIG, FS, "rig1")
    rng = np.random.default_rng(4)
    errs_level, errs_refl = [], []
    for src in [(6.0, 4.0, 5.0), (-9.0, 3.0, 4.0), (3.0, -11.0, 7.0)]:
        p = np.array(src)
        x = direct_and_image(p, FS // 2, rng)
        plain = ClassicalLocalizer(geom, full_scale_pa=20.0, c=SITE.speed_of_sound_m_s)
        refl = make_localizer(LocalizerSpec(REFLECTION_LOCALIZER, reflector=SITE), geom,
                              full_scale_pa=20.0)
        assert isinstance(refl, ClassicalLocalizer) and refl.c == SITE.speed_of_sound_m_s
        errs_level.append(np.linalg.norm(plain.localize(x, 1.0) - p))
        errs_refl.append(np.linalg.norm(refl.localize(x, 1.0) - p))
    assert max(errs_refl) < 1.0 < 2.0 < min(errs_level)
    # silence does not crash it (the live loop warms up on zeros)
    out = refl.localize(np.zeros((4, FS // 10), np.float32), 1.0)
    assert out.shape == (3,) and np.all(np.isfinite(out))
    with pytest.raises(ValueError, match="classical localizer only"):
        LocalizerSpec("onnx", reflector=SITE)
    # classical never uses the reflection; classical+refl needs one
    with pytest.raises(ValueError, match="name classical\\+refl"):
        LocalizerSpec("classical", reflector=SITE)
    with pytest.raises(ValueError, match="needs a reflecting plane"):
        make_localizer(REFLECTION_LOCALIZER, geom)
    # the one parse of a choice: an explicit plane only for classical+refl, the site's plane
    # used by classical+refl and ignored by the others
    with pytest.raises(ValueError, match="is for classical\\+refl only; 'classical'"):
        LocalizerSpec.parse("classical", reflector=SITE)
    assert LocalizerSpec.parse("classical", site_reflector=SITE).reflector is None
    assert LocalizerSpec.parse(REFLECTION_LOCALIZER, site_reflector=SITE).reflector == SITE
    other = ReflectorSite(-2.0, SITE.speed_of_sound_m_s)
    assert LocalizerSpec.parse(REFLECTION_LOCALIZER, reflector=other,
                               site_reflector=SITE).reflector == other
    with pytest.raises(ValueError, match="unknown localizer 'nosuch'"):
        LocalizerSpec.parse("nosuch")


def test_site_config_reflector_keys() -> None:
    import tomllib

    from gcs_plugin.app.config import EXAMPLE_TOML, parse_config

    def with_keys(extra: str) -> dict:
        return tomllib.loads(EXAMPLE_TOML.replace('preset = "mmaud-rig"',
                                                  'preset = "mmaud-rig"\n' + extra, 1))

    cfg = parse_config(with_keys("reflector_z_m = -1.5\nair_temp_c = 20.0"))
    assert cfg.arrays[0].reflector == ReflectorSite(-1.5, speed_of_sound(20.0))
    assert parse_config(with_keys("")).arrays[0].reflector is None
    with pytest.raises(ValueError, match="go together"):
        parse_config(with_keys("reflector_z_m = -1.5"))
    with pytest.raises(ValueError, match="reflector_z_m"):
        parse_config(with_keys("reflector_z_m = 2.0\nair_temp_c = 20.0"))
    refl = with_keys("reflector_z_m = -1.5\nair_temp_c = 20.0")
    refl["models"]["localizer"] = REFLECTION_LOCALIZER
    assert parse_config(refl).models.localizer == REFLECTION_LOCALIZER
    bare = with_keys("")
    bare["models"]["localizer"] = REFLECTION_LOCALIZER
    with pytest.raises(ValueError, match=r"\[arrays\]\[0\] \('rig1'\) has none"):
        parse_config(bare)


def test_live_pipeline_takes_the_arrays_reflector() -> None:
    from gcs_plugin.app.config import ModelsConfig
    from gcs_plugin.app.live import build_pipeline

    geom = ArrayGeometry(RIG, FS, "rig1")
    with_refl = build_pipeline(geom, ModelsConfig(localizer=REFLECTION_LOCALIZER), 20.0,
                               reflector=SITE)
    plain = build_pipeline(geom, ModelsConfig(localizer="classical"), 20.0, reflector=SITE)
    assert isinstance(with_refl.localizer, ClassicalLocalizer)
    assert isinstance(plain.localizer, ClassicalLocalizer)
    # classical never uses the array's reflector, even when site.toml gives one
    assert with_refl.localizer.reflector == SITE and plain.localizer.reflector is None
    # nor can the onnx localizer: the array's reflector is then left out, not an error
    onnx = build_pipeline(geom, ModelsConfig(localizer="onnx"), 20.0, reflector=SITE)
    assert not isinstance(onnx.localizer, ClassicalLocalizer)
