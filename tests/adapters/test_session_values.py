"""The session reader's value errors: NaN/Inf/absurd samples in audio.wav named by frame and
channel, truth.csv by row and column, a WAV shorter than meta.toml says (error, or a warning
with the real length with allow_short), and site/array values out of range."""

from __future__ import annotations

import logging
import tomllib
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import tomli_w

from adapters.session import (
    AUDIO_FILE,
    META_FILE,
    TRUTH_FILE,
    Session,
    SessionError,
    Site,
    Truth,
    read_audio_frames,
    read_session,
    write_session,
)
from adapters.types import ArrayGeometry

FS = 16_000
GEOM = ArrayGeometry(np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.1, 0], [0, -0.1, 0.05]]), FS,
                     "rig1")


def _write(tmp_path: Path, fmt: str = "float32", n: int = 1600, scene: dict | None = None,
           truth: bool = False) -> Path:
    rng = np.random.default_rng(0)
    audio = (0.1 * rng.standard_normal((4, n))).astype(np.float32)
    tr = Truth(t=np.array([0.0, 0.05]), pos=np.zeros((2, 3)), present=np.ones(2, bool)) \
        if truth else None
    s = Session(geometry=GEOM, audio=audio, sample_format=fmt, full_scale_pa=1.0,
                site=Site("s", 47.0, 8.0, 400.0), scene=scene or {}, truth=tr)
    return write_session(s, tmp_path / "sess")


def _poke(d: Path, frame: int, channel: int, value: float) -> None:
    data, fs = sf.read(d / AUDIO_FILE, dtype="float32", always_2d=True)
    data[frame, channel] = value
    sf.write(d / AUDIO_FILE, data, fs, subtype="FLOAT")


@pytest.mark.parametrize(("value", "what"), [(np.nan, "NaN"), (np.inf, "infinite"),
                                             (-np.inf, "infinite"),
                                             (1e37, "1e+37, beyond 16 x full scale")])
def test_a_bad_float_sample_is_named_by_file_frame_and_channel(tmp_path, value, what):
    d = _write(tmp_path)
    _poke(d, 1234, 2, value)
    with pytest.raises(SessionError) as exc:
        read_session(d)
    msg = str(exc.value)
    assert msg.startswith(str(d / AUDIO_FILE)), msg
    assert f"frame 1234 (t = {1234 / FS:.6f} s), channel 2: sample is {what}" in msg
    assert "\n" not in msg
    # chunked reads (cuas publish) name the absolute frame too
    with pytest.raises(SessionError, match=r"frame 1234 .*channel 2"):
        read_audio_frames(d, 1000, 1600)
    assert read_audio_frames(d, 0, 1000).shape == (4, 1000)
    read_session(d, load_audio=False)  # metadata only: the samples are not read


def test_a_nan_in_truth_is_named_by_row_and_column(tmp_path):
    d = _write(tmp_path, truth=True)
    p = d / TRUTH_FILE
    lines = p.read_text().splitlines()
    row = lines[2].split(",")
    row[2] = "nan"  # column y of the second data row
    lines[2] = ",".join(row)
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(SessionError, match=r"truth.csv: row 3, column y: nan is not a finite"):
        read_session(d)


def _set_meta(d: Path, table: str, key: str, value) -> None:
    meta = tomllib.loads((d / META_FILE).read_text())
    meta.setdefault(table, {})[key] = value
    (d / META_FILE).write_text(tomli_w.dumps(meta))


@pytest.mark.parametrize(("table", "key", "value", "message"), [
    ("site", "lat", 999, r"\[site\] lat = 999: expected a number in \[-90, 90\]"),
    ("site", "lat", 10 ** 400, r"\[site\] lat = 1000.*characters\): expected"),
    ("site", "lon", 181.5, r"\[site\] lon = 181.5: expected a number in \[-180, 180\]"),
    ("site", "alt_amsl", -9000.0, r"\[site\] alt_amsl = -9000.0: expected a number in "
                                  r"\[-500, 9000\]"),
    ("site", "alt_amsl", "high", r"\[site\] alt_amsl = 'high'"),
    ("site", "yaw_deg", 1e9, r"\[site\] yaw_deg = 1000000000.0"),
    ("array", "fs", 2_000_000, r"\[array\] fs = 2000000: expected a sample rate in Hz "
                               r"\(an integer 1..1000000\)"),
    ("array", "fs", 0, r"\[array\] fs = 0"),
    ("array", "full_scale_pa", -1.0, r"\[array\] full_scale_pa = -1.0"),
    ("array", "mic_positions", [[0, 0, 0]] * 300, r"300 mics, at most 256"),
])
def test_meta_values_out_of_range_are_named(tmp_path, table, key, value, message):
    d = _write(tmp_path)
    _set_meta(d, table, key, value)
    with pytest.raises(SessionError, match=message) as exc:
        read_session(d, load_audio=False)
    assert str(exc.value).startswith(str(d / META_FILE))


def test_a_wav_shorter_than_meta_toml_says(tmp_path, caplog):
    d = _write(tmp_path, fmt="int16", n=3200)
    _set_meta(d, "recording", "frames", 4800)  # as cuas record writes it
    with pytest.raises(SessionError, match=r"audio.wav: 3200 frames \(0.200 s\), meta.toml "
                                           r"\[recording\] frames says 4800 \(0.300 s\)"):
        read_session(d)
    with caplog.at_level(logging.WARNING, logger="cuas.session"):
        s = read_session(d, allow_short=True)
    assert s.audio.shape == (4, 3200)
    assert any("3200 frames" in r.getMessage() and "allow_short" in r.getMessage()
               for r in caplog.records)


def test_a_sim_session_shorter_than_its_duration(tmp_path):
    d = _write(tmp_path, n=1600, scene={"sim_version": "x", "duration_s": 0.2})
    with pytest.raises(SessionError, match=r"\[scene\] duration_s says 3200"):
        read_session(d)
    assert read_session(d, allow_short=True).audio.shape == (4, 1600)
    ok = _write(tmp_path / "ok", n=3200, scene={"sim_version": "x", "duration_s": 0.2})
    assert read_session(ok).audio.shape == (4, 3200)


def test_a_wav_cut_in_half_is_an_error_or_a_warning_with_its_length(tmp_path, caplog):
    d = _write(tmp_path, fmt="int16", n=3200)
    p = d / AUDIO_FILE
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) - 3200 * 4])  # half the 3200 frames of 4 x int16
    with pytest.raises(SessionError, match=r"truncated.*\(1600 of 3200 frames\).*--allow-short"):
        read_session(d)
    with caplog.at_level(logging.WARNING, logger="cuas.session"):
        s = read_session(d, allow_short=True)
    assert s.audio.shape == (4, 1600)
    assert any("1600 of 3200 frames" in r.getMessage() for r in caplog.records)
