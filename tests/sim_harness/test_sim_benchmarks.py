"""Benchmark sets: splits by whole flight, no train/val overlap, cached materialisation."""

from __future__ import annotations

from pathlib import Path

import pytest

from adapters.session import read_session
from sim_harness.world.benchmarks import (
    BENCHMARKS,
    get_benchmark,
    materialize_benchmark,
    session_name,
    val_start_s,
)
from sim_harness.world.trajectories import load_mmaud


def _flights(name: str) -> set[str]:
    return {c.trajectory for c in get_benchmark(name) if c.trajectory.startswith("mmaud:")}


def test_splits_are_disjoint_by_flight_and_time() -> None:
    assert _flights("rooftop-train") == {"mmaud:Mavic2", "mmaud:Mavic3", "mmaud:Phantom4"}
    assert _flights("rooftop-test") == {"mmaud:Avata", "mmaud:M300"}
    assert not _flights("rooftop-train") & (_flights("rooftop-test") | _flights("carpark-test"))
    train = get_benchmark("rooftop-train")
    val = get_benchmark("rooftop-val")
    for cfg in train:
        flight = cfg.trajectory.split(":")[1]
        assert cfg.duration_s is not None
        assert cfg.start_s + cfg.duration_s <= val_start_s(flight)
    for cfg in val:
        flight = cfg.trajectory.split(":")[1]
        assert cfg.start_s == val_start_s(flight)
        assert cfg.start_s >= 0.75 * load_mmaud(flight).duration_s
    assert {c.seed for c in train}.isdisjoint({c.seed for c in val})
    assert len({c.seed for c in train if c.trajectory == "mmaud:Mavic2"}) >= 2
    assert all(c.scene == "carpark" for c in get_benchmark("carpark-test"))


def test_names_are_deterministic_and_unique() -> None:
    by_name: dict[str, object] = {}
    for n in BENCHMARKS:
        cfgs = get_benchmark(n)
        names = [session_name(c) for c in cfgs]
        assert len(names) == len(set(names)), n
        for name, cfg in zip(names, cfgs, strict=True):
            # a name shared by two sets (rooftop-train-aug contains rooftop-train) is one config
            assert by_name.setdefault(name, cfg) == cfg
    names = [session_name(c) for n in BENCHMARKS for c in get_benchmark(n)]
    assert names == [session_name(c) for n in BENCHMARKS for c in get_benchmark(n)]


def test_training_augmentation_stays_on_training_flights() -> None:
    train = get_benchmark("rooftop-train")
    aug = get_benchmark("rooftop-train-aug")
    assert set(map(session_name, train)) <= set(map(session_name, aug))
    test_traj = {c.trajectory for c in get_benchmark("rooftop-test")}
    for c in aug:
        assert c.trajectory not in test_traj
        if c.trajectory.startswith("mmaud:"):
            flight = c.trajectory.split(":", 1)[1]
            assert c.start_s + (c.duration_s or 0.0) <= val_start_s(flight) + 1e-9
    assert {c.rotate_deg for c in aug} >= {0.0, 72.0, 144.0, 216.0, 288.0}


def test_unknown_level_sets_only_widen_the_level_jitter() -> None:
    from sim_harness.world.benchmarks import UNKNOWN_LEVEL_JITTER_DB

    for base, lvl in (("rooftop-train-aug", "rooftop-train-lvl"),
                      ("rooftop-val", "rooftop-val-lvl")):
        a, b = get_benchmark(base), get_benchmark(lvl)
        assert len(a) == len(b)
        for ca, cb in zip(a, b, strict=True):
            assert cb.resolved_drone().level_jitter_db == UNKNOWN_LEVEL_JITTER_DB
            assert ca.resolved_drone().level_jitter_db < UNKNOWN_LEVEL_JITTER_DB
            assert (ca.trajectory, ca.start_s, ca.duration_s, ca.seed, ca.rotate_deg) == \
                (cb.trajectory, cb.start_s, cb.duration_s, cb.seed, cb.rotate_deg)
            assert session_name(ca) != session_name(cb)


def test_leave_one_drone_out_split() -> None:
    from sim_harness.world.benchmarks import LODO_DRONE

    train, val = get_benchmark("rooftop-train-lodo"), get_benchmark("rooftop-val-lodo")
    assert train and val
    assert LODO_DRONE not in {c.drone for c in train}
    assert {c.drone for c in val} == {LODO_DRONE}
    assert set(map(session_name, train)) < set(map(session_name, get_benchmark("rooftop-train")))
    assert set(map(session_name, val)) < set(map(session_name, get_benchmark("rooftop-val")))


def test_unknown_benchmark() -> None:
    with pytest.raises(ValueError, match="rooftop-train"):
        get_benchmark("nope")


def test_materialize_quick_simulates_only_missing(tmp_path: Path) -> None:
    paths = materialize_benchmark("rooftop-val", tmp_path, quick=True, progress=False)
    assert len(paths) == 2
    stamps = [(p / "audio.wav").stat().st_mtime_ns for p in paths]
    for p, cfg in zip(paths, get_benchmark("rooftop-val", quick=True), strict=True):
        s = read_session(p, load_audio=False)
        assert s.scene["start_s"] == cfg.start_s and s.scene["duration_s"] == 20.0
    again = materialize_benchmark("rooftop-val", tmp_path, quick=True, progress=False)
    assert again == paths
    assert [(p / "audio.wav").stat().st_mtime_ns for p in paths] == stamps


def test_rotated_trajectory_keeps_height_range_and_speed() -> None:
    import numpy as np

    traj = load_mmaud("Mavic2")
    rot = traj.rotated(72.0)
    np.testing.assert_allclose(rot.pos[:, 2], traj.pos[:, 2])
    np.testing.assert_allclose(np.linalg.norm(rot.pos, axis=1), np.linalg.norm(traj.pos, axis=1))
    az0 = np.arctan2(traj.pos[:, 1], traj.pos[:, 0])
    az1 = np.arctan2(rot.pos[:, 1], rot.pos[:, 0])
    np.testing.assert_allclose(np.angle(np.exp(1j * (az1 - az0))), np.radians(72.0), atol=1e-9)


def test_level_sweep_sets_are_the_same_flights_at_five_levels() -> None:
    from sim_harness.world.benchmarks import LEVEL_SWEEP_DB

    for base, swept in (("rooftop-train", "rooftop-train-levels"),
                        ("rooftop-val", "rooftop-val-levels")):
        a, b = get_benchmark(base), get_benchmark(swept)
        assert len(b) == len(LEVEL_SWEEP_DB) * len(a)
        for i, ca in enumerate(a):
            copies = b[i * len(LEVEL_SWEEP_DB):(i + 1) * len(LEVEL_SWEEP_DB)]
            levels = [c.resolved_drone().source_level_db - ca.resolved_drone().source_level_db
                      for c in copies]
            assert levels == pytest.approx(list(LEVEL_SWEEP_DB))
            assert {(c.trajectory, c.start_s, c.duration_s, c.seed) for c in copies} == \
                {(ca.trajectory, ca.start_s, ca.duration_s, ca.seed)}
            assert session_name(copies[LEVEL_SWEEP_DB.index(0.0)]) == session_name(ca)
        assert len(set(map(session_name, b))) == len(b)


def test_rotated_validation_is_the_validation_spans_turned_about_z() -> None:
    from sim_harness.world.benchmarks import AUG_ROTATIONS_DEG

    val, rot = get_benchmark("rooftop-val"), get_benchmark("rooftop-val-rot")
    assert len(rot) == len(AUG_ROTATIONS_DEG) * len(val)
    assert {c.rotate_deg for c in rot} == set(AUG_ROTATIONS_DEG)
    spans = {(c.trajectory, c.start_s, c.duration_s, c.seed) for c in val}
    assert {(c.trajectory, c.start_s, c.duration_s, c.seed) for c in rot} == spans
    assert len(set(map(session_name, rot))) == len(rot)


def test_novel_type_sets_fly_the_training_spans_with_types_no_profile_has() -> None:
    from sim_harness.world.sources import (
        DRONE_PROFILES,
        NOVEL_TYPE_BLADES,
        NOVEL_TYPE_PRIOR,
        novel_drone_overrides,
    )

    assert novel_drone_overrides(7) == novel_drone_overrides(7)  # seeded
    assert novel_drone_overrides(7) != novel_drone_overrides(8)
    train, val = get_benchmark("rooftop-train-types"), get_benchmark("rooftop-val-types")
    spans_train = {(c.trajectory, c.start_s, c.duration_s) for c in get_benchmark("rooftop-train")}
    spans_val = {(c.trajectory, c.start_s, c.duration_s) for c in get_benchmark("rooftop-val")}
    assert {(c.trajectory, c.start_s, c.duration_s) for c in train} == spans_train
    assert {(c.trajectory, c.start_s, c.duration_s) for c in val} == spans_val
    profiles = [c.resolved_drone() for c in train + val]
    names = [p.name for p in profiles]
    assert len(set(names)) == len(names) == 18 + 12  # one type per session, none shared
    assert not set(names) & set(DRONE_PROFILES)
    for p in profiles:
        assert p.n_blades in NOVEL_TYPE_BLADES
        for k, (lo, hi) in NOVEL_TYPE_PRIOR.items():
            assert lo <= getattr(p, k) <= hi, (p.name, k)
    assert len(set(map(session_name, train + val))) == len(train) + len(val)
