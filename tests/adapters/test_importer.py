"""`cuas import`: recordings -> sessions; the round trip sim -> WAV/FLAC/mono files ->
import -> replay gives the same tracks; mismatched files are refused with one line."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from adapters.clock import Utc
from adapters.session import Site, read_session
from cuas.cli import main as cuas
from gcs_plugin.cues.geo import enu_to_geodetic

# columns of tracks.csv that do not depend on the measured compute time L_i
TIMING_FREE = ["t_k", "W", "alpha", "Q", "D", "C_clo", "xi_bar", "x_hat", "y_hat", "z_hat",
               "x", "y", "z", "vx", "vy", "vz", "status", "x_gt", "y_gt", "z_gt", "utc_k"]


def _tracks(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return [{k: r[k] for k in TIMING_FREE if k in r} for r in csv.DictReader(fh)]


@pytest.fixture(scope="module")
def sim_session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "s"
    assert cuas(["sim", "--scene", "rooftop", "--array", "respeaker-usb", "--fs", "16000",
                 "--trajectory", "mmaud:Mavic2", "--start", "30", "--duration", "4",
                 "--seed", "1", "--out", str(out)]) == 0
    assert cuas(["replay", str(out), "--out", str(out / "rep")]) == 0
    return out


@pytest.mark.parametrize("form", ["flac", "rf64", "mono", "device6"])
def test_round_trip_replays_to_the_same_tracks(sim_session: Path, tmp_path: Path,
                                               form: str) -> None:
    pcm, fs = sf.read(sim_session / "audio.wav", dtype="int16", always_2d=True)
    if form == "flac":
        files = [tmp_path / "rec.flac"]
        sf.write(files[0], pcm, fs, subtype="PCM_16", format="FLAC")
    elif form == "rf64":
        files = [tmp_path / "rec.wav"]
        sf.write(files[0], pcm, fs, subtype="PCM_16", format="RF64")
    elif form == "mono":
        files = [tmp_path / f"mic{i}.wav" for i in range(pcm.shape[1])]
        for i, f in enumerate(files):
            sf.write(f, pcm[:, i], fs, subtype="PCM_16")
    else:  # what the ReSpeaker's 6-channel firmware records: processed, 4 mics, playback
        files = [tmp_path / "respeaker6.wav"]
        dev = np.zeros((pcm.shape[0], 6), np.int16)
        dev[:, 0] = pcm[:, 0] // 2
        dev[:, 1:5] = pcm
        dev[:, 5] = 1234
        sf.write(files[0], dev, fs, subtype="PCM_16")
    out = tmp_path / "imported"
    assert cuas(["import", *map(str, files), "--array", "respeaker-usb", "--out", str(out),
                 "--truth", str(sim_session / "truth.csv"), "--site",
                 "ntu,1.3483,103.6831,20.0,0"]) == 0
    s = read_session(out)
    orig = read_session(sim_session)
    np.testing.assert_array_equal(s.audio, orig.audio)
    assert s.sample_format == "int16" and s.geometry.array_id == "respeaker-usb"
    np.testing.assert_allclose(s.truth.pos, orig.truth.pos, atol=1e-6)
    assert cuas(["replay", str(out), "--out", str(out / "rep")]) == 0
    got, want = _tracks(out / "rep" / "tracks.csv"), _tracks(sim_session / "rep" / "tracks.csv")
    assert len(got) == len(want) > 30
    assert got == want


def test_truth_in_utc_and_wgs84_lands_in_the_array_frame(tmp_path: Path) -> None:
    fs = 16000
    sf.write(tmp_path / "r.wav", np.zeros((fs, 4), np.int16), fs, subtype="PCM_16")
    site = Site("field1", 47.3977, 8.5456, 488.0, 30.0)
    pos = np.array([[10.0, 5.0, 3.0], [12.0, 4.0, 3.5]])
    lat, lon, alt = enu_to_geodetic(pos, site)
    geo = list(zip(lat, lon, alt, strict=True))
    start = Utc.parse("2026-05-01T10:00:00Z")
    with open(tmp_path / "gps.csv", "w") as fh:
        fh.write("utc,lat,lon,alt_amsl,present\n")
        for k, g in enumerate(geo):
            fh.write(f"{(start + 0.5 * k).isoformat(6)},{g[0]:.9f},{g[1]:.9f},{g[2]:.4f},1\n")
    out = tmp_path / "s"
    assert cuas(["import", str(tmp_path / "r.wav"), "--array", "respeaker-4mic-pi", "--out",
                 str(out), "--truth", str(tmp_path / "gps.csv"), "--start-utc",
                 "2026-05-01T10:00:00Z", "--site", "field1,47.3977,8.5456,488.0,30"]) == 0
    s = read_session(out)
    np.testing.assert_allclose(s.truth.t, [0.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(s.truth.pos, pos, atol=0.01)
    assert s.extra["recording"]["utc_start"].startswith("2026-05-01T10:00:00.000")
    assert s.extra["recording"]["capture_time_ns"] == start.ns


def _err(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    assert cuas(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    return err


def test_mismatched_files_are_refused_with_one_line(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    fs = 16000
    sf.write(tmp_path / "a.wav", np.zeros(fs, np.int16), fs, subtype="PCM_16")
    sf.write(tmp_path / "b.wav", np.zeros(fs, np.int16), 48000, subtype="PCM_16")
    sf.write(tmp_path / "c.wav", np.zeros(fs - 1, np.int16), fs, subtype="PCM_16")
    sf.write(tmp_path / "d.wav", np.zeros((fs, 3), np.int16), fs, subtype="PCM_16")
    sf.write(tmp_path / "s.wav", np.zeros((fs, 2), np.int16), fs, subtype="PCM_16")
    base = ["--array", "respeaker-4mic-pi", "--out", str(tmp_path / "o")]
    a, b, c = (str(tmp_path / n) for n in ("a.wav", "b.wav", "c.wav"))
    assert "48000 Hz" in _err(capsys, ["import", a, b, a, a, *base])
    assert "frames" in _err(capsys, ["import", a, a, c, a, *base])
    assert "2 channels" in _err(capsys, ["import", a, str(tmp_path / "s.wav"), a, a, *base])
    assert "--channels" in _err(capsys, ["import", str(tmp_path / "d.wav"), *base])
    assert "not found" in _err(capsys, ["import", str(tmp_path / "nope.wav"), *base])
    # a 48 kHz recording of a 16 kHz preset needs --fs to say so
    sf.write(tmp_path / "q.wav", np.zeros((480, 4), np.int16), 48000, subtype="PCM_16")
    assert "--fs 48000" in _err(capsys, ["import", str(tmp_path / "q.wav"), *base])
    assert cuas(["import", str(tmp_path / "q.wav"), *base, "--fs", "48000"]) == 0
    assert not (tmp_path / "o" / "truth.csv").exists()


def test_channels_and_a_measured_geometry(tmp_path: Path) -> None:
    fs = 48000
    rng = np.random.default_rng(0)
    x = (rng.standard_normal((fs // 10, 5)) * 0.1).astype(np.float32)
    sf.write(tmp_path / "r.wav", x, fs, subtype="FLOAT")
    g = tmp_path / "mine.toml"
    g.write_text("mic_positions = [[0.2, 0, 0], [0, 0.2, 0], [-0.2, 0, 0.1]]\n")
    out = tmp_path / "s"
    assert cuas(["import", str(tmp_path / "r.wav"), "--geometry", str(g), "--channels",
                 "4,0,2", "--out", str(out)]) == 0
    s = read_session(out)
    assert s.sample_format == "float32" and s.geometry.array_id == "mine"
    np.testing.assert_array_equal(s.audio, x.T[[4, 0, 2]])
