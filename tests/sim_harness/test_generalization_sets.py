"""The generalization sets: domain-randomized training/validation (randomization.py, the
clock offset of SimConfig) and the held-out synthesis style (alt_synthesis.py)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from adapters.session import read_session
from gcs_plugin.acoustic.localizer import ClassicalLocalizer
from sim_harness.world.alt_synthesis import ALT_SYNTHESIS_VERSION, AltSimConfig, simulate_alt
from sim_harness.world.benchmarks import (
    get_benchmark,
    materialize_benchmark,
    session_name,
    val_start_s,
)
from sim_harness.world.randomization import (
    DR_CLOCK_PPM,
    DR_DRONE_PRIOR,
    DR_SCENE_PRIOR,
    draw_overrides,
)
from sim_harness.world.simulate import SimConfig, simulate_session


def test_draws_are_seeded_and_inside_their_bounds() -> None:
    assert draw_overrides(7) == draw_overrides(7)
    assert draw_overrides(7) != draw_overrides(8)
    for seed in range(40):
        drone, scene, ppm, rot = draw_overrides(seed)
        for k, (lo, hi) in DR_DRONE_PRIOR.items():
            assert lo <= drone[k] <= hi, (k, drone[k])
        for k, (lo, hi) in DR_SCENE_PRIOR.items():
            assert lo <= scene[k] <= hi, (k, scene[k])
        assert abs(ppm) <= DR_CLOCK_PPM and 0 <= rot < 360
        assert drone["n_blades"] in (2, 3)
        SimConfig(drone="mavic2", drone_overrides=drone, scene_overrides=scene,
                  clock_offset_ppm=ppm).resolved_drone()


def test_dr_sets_fly_only_training_drones_and_spans() -> None:
    train = get_benchmark("rooftop-train-dr")
    val = get_benchmark("rooftop-val-dr")
    assert {c.drone for c in train + val} <= {"mavic2", "mavic3", "phantom4"}
    for c in train:
        if c.trajectory.startswith("mmaud:"):
            assert c.duration_s is not None
            assert c.start_s + c.duration_s <= val_start_s(c.trajectory.split(":")[1])
    for c in val:
        assert c.start_s == val_start_s(c.trajectory.split(":")[1])
    seeds = [c.seed for c in train + val]
    assert len(set(seeds)) == len(seeds)
    assert len({session_name(c) for c in train}) == len(train)
    # every session is its own world
    assert len({c.scene_overrides["temp_c"] for c in train}) == len(train)
    assert len({c.drone_overrides["hover_bpf_hz"] for c in train}) > len(train) // 2


def test_clock_offset_moves_the_audio_not_the_truth() -> None:
    base = SimConfig(scene="anechoic", drone="mavic2", trajectory="synthetic:pass",
                     duration_s=4.0, seed=3)
    a = simulate_session(base)
    b = simulate_session(dataclasses.replace(base, clock_offset_ppm=500.0))
    assert a.truth is not None and b.truth is not None
    np.testing.assert_array_equal(a.truth.pos, b.truth.pos)
    assert not np.array_equal(a.audio, b.audio)
    assert b.scene["clock_offset_ppm"] == 500.0 and "clock_offset_ppm" not in a.scene
    # a config without an offset keeps its name (and bytes)
    assert session_name(base) == session_name(dataclasses.replace(base, clock_offset_ppm=0.0))
    assert session_name(base) != session_name(dataclasses.replace(base, clock_offset_ppm=1.0))
    with pytest.raises(ValueError, match="clock_offset_ppm"):
        SimConfig(clock_offset_ppm=5000.0)


def test_alt_style_is_the_test_flights_through_other_physics() -> None:
    alt = get_benchmark("rooftop-test-alt")
    test = get_benchmark("rooftop-test")
    assert all(isinstance(c, AltSimConfig) for c in alt)
    assert [(c.drone, c.trajectory, c.seed) for c in alt] == [
        (c.drone, c.trajectory, c.seed) for c in test]
    assert {session_name(c) for c in alt}.isdisjoint({session_name(c) for c in test})


def test_alt_session_same_format_other_signal_and_localizable(tmp_path: Path) -> None:
    cfg = AltSimConfig(drone="avata", trajectory="mmaud:Avata", start_s=40.0, duration_s=3.0,
                       seed=9)
    s = simulate_alt(cfg)
    ref = simulate_session(SimConfig(**{f.name: getattr(cfg, f.name)
                                        for f in dataclasses.fields(SimConfig)}))
    assert s.audio.shape == ref.audio.shape and s.fs == ref.fs
    assert s.full_scale_pa == ref.full_scale_pa
    np.testing.assert_array_equal(s.geometry.mic_positions, ref.geometry.mic_positions)
    assert s.scene["synthesis"] == ALT_SYNTHESIS_VERSION
    assert s.truth is not None and ref.truth is not None
    np.testing.assert_allclose(s.truth.pos, ref.truth.pos)
    # other physics: the waveforms are unrelated, the levels of the same order
    corr = np.corrcoef(s.audio[0], ref.audio[0])[0, 1]
    assert abs(corr) < 0.2
    lv = 20 * np.log10(np.std(s.audio) / np.std(ref.audio))
    assert -8.0 < lv < 8.0
    # deterministic
    np.testing.assert_array_equal(simulate_alt(cfg).audio, s.audio)
    # and a drone the classical localizer finds (direction within a few degrees)
    loc = ClassicalLocalizer(s.geometry, full_scale_pa=s.full_scale_pa)
    k = 15
    t = s.truth.t[k]
    n = int(0.5 * s.fs)
    a0 = int(t * s.fs - n / 2)
    p = loc.localize(s.audio[:, a0:a0 + n], 1.0)
    g = s.truth.pos[k]
    cos = float(p @ g / (np.linalg.norm(p) * np.linalg.norm(g)))
    assert np.degrees(np.arccos(min(cos, 1.0))) < 5.0


def test_materialize_writes_alt_sessions(tmp_path: Path) -> None:
    dirs = materialize_benchmark("rooftop-test-alt", tmp_path, quick=True, progress=False)
    assert len(dirs) == 2
    s = read_session(dirs[0], load_audio=False)
    assert s.scene["synthesis"] == ALT_SYNTHESIS_VERSION
