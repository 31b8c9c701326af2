"""Building blocks: fractional delay accuracy, ISO 9613-1 values, retarded time, sources."""

from __future__ import annotations

import numpy as np
import pytest

from adapters.arrays import ARRAY_PRESETS, get_array
from sim_harness.world.acoustics import air_absorption_db_per_m, fractional_read, retarded_time
from sim_harness.world.sources import DRONE_PROFILES, get_profile, synthesize_source

FS = 48000


@pytest.mark.parametrize("f", [100.0, 1000.0, 4000.0, 8000.0])
@pytest.mark.parametrize("mu", [0.1, 0.5, 0.83])
def test_fractional_read_phase_delay_error_below_001_sample(f: float, mu: float) -> None:
    n = np.arange(6000)
    x = np.sin(2 * np.pi * f * n / FS)
    pos = np.arange(100, 5800) + mu
    y = fractional_read(x, pos[None, :])[0]
    basis = np.stack([np.sin(2 * np.pi * f * pos / FS), np.cos(2 * np.pi * f * pos / FS)], 1)
    a, b = np.linalg.lstsq(basis, y, rcond=None)[0]
    assert abs(np.arctan2(b, a) / (2 * np.pi * f / FS)) < 0.01
    assert abs(np.hypot(a, b) - 1) < 0.002


def test_iso9613_matches_published_table() -> None:
    # ISO 9613-2:1996 Table 2, dB/km at octave bands 125..8000 Hz
    f = np.array([125, 250, 500, 1000, 2000, 4000, 8000], dtype=float)
    table = {(20.0, 70.0): [0.3, 1.1, 2.8, 5.0, 9.0, 22.9, 76.6],
             (10.0, 70.0): [0.4, 1.0, 1.9, 3.7, 9.7, 32.8, 117.0]}
    for (temp, rh), want in table.items():
        got = air_absorption_db_per_m(f, temp, rh) * 1000
        np.testing.assert_allclose(got, want, rtol=0.1, atol=0.06)


def test_retarded_time_of_a_moving_source() -> None:
    c = 343.0

    def pos(t: np.ndarray) -> np.ndarray:
        return np.stack([30.0 - 10.0 * t, np.zeros_like(t), np.zeros_like(t)], -1)

    t = np.linspace(0.0, 1.0, 11)
    tau, r = retarded_time(pos, np.zeros(3), t, c)
    # exact for straight approach: t = tau + (30 - 10 tau)/c
    np.testing.assert_allclose(tau, (t - 30.0 / c) / (1 - 10.0 / c), atol=1e-9)
    np.testing.assert_allclose(r, 30.0 - 10.0 * tau, atol=1e-6)


def test_arrays_are_valid_and_rig_is_not_coplanar() -> None:
    for name in ARRAY_PRESETS:
        assert get_array(name).shape[1] == 3 and get_array(name).shape[0] >= 3
    rig = get_array("mmaud-rig")
    centred = rig - rig.mean(0)
    assert np.linalg.svd(centred, compute_uv=False)[-1] > 0.05
    span = np.max(np.linalg.norm(rig[:, None] - rig[None], axis=-1))
    assert 0.5 < span < 1.0
    with pytest.raises(ValueError, match="mmaud-rig"):
        get_array("nope")


@pytest.mark.parametrize("name", sorted(DRONE_PROFILES))
def test_source_level_and_blade_pass_line(name: str) -> None:
    p = get_profile(name)
    assert 150.0 <= p.hover_bpf_hz <= 400.0 and 70.0 <= p.source_level_db <= 80.0
    ctrl = np.arange(-0.5, 2.5, 0.01)
    s = synthesize_source(p, ctrl, np.ones_like(ctrl), 0.0, 2 * FS, FS, np.random.default_rng(1))
    level = 20 * np.log10(np.sqrt(np.mean(s.signal.astype(float) ** 2)) / 20e-6)
    assert abs(level - s.level_db) < 1.5
    assert abs(s.level_db - p.source_level_db) <= p.level_jitter_db
    spec = np.abs(np.fft.rfft(s.signal * np.hanning(s.signal.size)))
    freqs = np.fft.rfftfreq(s.signal.size, 1 / FS)
    band = (freqs > 100) & (freqs < 1.5 * p.hover_bpf_hz)
    peak = freqs[band][np.argmax(spec[band])]
    assert abs(peak / p.hover_bpf_hz - 1) < 0.05  # the strongest line is the BPF
    f_whine = p.whine_order * p.hover_shaft_hz
    assert 2000.0 < f_whine < 8000.0
    near = np.abs(freqs - f_whine) < 0.03 * f_whine
    band = (freqs > 2000) & (freqs < 8000)
    assert 20 * np.log10(spec[near].max() / np.median(spec[band])) > 15.0  # a line, not noise


def test_farrow_read_matches_naive_lagrange_reference() -> None:
    from sim_harness.bench.sim import fractional_read_naive

    rng = np.random.default_rng(3)
    x = rng.standard_normal(5000).astype(np.float32)
    pos = 10.0 + rng.uniform(0, 4900, size=(4, 3000))
    np.testing.assert_allclose(fractional_read(x, pos), fractional_read_naive(x, pos), atol=2e-5)
