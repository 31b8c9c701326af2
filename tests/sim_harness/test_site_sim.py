"""Simulated sites (sim_harness.world.site_sim, layouts, `cuas sim --layout`): every array
hears the same drone from where it stands, on one clock; a layout's site session opens
array by array with the single-array reader."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from adapters.placement import ArrayPlacement
from adapters.session import read_session
from adapters.site_session import is_site_session, read_site_session, site_array_dir
from cuas.cli import main
from sim_harness.world.acoustics import speed_of_sound
from sim_harness.world.benchmarks import (
    SITE_BENCHMARKS,
    benchmark_layout,
    get_benchmark,
    materialize_benchmark,
)
from sim_harness.world.layouts import LAYOUTS, Layout, LayoutArray, get_layout, load_layout_file
from sim_harness.world.simulate import SimConfig, simulate_session
from sim_harness.world.site_sim import simulate_site, write_simulated_site

SHORT = SimConfig(scene="rooftop", drone="avata", trajectory="mmaud:Avata", start_s=40.0,
                  duration_s=1.5, seed=4)


def test_triangle_site_session_arrays_truth_and_clock_offset(tmp_path: Path) -> None:
    out = write_simulated_site(SHORT, get_layout("triangle-3"), tmp_path / "site",
                               clock_offsets={"b": 0.020})
    assert is_site_session(out)
    site = read_site_session(out)
    assert site.array_ids == ("a", "b", "c")
    assert dict(site.clock_offsets_s) == {"b": 0.020}
    assert site.truth is not None
    rms = {}
    for p in site.placements:
        one = read_session(site_array_dir(out, p.array_id))
        assert one.truth is not None and one.duration_s == pytest.approx(1.5)
        np.testing.assert_allclose(one.truth.pos, p.to_array(site.truth.pos), atol=2e-6)
        assert one.utc0.seconds_since(site.utc_start) == pytest.approx(
            0.020 if p.array_id == "b" else 0.0, abs=1e-9)
        assert one.scene["scene_params"]["ground_z_m"] == pytest.approx(-1.5 - p.up_m)
        rms[p.array_id] = float(np.sqrt(np.mean(one.audio.astype(np.float64) ** 2)))
    # array a at the origin with yaw 0 is the single-array session of the same config
    single = simulate_session(dataclasses.replace(SHORT, array_id="a"))
    np.testing.assert_array_equal(read_session(site_array_dir(out, "a")).audio,
                                  read_session(_written(single, tmp_path / "one")).audio)
    # the drone is 3-4 m from a and ~19 m from b and c: a hears it loudest
    assert rms["a"] > 2 * rms["b"] and rms["a"] > 2 * rms["c"]


def _written(session, path: Path) -> Path:
    from adapters.session import write_session

    return write_session(session, path)


def _gcc_phat_lag(x: np.ndarray, y: np.ndarray, fs: int, max_lag_s: float) -> float:
    """Seconds by which y lags x (GCC-PHAT peak with parabolic interpolation)."""
    n = 1 << int(np.ceil(np.log2(x.size + y.size)))
    cross = np.fft.rfft(y, n) * np.conj(np.fft.rfft(x, n))
    cc = np.fft.irfft(cross / (np.abs(cross) + 1e-12), n)
    m = int(max_lag_s * fs)
    cc = np.concatenate([cc[-m:], cc[:m + 1]])
    k = int(np.argmax(cc))
    a, b, c = cc[k - 1], cc[k], cc[k + 1]
    return (k - m + 0.5 * (a - c) / (a - 2 * b + c)) / fs


def test_propagation_delay_between_arrays_is_the_distance_difference_over_c(
        tmp_path: Path) -> None:
    """A drone hovering 6 m from array a and ~30 m from b: b hears it (d_b - d_a) / c later."""
    drone = np.array([3.0, 2.0, 5.0])
    csv = tmp_path / "hover.csv"
    csv.write_text("t,x,y,z\n" + "".join(f"{t},{drone[0]},{drone[1]},{drone[2]}\n"
                                         for t in (0.0, 1.0, 2.0, 3.0)))
    layout = Layout(name="pair", arrays=(LayoutArray(ArrayPlacement("a", 0.0, 0.0, 0.0, 0.0)),
                                         LayoutArray(ArrayPlacement("b", 30.0, -8.0, 2.0, 70.0))))
    cfg = SimConfig(scene="anechoic", drone="mavic2", trajectory=f"csv:{csv}", duration_s=2.5,
                    seed=9, sample_format="float32")
    site = simulate_site(cfg, layout)
    c = speed_of_sound(cfg.resolved_scene().temp_c)
    fs = cfg.fs
    worst = 0.0
    for m in range(4):
        mic_site = {p.array_id: p.to_site(site.arrays[p.array_id].geometry.mic_positions[m])
                    for p in layout.placements}
        want = (np.linalg.norm(drone - mic_site["b"]) - np.linalg.norm(drone - mic_site["a"])) / c
        assert want > 0.06  # ~25 m further: tens of ms, hundreds of samples
        got = _gcc_phat_lag(site.arrays["a"].audio[m, fs // 2:].astype(np.float64),
                            site.arrays["b"].audio[m, fs // 2:].astype(np.float64), fs, 0.2)
        worst = max(worst, abs(got - want) * fs)
    assert worst < 0.25, f"lag error {worst:.3f} samples"


def test_presets_and_site_toml_layouts(tmp_path: Path) -> None:
    assert list(LAYOUTS) == ["single", "triangle-3", "carpark-4"]
    tri = get_layout("triangle-3").placements
    sides = [np.linalg.norm(tri[i].origin[:2] - tri[j].origin[:2])
             for i, j in ((0, 1), (1, 2), (0, 2))]
    assert all(18.0 < s < 22.0 for s in sides)
    assert len({p.up_m for p in tri}) == 3 and len({p.yaw_deg for p in tri}) == 3
    quad = get_layout("carpark-4").placements
    assert [round(float(np.linalg.norm(quad[i].origin[:2] - quad[(i + 1) % 4].origin[:2])))
            for i in range(4)] == [60, 60, 60, 60]
    toml = tmp_path / "site.toml"
    toml.write_text('[site]\nname = "f"\nlat = 1.3483\nlon = 103.6831\nalt_amsl = 45.0\n'
                    '[zenoh]\nmode = "peer"\n'
                    '[[arrays]]\nid = "n1"\npreset = "mmaud-rig"\neast_m = 0.0\n'
                    '[[arrays]]\nid = "n2"\nlat = 1.3484\nlon = 103.6832\nalt_amsl = 46.0\n'
                    'yaw_deg = 30.0\nfs = 48000\n')
    lay = load_layout_file(toml)
    assert lay.name == "site" and [a.placement.array_id for a in lay.arrays] == ["n1", "n2"]
    p2 = lay.arrays[1].placement
    assert p2.east_m == pytest.approx(11.13, abs=0.01) and p2.north_m == pytest.approx(
        11.06, abs=0.01) and p2.up_m == pytest.approx(1.0, abs=1e-3) and p2.yaw_deg == 30.0


def test_cuas_sim_layout_writes_a_site_session(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "tri"
    assert main(["sim", "--layout", "triangle-3", "--drone", "avata", "--trajectory",
                 "mmaud:Avata", "--start", "30", "--duration", "1", "--clock-offset", "c=-0.5",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "site session of 3 arrays (layout triangle-3)" in err
    site = read_site_session(out)
    assert site.array_ids == ("a", "b", "c") and dict(site.clock_offsets_s) == {"c": -0.5}
    # the default layout is today's single session, byte for byte
    assert main(["sim", "--duration", "1", "--seed", "2", "--out", str(tmp_path / "d")]) == 0
    assert main(["sim", "--duration", "1", "--seed", "2", "--layout", "single",
                 "--out", str(tmp_path / "s")]) == 0
    for part in ("meta.toml", "audio.wav", "truth.csv"):
        assert (tmp_path / "d" / part).read_bytes() == (tmp_path / "s" / part).read_bytes()


@pytest.mark.parametrize("bad, says", [
    (["--layout", "hexagon-6"], "unknown layout 'hexagon-6'; choose from single, triangle-3"),
    (["--layout", "/no/such/site.toml"], "layout file /no/such/site.toml does not exist"),
    (["--layout", "BADFILE"], "[arrays][0].yaw_deg = 'north': expected a number"),
    (["--layout", "triangle-3", "--clock-offset", "q=0.1"], "layout 'triangle-3' has arrays"),
    (["--layout", "triangle-3", "--clock-offset", "b"], "expected ID=SECONDS"),
    (["--clock-offset", "a=0.1"], "--clock-offset needs a --layout of several arrays"),
    (["--layout", "triangle-3", "--array", "compact-4"], "apply to --layout single only"),
])
def test_bad_layouts_exit_2_with_one_line(tmp_path: Path, bad: list[str], says: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    badfile = tmp_path / "bad.toml"
    badfile.write_text('[[arrays]]\nid = "a"\nyaw_deg = "north"\n')
    args = [str(badfile) if a == "BADFILE" else a for a in bad]
    assert main(["sim", "--duration", "1", "--out", str(tmp_path / "x"), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cuas sim: error:") and says in err[0], err
    assert not (tmp_path / "x").exists()


def test_site_benchmarks_fly_the_single_sets_flights(tmp_path: Path) -> None:
    assert get_benchmark("rooftop-test-tri3") == get_benchmark("rooftop-test")
    assert get_benchmark("carpark-test-quad4") == get_benchmark("carpark-test")
    assert get_benchmark("rooftop-val-tri3") == get_benchmark("rooftop-val")
    assert all(c.trajectory == "none" for n in ("rooftop-absent-tri3", "rooftop-absent-val-tri3")
               for c in get_benchmark(n))
    assert {c.seed for c in get_benchmark("rooftop-absent-tri3")}.isdisjoint(
        c.seed for c in get_benchmark("rooftop-absent-val-tri3"))
    assert {c.trajectory for c in get_benchmark("carpark-val-quad4")}.isdisjoint(
        c.trajectory for c in get_benchmark("carpark-test-quad4") if c.trajectory.startswith("mm"))
    for name in SITE_BENCHMARKS:
        assert len(get_benchmark(name, quick=True)) == 2
        assert benchmark_layout(name) is not None
    assert benchmark_layout("rooftop-test") is None


def test_materialize_site_benchmark_simulates_only_missing(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # a registered site set of two 0.5 s drone-absent sessions (the real sets take minutes)
    monkeypatch.setitem(SITE_BENCHMARKS, "tiny-absent-tri3", ("triangle-3", lambda: [
        SimConfig(trajectory="none", duration_s=0.5, seed=s) for s in (1, 2)]))
    paths = materialize_benchmark("tiny-absent-tri3", tmp_path, progress=False)
    assert len(paths) == 2 and all(is_site_session(p) for p in paths)
    assert all(p.parent == tmp_path / "tiny-absent-tri3" and "triangle-3" in p.name
               for p in paths)
    site = read_site_session(paths[0], load_audio=False)
    assert site.array_ids == ("a", "b", "c")
    assert site.truth is not None and not site.truth.present.any()
    mtimes = [p.joinpath("meta.toml").stat().st_mtime_ns for p in paths]
    assert materialize_benchmark("tiny-absent-tri3", tmp_path, progress=False) == paths
    assert [p.joinpath("meta.toml").stat().st_mtime_ns for p in paths] == mtimes
