"""`cuas replay` writes cues.tlog beside tracks.csv; its ADSB_VEHICLE are the confirmed states."""

from __future__ import annotations

import csv
import subprocess
import sys

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from adapters.session import read_session
from gcs_plugin.cues.adsb_map import render_map
from gcs_plugin.cues.geo import enu_to_geodetic
from gcs_plugin.cues.mavlink.tlog import read_tlog


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    d = tmp_path_factory.mktemp("mavreplay")
    sess = d / "sess"
    for cmd in (["sim", "--scene", "rooftop", "--duration", "8", "--out", str(sess)],
                ["replay", str(sess)]):
        r = subprocess.run([sys.executable, "-m", "cuas.cli", *cmd], capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
    return sess


def test_replay_writes_cues_tlog_with_adsb_of_confirmed_states(replayed):
    out = replayed / "replay"
    assert (out / "tracks.csv").is_file() and (out / "cues.tlog").is_file()
    site = read_session(replayed, load_audio=False).site
    rows = list(csv.DictReader((out / "tracks.csv").read_text().splitlines()))
    confirmed = [r for r in rows if r["status"] == "confirmed"]
    msgs = read_tlog(out / "cues.tlog")
    adsb = [m for _, m in msgs if m.get_type() == "ADSB_VEHICLE"]
    assert [m for _, m in msgs if m.get_type() == "HEARTBEAT"]
    assert confirmed, "the 8 s rooftop replay confirmed no track"
    assert 0 < len(adsb) <= len(confirmed)
    # every ADSB position is one confirmed step's tracked state in WGS84 (degE7, mm)
    states = np.array([[float(r[k]) for k in ("x", "y", "z")] for r in confirmed])
    lat, lon, alt = enu_to_geodetic(states, site)
    # (lat degE7, lon degE7, alt mm) of every confirmed state; two states may share a
    # horizontal position, so an ADSB fix is matched to the nearest state in all three
    table = np.column_stack([np.round(lat * 1e7), np.round(lon * 1e7), alt * 1000])
    for m in adsb:
        # tracks.csv keeps 6 significant digits: allow its rounding (< 1 cm at < 100 m)
        d = table - np.array([m.lat, m.lon, m.altitude], dtype=np.float64)
        near = table[np.argmin(np.abs(d[:, 0]) + np.abs(d[:, 1]) + np.abs(d[:, 2]) / 10)]
        assert abs(near[0] - m.lat) <= 2 and abs(near[1] - m.lon) <= 2
        assert abs(near[2] - m.altitude) <= 10
        assert m.flags & mavlink2.ADSB_FLAGS_SIMULATED  # the session is simulated


def test_adsb_map_renders(replayed, tmp_path):
    out = replayed / "replay"
    figs = render_map(out / "cues.tlog", replayed, tmp_path / "m.png")
    png = (tmp_path / "m.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert figs["n_fixes"] >= 1 and np.isfinite(figs["median_horizontal_error_m"])
    # a tlog with no ADSB (heartbeats only) is a clear error
    empty = tmp_path / "hb.tlog"
    raw = (out / "cues.tlog").read_bytes()
    empty.write_bytes(raw[:8 + 10 + raw[9] + 2])  # first record: a HEARTBEAT
    with pytest.raises(ValueError, match="no ADSB_VEHICLE"):
        render_map(empty, replayed, tmp_path / "m2.png")
