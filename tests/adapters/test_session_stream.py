"""meta.toml [stream]: utc_start and simulated round trip, the documented default, errors;
`cuas sim` writes them, the live track log's file names and [log] tracks_csv."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from adapters.clock import DEFAULT_SESSION_UTC_START, Utc
from adapters.session import (
    META_FILE,
    Session,
    SessionError,
    Site,
    read_session,
    write_session,
)
from adapters.types import ArrayGeometry
from gcs_plugin.app.config import parse_config
from gcs_plugin.app.live import tracks_csv_path

GEOM = ArrayGeometry(np.array([[0.1, 0, 0], [-0.1, 0, 0], [0, 0.1, 0], [0, -0.1, 0.05]]),
                     16_000, "rig1")


def _session(**kw: object) -> Session:
    audio = np.zeros((4, 1600), dtype=np.float32)
    return Session(geometry=GEOM, audio=audio, sample_format="int16", full_scale_pa=1.0,
                   site=Site("s", 47.0, 8.0, 400.0), **kw)  # type: ignore[arg-type]


def test_utc_start_and_simulated_round_trip(tmp_path: Path) -> None:
    t0 = Utc.parse("2026-12-17T11:26:07.123456789Z")
    back = read_session(write_session(_session(utc_start=t0, simulated=True), tmp_path / "a"))
    assert back.utc_start == t0 and back.utc0 == t0 and back.simulated
    assert "stream" not in back.extra


def test_a_session_without_utc_start_gets_the_documented_default(tmp_path: Path) -> None:
    d = write_session(_session(), tmp_path / "b")
    meta = (d / META_FILE).read_text()
    (d / META_FILE).write_text(meta.replace("[stream]\nsimulated = false\n", ""))
    back = read_session(d)
    assert back.utc_start is None and back.utc0 == DEFAULT_SESSION_UTC_START
    assert Utc.parse("2025-01-01T00:00:00Z") == DEFAULT_SESSION_UTC_START
    assert not back.simulated
    # an older simulated session (no [stream] table): [scene] sim_version marks it
    old = write_session(_session(scene={"sim_version": "0.1"}), tmp_path / "old")
    text = (old / META_FILE).read_text()
    (old / META_FILE).write_text(text.replace("[stream]\nsimulated = false\n", ""))
    assert "[stream]" not in (old / META_FILE).read_text()
    assert read_session(old).simulated


@pytest.mark.parametrize("table, match", [
    ('[stream]\nutc_start = "yesterday"\n', "utc_start"),
    ("[stream]\nsimulated = 1\n", "simulated must be true or false"),
])
def test_bad_stream_table_is_a_session_error(tmp_path: Path, table: str, match: str) -> None:
    d = write_session(_session(), tmp_path / "c")
    meta = (d / META_FILE).read_text().replace("[stream]\nsimulated = false\n", "")
    (d / META_FILE).write_text(meta + "\n" + table)
    with pytest.raises(SessionError, match=match):
        read_session(d)


def test_sim_writes_the_default_utc_start_and_simulated(tmp_path: Path) -> None:
    from sim_harness.world.simulate import SimConfig, simulate_session

    s = simulate_session(SimConfig(scene="anechoic", trajectory="none", duration_s=0.2))
    back = read_session(write_session(s, tmp_path / "sim"))
    assert back.simulated and back.utc_start == DEFAULT_SESSION_UTC_START
    later = replace(s, utc_start=Utc.parse("2026-01-02T03:04:05Z"))
    assert read_session(write_session(later, tmp_path / "sim2")).utc0 == later.utc_start


def test_live_tracks_csv_names_and_log_table() -> None:
    p = Path("out/tracks.csv")
    assert tracks_csv_path(p, "rig1", ["rig1"]) == p
    assert tracks_csv_path(p, "rig2", ["rig1", "rig2"]) == Path("out/tracks-rig2.csv")
    assert tracks_csv_path(None, "rig1", ["rig1"]) is None
    doc = {"site": {"name": "s", "lat": 47.0, "lon": 8.0, "alt_amsl": 400.0},
           "arrays": [{"id": "rig1", "preset": "mmaud-rig"}]}
    assert parse_config(doc).tracks_csv is None
    assert parse_config(doc | {"log": {"tracks_csv": "live.csv"}}).tracks_csv == \
        Path("live.csv")
    with pytest.raises(ValueError, match=r"\[log\].tracks_csv must be a file path"):
        parse_config(doc | {"log": {"tracks_csv": 3}})
