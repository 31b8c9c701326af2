"""Sessions of several drones: cuas sim with repeated --drone/--trajectory or --scenario,
single arrays and sites, the truth's drone column, the benchmarks of several drones."""

from __future__ import annotations

import filecmp

import numpy as np
import pytest

from adapters.session import read_session
from adapters.site_session import read_site_session
from cuas.cli import main
from sim_harness.world.benchmarks import get_benchmark, materialize_benchmark
from sim_harness.world.scenario import load_scenario
from sim_harness.world.simulate import DroneSpec, SimConfig, simulate_session
from sim_harness.world.trajectories import load_mmaud

PAIR = ["--drone", "avata", "--trajectory", "mmaud:Avata",
        "--drone", "m300", "--trajectory", "mmaud:M300"]


def test_two_drones_on_one_array_have_their_own_truth_rows_and_sound(tmp_path):
    out = tmp_path / "pair"
    assert main(["sim", "--scene", "anechoic", *PAIR, "--start", "30", "--start", "40",
                 "--duration", "1.5", "--fs", "16000", "--out", str(out)]) == 0
    s = read_session(out)
    assert (out / "truth.csv").read_text().splitlines()[0] == "t,x,y,z,present,drone"
    assert s.truth.drones == (0, 1)
    for i, (flight, start) in enumerate((("Avata", 30.0), ("M300", 40.0))):
        d = s.truth.for_drone(i)
        np.testing.assert_allclose(d.pos, load_mmaud(flight).position(start + d.t), atol=1e-5)
    assert [r["drone"] for r in s.scene["drones"]] == ["avata", "m300"]
    # the sum of both: the pair's audio minus the Avata's alone holds the M300's comb
    # (blade-pass 150 Hz), not the Avata's (380 Hz)
    alone = simulate_session(SimConfig(scene="anechoic", drone="avata",
                                       trajectory="mmaud:Avata", start_s=30.0,
                                       duration_s=1.5, fs=16000))
    rest = s.audio[0].astype(np.float64) - alone.audio[0]
    spec = np.abs(np.fft.rfft(rest)) ** 2
    f = np.fft.rfftfreq(rest.size, 1 / 16000)

    def band(f0: float) -> float:
        return float(spec[(f > f0 - 12) & (f < f0 + 12)].sum())

    assert band(150.0) > 30 * band(380.0)


def test_one_drone_writes_the_same_files_by_flags_or_by_scenario(tmp_path):
    (tmp_path / "one.toml").write_text(
        '[[drones]]\nprofile = "phantom4"\ntrajectory = "mmaud:Phantom4"\nstart_s = 12.0\n')
    common = ["--scene", "rooftop", "--duration", "1", "--fs", "16000", "--seed", "3"]
    assert main(["sim", *common, "--drone", "phantom4", "--trajectory", "mmaud:Phantom4",
                 "--start", "12", "--out", str(tmp_path / "flags")]) == 0
    assert main(["sim", *common, "--scenario", str(tmp_path / "one.toml"),
                 "--out", str(tmp_path / "file")]) == 0
    names = ["meta.toml", "audio.wav", "truth.csv"]
    match, mismatch, errors = filecmp.cmpfiles(tmp_path / "flags", tmp_path / "file", names,
                                               shallow=False)
    assert match == names, (mismatch, errors)
    assert (tmp_path / "flags" / "truth.csv").read_text().startswith("t,x,y,z,present\n")


def test_a_scenario_sets_each_drones_level_start_and_rotation(tmp_path):
    (tmp_path / "s.toml").write_text(
        '[[drones]]\nprofile = "mavic2"\ntrajectory = "mmaud:Mavic2"\nlevel_db = 70.0\n'
        '[[drones]]\nprofile = "mavic3"\ntrajectory = "mmaud:Mavic3"\nstart_s = 20.0\n'
        'rotate_deg = 90.0\nlevel_db = 85.0\n')
    drones = load_scenario(tmp_path / "s.toml")
    assert drones[1] == DroneSpec(drone="mavic3", trajectory="mmaud:Mavic3", start_s=20.0,
                                  rotate_deg=90.0, level_db=85.0)
    assert main(["sim", "--scene", "anechoic", "--scenario", str(tmp_path / "s.toml"),
                 "--duration", "1", "--fs", "16000", "--out", str(tmp_path / "o")]) == 0
    s = read_session(tmp_path / "o", load_audio=False)
    d1 = s.truth.for_drone(1)
    np.testing.assert_allclose(d1.pos, load_mmaud("Mavic3").rotated(90.0).position(20.0 + d1.t),
                               atol=1e-5)
    lv = [r["source_level_db"] for r in s.scene["drones"]]
    jitter = 3.0  # the profiles' per-session level jitter, +-3 dB
    assert abs(lv[0] - 70.0) <= jitter and abs(lv[1] - 85.0) <= jitter


@pytest.mark.parametrize("args, message", [
    (["--drone", "avata", "--drone", "m300", "--trajectory", "mmaud:Avata"],
     "2 --drone and 1 --trajectory"),
    ([*PAIR, "--start", "1", "--start", "2", "--start", "3"], "3 --start for 2 drones"),
    (["--scenario", "S", "--drone", "avata"], "drop --drone"),
    ([*PAIR[:4], "--drone", "m300", "--trajectory", "none"], "cannot be one of 2 drones"),
    ([*PAIR, "--start", "0", "--start", "300"], "start 300.0 s is past the end of mmaud:M300"),
])
def test_bad_drone_arguments_are_named(tmp_path, capsys, args, message):
    (tmp_path / "S").write_text('[[drones]]\nprofile = "avata"\ntrajectory = "mmaud:Avata"\n')
    args = [str(tmp_path / "S") if a == "S" else a for a in args]
    assert main(["sim", *args, "--duration", "1", "--out", str(tmp_path / "o")]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o" / "audio.wav").exists()


def test_a_scenario_with_an_unknown_key_is_named(tmp_path):
    (tmp_path / "s.toml").write_text('[[drones]]\nprofile = "avata"\ntrajectory = "mmaud:A"\n'
                                     'speed = 3\n')
    with pytest.raises(ValueError, match=r"drone 1: unknown key\(s\) \['speed'\]"):
        load_scenario(tmp_path / "s.toml")


def test_a_site_hears_both_drones_and_its_truth_has_the_drone_column(tmp_path):
    out = tmp_path / "site"
    assert main(["sim", "--layout", "triangle-3", "--scene", "anechoic", *PAIR,
                 "--start", "30", "--duration", "1", "--fs", "16000", "--out", str(out)]) == 0
    site = read_site_session(out, load_audio=False)
    assert site.truth.drones == (0, 1)
    for p in site.placements:
        tr = site.arrays[p.array_id].truth
        assert tr.drones == (0, 1)
        for i in (0, 1):  # every array's truth is the site's, in its own frame
            np.testing.assert_allclose(p.to_site(tr.for_drone(i).pos),
                                       site.truth.for_drone(i).pos, atol=1e-4)
    assert [r["drone"] for r in site.scene["drones"]] == ["avata", "m300"]


def test_the_benchmarks_of_several_drones(tmp_path):
    for name, n in (("rooftop-test-pair", 2), ("rooftop-test-tri3-pair", 2),
                    ("rooftop-test-tri3-trio", 3), ("rooftop-val-pair", 2),
                    ("rooftop-val-tri3-pair", 2)):
        for quick in (False, True):
            cfgs = get_benchmark(name, quick)
            assert len(cfgs) == 2 and all(1 + len(c.extra_drones) == n for c in cfgs)
    val = get_benchmark("rooftop-val-pair")
    assert {c.drone for c in val} | {d.drone for c in val for d in c.extra_drones} <= {
        "mavic2", "mavic3", "phantom4"}
    paths = materialize_benchmark("rooftop-test-pair", tmp_path, quick=True, progress=False)
    for p in paths:
        s = read_session(p, load_audio=False)
        assert s.truth.drones == (0, 1) and s.scene["duration_s"] == 20.0
        a, b = s.truth.for_drone(0).pos, s.truth.for_drone(1).pos
        assert np.linalg.norm(a - b, axis=1).min() > 0.5  # two drones, not one twice
