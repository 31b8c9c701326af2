"""Scene noise: diffuse ambient coherence sinc(k d), uncorrelated wind, levels, absence."""

from __future__ import annotations

import numpy as np
from scipy.signal import coherence

from sim_harness.world.scenes import get_scene
from sim_harness.world.simulate import SimConfig, simulate_session

FS = 48000
IDEAL_MICS = {"mic_gain_std_db": 0.0, "mic_highpass_hz": None}


def _level_db(x: np.ndarray, full_scale_pa: float) -> np.ndarray:
    return 20 * np.log10(np.sqrt(np.mean(x.astype(np.float64) ** 2, axis=-1)) * full_scale_pa
                         / 20e-6)


def test_ambient_is_diffuse_with_sinc_coherence() -> None:
    s = simulate_session(SimConfig(scene="rooftop", trajectory="none", duration_s=8.0, seed=3,
                                   sample_format="float32",
                                   scene_overrides={"wind_db": None, **IDEAL_MICS}))
    c = s.scene["speed_of_sound_m_s"]
    mics = s.geometry.mic_positions
    assert np.all(np.abs(_level_db(s.audio, s.full_scale_pa) - 52.0) < 0.5)
    for i, j in ((0, 1), (0, 2), (1, 3)):
        f, msc = coherence(s.audio[i], s.audio[j], fs=FS, nperseg=1024)
        d = np.linalg.norm(mics[i] - mics[j])
        band = (f > 60) & (f < 3000)
        expected = np.sinc(2 * f[band] * d / c) ** 2
        err = np.abs(msc[band] - expected)
        assert np.mean(err) < 0.03 and np.max(err) < 0.2, (i, j, np.mean(err), np.max(err))


def test_wind_is_uncorrelated_between_mics() -> None:
    scene = get_scene("rooftop")
    s = simulate_session(SimConfig(scene="rooftop", trajectory="none", duration_s=8.0, seed=4,
                                   sample_format="float32",
                                   scene_overrides={"ambient_db": None, **IDEAL_MICS}))
    assert np.all(np.abs(_level_db(s.audio, s.full_scale_pa) - scene.wind_db) < 0.5)
    f, msc = coherence(s.audio[0], s.audio[1], fs=FS, nperseg=4096)
    band = (f > 20) & (f < 300)
    assert np.mean(msc[band]) < 0.05


def test_absent_stretch_is_silent_and_flagged() -> None:
    s = simulate_session(SimConfig(scene="anechoic", trajectory="synthetic:hover", duration_s=3.0,
                                   seed=5, sample_format="float32", absent=((1.0, 2.0),)))
    assert s.truth is not None
    inside = (s.truth.t >= 1.0) & (s.truth.t <= 2.0)  # closed interval
    assert not s.truth.present[inside].any() and s.truth.present[~inside].all()
    quiet = s.audio[:, int(1.3 * FS):int(1.9 * FS)]  # after the arrival delay and the ramp
    loud = s.audio[:, int(2.4 * FS):int(2.9 * FS)]
    assert np.max(np.abs(quiet)) < 1e-6 < np.sqrt(np.mean(loud**2))


def test_no_drone_session_has_present_zero() -> None:
    s = simulate_session(SimConfig(scene="carpark", trajectory="none", duration_s=2.0, seed=6))
    assert s.truth is not None and not s.truth.present.any()
    assert s.scene["drone"] == "none"
    assert np.all(_level_db(s.audio, s.full_scale_pa) > 60.0)


def test_range_scaled_carpark_is_quieter_in_the_drone_band() -> None:
    near = simulate_session(SimConfig(scene="anechoic", trajectory="mmaud:M300", drone="m300",
                                      start_s=100, duration_s=1.0, seed=1,
                                      sample_format="float32"))
    far = simulate_session(SimConfig(scene="anechoic", trajectory="mmaud:M300", drone="m300",
                                     start_s=100, duration_s=1.0, seed=1, range_scale=3.0,
                                     sample_format="float32"))
    assert near.truth is not None and far.truth is not None
    np.testing.assert_allclose(far.truth.pos, 3.0 * near.truth.pos, rtol=1e-9)
    drop = _level_db(near.audio, 20.0) - _level_db(far.audio, 20.0)
    assert np.all(np.abs(drop - 20 * np.log10(3.0)) < 1.0), drop
