"""Session round trip through adapters.session, and clear errors for broken parts."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from adapters.session import SessionError, read_session, write_session
from sim_harness.world.simulate import SimConfig, simulate_session


@pytest.mark.parametrize("fmt", ["int16", "float32"])
def test_round_trip(tmp_path: Path, fmt: str) -> None:
    s = simulate_session(SimConfig(scene="rooftop", duration_s=1.0, seed=2, sample_format=fmt,
                                   trajectory="synthetic:pass"))
    write_session(s, tmp_path / "s")
    r = read_session(tmp_path / "s")
    if fmt == "int16":
        expected = np.clip(np.round(s.audio * 32768.0), -32768, 32767) / 32768.0
        np.testing.assert_array_equal(r.audio, expected.astype(np.float32))
    else:
        np.testing.assert_array_equal(r.audio, s.audio)
    assert s.truth is not None and r.truth is not None
    np.testing.assert_allclose(r.truth.t, s.truth.t, atol=1e-6)
    np.testing.assert_allclose(r.truth.pos, s.truth.pos, atol=1e-6)
    np.testing.assert_array_equal(r.truth.present, s.truth.present)
    np.testing.assert_array_equal(r.geometry.mic_positions, s.geometry.mic_positions)
    assert r.scene == s.scene and r.full_scale_pa == s.full_scale_pa and r.site == s.site


def _written(tmp_path: Path) -> Path:
    s = simulate_session(SimConfig(scene="anechoic", duration_s=0.5, seed=1,
                                   trajectory="synthetic:hover"))
    return write_session(s, tmp_path / "s")


@pytest.mark.parametrize("part", ["meta.toml", "audio.wav"])
def test_missing_part_names_the_file(tmp_path: Path, part: str) -> None:
    d = _written(tmp_path)
    (d / part).unlink()
    with pytest.raises(SessionError, match=part):
        read_session(d)


@pytest.mark.parametrize(("part", "content"), [
    ("meta.toml", "[array\nid = 1"),
    ("audio.wav", "not a wav file"),
    ("truth.csv", "t,x,y,z,present\n0.0,1,2\n"),
    ("truth.csv", "a,b,c\n1,2,3\n"),
])
def test_malformed_part_names_the_file(tmp_path: Path, part: str, content: str) -> None:
    d = _written(tmp_path)
    (d / part).write_text(content)
    with pytest.raises(SessionError, match=part):
        read_session(d)


def test_missing_truth_is_allowed_for_recordings(tmp_path: Path) -> None:
    d = _written(tmp_path)
    (d / "truth.csv").unlink()
    assert read_session(d).truth is None
